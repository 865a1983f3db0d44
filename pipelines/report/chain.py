"""Which artifacts a report shows: the chain behind one artifact, and how to rebuild each."""

from __future__ import annotations

import json
import shlex
from dataclasses import dataclass
from typing import Any

from pipelines.artifacts import ArtifactStore, Manifest

ORDER = ("curate", "features", "stats", "pca", "latents", "train", "evaluate")
"""The stages of a full chain, upstream first (train holds several models)."""
OPTIONAL = {"selection": "train"}
"""Stages a chain may hold, shown before the stage named (never reported missing)."""
FOLLOWERS = ("simulate",)
"""Stages that read a chain's models and no stage reads: shown after ORDER, never missing. A
chain ending in train or evaluate holds the newest such artifact on its latents and
features (one whose models are all in the chain first)."""
SET_INPUTS = ("selection",)
"""Inputs chosen by a config value (`--set STAGE.selection=selection@FP`), not by --from."""

BUILD_HINT = {
    "curate": "pipelines run curate --input SHARDS",
    "features": "pipelines run features",
    "stats": "pipelines run stats",
    "pca": "pipelines run pca",
    "latents": "pipelines run latents",
    "train": "pipelines run train (and with --set train.goal=endpoint, --set "
             "train.model=bc_mlp: the three models evaluate needs)",
    "evaluate": "pipelines run evaluate",
    "simulate": "pipelines run simulate",
}


@dataclass(frozen=True)
class Chain:
    """The artifacts of one chain.

    Attributes:
        target: the artifact the chain ends in (None: an empty store).
        artifacts: stage -> its manifests in this chain, oldest first (train: one per model).
        missing: stages of ORDER with no artifact in the chain, upstream first.
        dangling: ``stage@fp`` inputs a manifest names that are no longer in the store.
    """

    store: ArtifactStore
    target: Manifest | None
    artifacts: dict[str, list[Manifest]]
    missing: tuple[str, ...]
    dangling: tuple[str, ...]

    def one(self, stage: str) -> Manifest | None:
        ms = self.artifacts.get(stage, [])
        return ms[-1] if ms else None

    def stages(self) -> list[str]:
        """Stages present, in chain order (stages this module does not know last)."""
        return [s for s in self.display_order() if s in self.artifacts]

    def display_order(self) -> list[str]:
        """ORDER with the optional stages present, then any other stage present."""
        order = list(ORDER)
        for stage, before in OPTIONAL.items():
            if stage in self.artifacts:
                order.insert(order.index(before), stage)
        order += [s for s in FOLLOWERS if s in self.artifacts]
        return order + sorted(s for s in self.artifacts if s not in order)


def _newest_end(store: ArtifactStore) -> Manifest | None:
    present = store.stages()
    for stage in reversed(ORDER):
        if stage in present and (m := store.latest(stage)) is not None:
            return m
    others = [m for s in present for m in store.list_stage(s)]
    return max(others, key=lambda m: m.created_dt) if others else None


def _sibling_models(store: ArtifactStore, model: Manifest) -> list[Manifest]:
    """The newest train artifact per (model, goal) on the same latents with the same preset."""
    newest: dict[tuple[str, str], Manifest] = {}
    for m in store.list_stage("train"):
        if all(m.inputs.get(k) == model.inputs.get(k) for k in ("latents", *SET_INPUTS)) \
                and m.config.get("preset") == model.config.get("preset"):
            mc = m.config.get("model", {})
            newest[(mc.get("model", "?"), mc.get("goal", "?"))] = m
    return sorted(newest.values(), key=lambda m: (m.created_dt, m.fingerprint))


def _followers(store: ArtifactStore, artifacts: dict[str, list[Manifest]]
               ) -> dict[str, list[Manifest]]:
    """{FOLLOWERS stage: [the artifact the chain shows]} (see FOLLOWERS)."""
    present = store.stages()
    upstream = {s: {m.fingerprint for m in artifacts.get(s, [])} for s in ("latents",
                                                                           "features")}
    models = {m.fingerprint for m in artifacts.get("train", [])}
    out = {}
    for stage in FOLLOWERS:
        if stage in artifacts or stage not in present or not upstream["latents"]:
            continue
        ms = [m for m in store.list_stage(stage)
              if all(m.inputs.get(s) in fps for s, fps in upstream.items() if fps)]
        if ms:
            out[stage] = [max(ms, key=lambda m: (
                all(fp in models for k, fp in m.inputs.items() if k.startswith("train.")),
                m.created_dt, m.fingerprint))]
    return out


def resolve_chain(store: ArtifactStore, ref: str | None = None) -> Chain:
    """The chain behind ``ref`` ("STAGE" or "STAGE@FP"), or behind the newest artifact of the
    furthest stage present (with no evaluate artifact: the newest models on one latents
    artifact). Raises ArtifactError for a bad or unknown ``ref``."""
    target = store.resolve(ref) if ref else _newest_end(store)
    if target is None:
        return Chain(store, None, {}, ORDER, ())
    found: dict[str, dict[str, Manifest]] = {target.stage: {target.fingerprint: target}}
    dangling = []
    roots = (_sibling_models(store, target) if ref is None and target.stage == "train"
             else [target])
    for root in roots:
        found.setdefault(root.stage, {})[root.fingerprint] = root
        for stage, fp, m in store.lineage(root):
            if m is None:
                dangling.append(f"{stage}@{fp}")
            else:
                found.setdefault(stage, {})[fp] = m
    artifacts = {s: sorted(ms.values(), key=lambda m: (m.created_dt, m.fingerprint))
                 for s, ms in found.items()}
    if target.stage in ("train", "evaluate"):
        artifacts |= _followers(store, artifacts)
    missing = tuple(s for s in ORDER if s not in artifacts)
    return Chain(store, target, artifacts, missing, tuple(sorted(set(dangling))))


def _set_value(v: Any) -> str:
    return v if isinstance(v, str) else json.dumps(v)


def _section_overrides(stage: str, config: dict[str, Any], defaults: dict[str, Any]
                       ) -> list[str]:
    return [f"{stage}.{k}={_set_value(v)}" for k, v in sorted(config.items())
            if k in defaults and defaults[k] != v]


def _train_overrides(config: dict[str, Any], defaults: dict[str, Any]) -> list[str]:
    """`--set train.*` values whose resolved config equals the manifest's (see
    pipelines.stages.train.resolve_config)."""
    model, train = config.get("model", {}), config.get("train", {})
    section = {**defaults, "preset": config.get("preset", defaults["preset"])}
    for key, value in (("model", model.get("model")), ("goal", model.get("goal")),
                       ("goal_dropout", model.get("goal_dropout")), ("seed", train.get("seed")),
                       ("precision", train.get("precision")),
                       ("complete_only", config.get("complete_only")),
                       ("device", config.get("device")),
                       ("compile", config.get("compile"))):
        if value is not None:
            section[key] = value
    from pipelines.stages.train import resolve_config

    base = resolve_config(section)
    for key in ("steps", "batch_size", "checkpoint_every", "noise_draws", "ema_decay"):
        if key in train and base["train"].get(key) != train[key]:
            section[key] = train[key]
    for key in ("prediction", "latent_scale", "metre_weighting"):
        if key in model and base["model"].get(key) != model[key]:
            section[key] = model[key]
    return [f"train.{k}={_set_value(v)}" for k, v in section.items() if defaults.get(k) != v]


def reproduce(store: ArtifactStore, m: Manifest) -> tuple[str, bool]:
    """(the `pipelines run` command that rebuilds ``m``, whether its config is checked to
    resolve to the manifest's exactly). Inputs are pinned with --from."""
    from pipelines.config import ConfigError, load_config

    defaults = load_config(None)
    parts = ["pipelines", "run", m.stage, "--artifacts", str(store.root)]
    if m.stage == "curate":
        parts += ["--input", str(m.extra.get("input_root", "SHARDS"))]
    refs = m.input_refs()
    parts += [x for key, fp in sorted(refs.items()) if "." not in key and key not in SET_INPUTS
              for x in ("--from", f"{key}@{fp}")]
    chosen = [f"{m.stage}.{key}={key}@{fp}" for key, fp in sorted(refs.items())
              if key in SET_INPUTS]
    if m.stage == "train":
        sets = _train_overrides(m.config, defaults["train"])
    elif m.stage in defaults:
        sets = _section_overrides(m.stage, m.config, defaults[m.stage])
    else:
        sets = []
    if m.stage in ("evaluate", "simulate"):  # its models, named (else found by [train])
        models = [f"train@{fp}" for key, fp in sorted(refs.items()) if key.startswith("train.")]
        sets += [f"{m.stage}.models={','.join(models)}"] if models else []
    sets += chosen
    parts += [x for s in sets for x in ("--set", s)]
    try:
        resolved = load_config(None, sets)
        if m.stage == "train":
            from pipelines.stages.train import resolve_config

            exact = resolve_config(resolved["train"]) == m.config
        else:
            section = {k: v for k, v in resolved.get(m.stage, {}).items()
                       if k in m.config or k not in (*SET_INPUTS, "models")}  # inputs
            exact = section == m.config
    except (ConfigError, KeyError, TypeError, ValueError):  # an older artifact's keys
        exact = False
    return shlex.join(parts), exact
