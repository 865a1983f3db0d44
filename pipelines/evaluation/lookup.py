"""Which train artifacts an evaluate run scores.

A variant's model (train.VARIANTS) is the train artifact on the evaluated latents, trained
on `train.selection`, whose saved configuration equals the resolved `[train]` section with
that variant's model and goal, the keys of NOT_MODEL aside. Or it is named: each
`evaluate.models` reference (and a `--from train@FP`) is the model of the variant its model
and goal say. No match, or several, is a one-line StageError naming the candidates and what
differs.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable, Mapping
from typing import Any

from models.config import ModelConfig, TrainConfig
from pipelines import selection
from pipelines.artifacts import ArtifactError, ArtifactStore, Manifest
from pipelines.stages import latents as latents_stage
from pipelines.stages import train
from pipelines.stages.base import StageError

log = logging.getLogger("pipelines")

NOT_MODEL = frozenset({"device", "compile", "train.checkpoint_every", "train.log_every"})
"""Keys of a train artifact's config (dotted) that do not define the trained model: where
it ran, whether torch.compile ran it, how often it saved a resume point (a resumed run
reproduces the same curve) and logged."""
SHOWN = 4
"""Differences shown per candidate in an error."""


def flat_config(config: Mapping[str, Any]) -> dict[str, Any]:
    """A train artifact's config as {dotted key: value}; its model and train tables through
    ModelConfig / TrainConfig, so that a key added since it was trained reads its default."""
    config = dict(config)
    for name, cls in (("model", ModelConfig), ("train", TrainConfig)):
        try:
            config[name] = cls.from_dict(config.get(name, {})).to_dict()
        except (TypeError, ValueError):  # a config this version cannot read: compare it raw
            pass
    out: dict[str, Any] = {}

    def walk(prefix: str, value: Any) -> None:
        if isinstance(value, Mapping):
            for k, v in value.items():
                walk(f"{prefix}{k}.", v)
        else:
            out[prefix[:-1]] = value
    walk("", config)
    return out


def wanted(section: Mapping[str, Any], variant: str) -> dict[str, Any]:
    """The flat resolved config of `variant` trained from the [train] `section`."""
    try:
        return flat_config(train.resolve_config({**section, **train.VARIANTS[variant]}))
    except ValueError as e:
        raise StageError(f"train ({variant}): {e}") from None


def differences(have: Mapping[str, Any], want: Mapping[str, Any],
                keys: Iterable[str] | None = None) -> list[str]:
    """'key have (want w)' for each differing key (default: every key but NOT_MODEL)."""
    names = sorted((set(have) | set(want)) - NOT_MODEL) if keys is None else list(keys)
    return [f"{k} {have.get(k, '-')} (want {want.get(k, '-')})" for k in names
            if have.get(k) != want.get(k)]


def variant_of(m: Manifest) -> str | None:
    """The train.VARIANTS name of a train artifact's model and goal (None: none)."""
    model = m.config.get("model", {})
    return next((v for v, want in train.VARIANTS.items()
                 if all(model.get(k) == x for k, x in want.items())), None)


def _describe(m: Manifest, diff: list[str]) -> str:
    more = f", +{len(diff) - SHOWN} more" if len(diff) > SHOWN else ""
    return f"{m.ref} ({'; '.join(diff[:SHOWN])}{more})" if diff else m.ref


def match(store: ArtifactStore, latents: Manifest, variant: str, section: Mapping[str, Any],
          selection_fp: str | None) -> Manifest:
    """The one train artifact of `variant` on `latents` and `selection_fp` (None: trained on
    every sample) whose config is that of the [train] `section`."""
    want = wanted(section, variant)
    candidates = [m for m in store.list_stage(train.STAGE)
                  if m.inputs.get(latents_stage.STAGE) == latents.fingerprint
                  and m.inputs.get(selection.STAGE) == selection_fp
                  and variant_of(m) == variant]
    hits = [m for m in candidates if not differences(flat_config(m.config), want)]
    if len(hits) == 1:
        return hits[0]
    sets = " ".join(f"--set train.{k}={v}" for k, v in train.VARIANTS[variant].items())
    if selection_fp:
        sets += f" --set train.selection={selection.STAGE}@{selection_fp}"
    if not candidates:
        raise StageError(f"no trained {variant} model ({section['preset']} preset) on "
                         f"{latents.ref}: run `pipelines run train --set "
                         f"train.preset={section['preset']} {sets}`")
    if not hits:
        shown = ", ".join(_describe(m, differences(flat_config(m.config), want))
                          for m in candidates)
        raise StageError(f"no {variant} model on {latents.ref} has the [train] configuration "
                         f"(`pipelines run train {sets}` with the same --set values trains "
                         f"it; or name one in evaluate.models): {shown}")
    flat = [flat_config(m.config) for m in hits]
    keys = [k for k in sorted(NOT_MODEL) if len({repr(f.get(k)) for f in flat}) > 1]
    shown = ", ".join(_describe(m, differences(f, want, keys)) for m, f in zip(hits, flat))
    raise StageError(f"{len(hits)} {variant} models on {latents.ref} have the [train] "
                     f"configuration, differing only where it does not define the model: "
                     f"name one in evaluate.models: {shown}")


def named(store: ArtifactStore, refs: Iterable[str], latents: Manifest,
          variants: Iterable[str]) -> dict[str, Manifest]:
    """{variant: train artifact} of the explicit references ("train@FP" or "FP"); those of
    a variant no experiment scores are left out (logged)."""
    out: dict[str, Manifest] = {}
    needed = set(variants)
    for ref in refs:
        try:
            m = store.resolve(ref if "@" in ref else f"{train.STAGE}@{ref}")
        except ArtifactError as e:
            raise StageError(f"evaluate.models: {e}") from None
        variant = variant_of(m)
        if m.stage != train.STAGE or variant is None:
            raise StageError(f"evaluate.models: {m.ref} is not a train artifact of one of "
                             f"{list(train.VARIANTS)}")
        if m.inputs.get(latents_stage.STAGE) != latents.fingerprint:
            raise StageError(f"evaluate.models: {m.ref} was trained on latents@"
                             f"{m.inputs.get(latents_stage.STAGE)}, not on {latents.ref}: "
                             f"add --from latents@{m.inputs.get(latents_stage.STAGE)}")
        if variant in out and out[variant].fingerprint != m.fingerprint:
            raise StageError(f"evaluate.models: {out[variant].ref} and {m.ref} are both "
                             f"{variant} models: name one")
        if variant not in needed:
            log.info("evaluate.models: %s (%s) is not scored by these experiments", m.ref,
                     variant)
            continue
        out[variant] = m
    return out


def model_refs(text: str) -> list[str]:
    """`evaluate.models` ("train@FP1,train@FP2"; commas or spaces) -> its references."""
    return [r for r in text.replace(",", " ").split() if r]


def find_models(store: ArtifactStore, latents: Manifest, variants: Iterable[str],
                section: Mapping[str, Any], selection_fp: str | None,
                refs: Iterable[str] = ()) -> dict[str, Manifest]:
    """{variant: train artifact} for each variant: named in `refs`, else matched."""
    variants = sorted(set(variants))
    models = named(store, refs, latents, variants)
    for v in variants:
        if v not in models:
            models[v] = match(store, latents, v, section, selection_fp)
    return dict(sorted(models.items()))
