"""`pipelines run simulate`: closed-loop rollouts of every planner on a split (``sim``).

Each scored sample's scenario is simulated from its current step (10) to its last (90): the
planner replans every `replan_every` steps from the simulated state, a tracker and a
kinematic bicycle move the ego, the other agents are replayed as logged or react (IDM). The
runs (pipelines.simulation.runs): every planner of `planners` (diffusion with each rule of
`select`, guided diffusion with the first) under each mode of `agents`, and the replan
period sweep. The models are evaluate's (the same lookup: the resolved `[train]` section
with `simulate.train_preset`, or `simulate.models`); the guided planner uses evaluate's
cost guidance (`guidance_costs`: by default without the route cost), at `guidance_weight`,
on the last `guidance_active_fraction` of its DDIM steps (its own: N = 20 here, evaluate's
N = 100). Goal points past the log's end: `goals_past_log` (sim.world).

Shards are Dask tasks (pipelines.simulation.task); a killed run resumes from the shards
already done. Artifact layout::

    metrics.parquet    one row per (sample, run): status ("ok" or why it was not simulated),
                       the closed-loop metrics of sim.metrics, the first plan's open-loop ADE
    rollouts.parquet   one row per (sample, run, step 11..90): x, y, heading, speed (scene
                       frame: the sample's ego frame), the per-step flags
    summary.json, tables.md, figures (pipelines.simulation.figures)
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import polars as pl

from pipelines.artifacts import ArtifactWriter, Manifest
from pipelines.config import ConfigError
from pipelines.evaluation.lookup import model_refs
from pipelines.evaluation.runs import guidance_config
from pipelines.execution import run_tasks
from pipelines.simulation import tables
from pipelines.simulation.runs import SimRun, all_runs, sim_runs
from pipelines.simulation.task import Models, SimTask, simulate_shard
from pipelines.stages import curate, evaluate, latents as latents_stage, samples, train
from pipelines.stages import features as features_stage
from pipelines.stages.base import RunContext, StageError, build_artifact
from pipelines.stages.curate import read_ipc
from sim.agents import IDMConfig
from sim.dynamics import BicycleLimits
from sim.metrics import ClosedLoopConfig
from sim.planners import SafetyStop
from sim.tracker import TrackerConfig
from womd_curation import storage

STAGE = "simulate"
SCHEMA_VERSION = 2  # 2: tables.md opens with the settings line


def check_config(section: dict[str, Any]) -> None:
    bad = [r for r in model_refs(section["models"])
           if "@" in r and not r.startswith(f"{train.STAGE}@")]
    if bad:
        raise ConfigError(f"simulate.models: expected train@FINGERPRINT references separated "
                          f"by commas, got {bad[0]!r}")


def plan_tasks(index: pl.DataFrame, input_root: str) -> list[SimTask]:
    """One task per shard of the scored samples, in store order."""
    by_shard = index.sort("sample_index").group_by("shard", maintain_order=True).agg(
        "sample_index", "sample_id", "scenario_id", "record_index", "byte_offset",
        "ego_track_index")
    return [SimTask(shard, storage.join(input_root, shard), *(tuple(v) for v in lists))
            for shard, *lists in by_shard.iter_rows()]


def _scored_index(ctx: RunContext, features: Manifest, split: str, limit: int) -> pl.DataFrame:
    index = pl.read_parquet(ctx.store.path(features_stage.STAGE, features.fingerprint)
                            / features_stage.INDEX_FILE)
    index = index.filter(pl.col("split") == split).sort("sample_index")
    if index.is_empty():
        raise StageError(f"{features.ref} has no {split!r} sample to simulate")
    return index.head(limit) if limit > 0 else index


def _models(ctx: RunContext, config: dict, latents: Manifest, features: Manifest,
            runs: list[SimRun], refs: list[str]) -> dict[str, Manifest]:
    variants = {r.variant for r in runs if r.variant}
    return evaluate.scored_models(ctx, config, latents, features, variants, refs) \
        if variants else {}


@dataclass(frozen=True)
class Setup:
    """What a simulate run needs, resolved from the store and the configuration."""

    config: dict[str, Any]        # the section as fingerprinted (with sampling, guidance)
    plan: dict[str, list[SimRun]]
    tasks: list[SimTask]
    group: str                    # the scored split's Zarr group
    features: dict[str, Any]      # the store's features config
    models: Models
    inputs: dict[str, str]


def setup(ctx: RunContext) -> Setup:
    """Resolves the section's runs, models, scored samples and their shards (StageError /
    ConfigError with one line where it cannot)."""
    config = ctx.section(STAGE)
    refs = model_refs(config.pop("models", ""))
    if config["split"] == "testing":
        raise StageError("simulate scores against the log; WOMD's testing split has no "
                         "future: use simulate.split = \"validation\" (or \"heldout\")")
    latents = ctx.upstream_manifest(latents_stage.STAGE)
    features = samples.features_of(ctx.store, latents)
    plan = sim_runs(config)
    models = _models(ctx, config, latents, features, all_runs(plan), refs)
    ev = ctx.section(evaluate.STAGE)
    guidance = guidance_config(ev, config["guidance_costs"])
    guidance = replace(guidance, schedule=replace(
        guidance.schedule, active_fraction=config["guidance_active_fraction"]))
    config["sampling"] = {k: ev[k] for k in ("eta", "clip_sample", "init_noise_scale")}
    config["guidance"] = asdict(guidance)
    # the simulator's own settings are fingerprinted too: a changed gain is a new artifact
    config["simulator"] = {"tracker": asdict(TrackerConfig()), "limits": asdict(BicycleLimits()),
                           "idm": asdict(IDMConfig()), "metrics": asdict(ClosedLoopConfig()),
                           "safety_stop": asdict(SafetyStop())}
    inputs = {latents_stage.STAGE: latents.fingerprint,
              samples.FEATURES_STAGE: features.fingerprint,
              **{f"{train.STAGE}.{v}": m.fingerprint for v, m in models.items()}}
    index = _scored_index(ctx, features, config["split"], config["max_samples"])
    upstream = ctx.store.resolve(f"{curate.STAGE}@{features.inputs[curate.STAGE]}")
    checkpoints = {v: (str(ctx.store.path(train.STAGE, m.fingerprint) / "best.pt"),
                       m.config["model"]["goal"], m.config["model"]["num_map_polylines"])
                   for v, m in models.items()}
    spec = Models(checkpoints, config["k"], config["num_steps"], config["seed"], ev["eta"],
                  ev["clip_sample"], ev["init_noise_scale"], guidance,
                  config["guidance_weight"])
    return Setup(config, plan, plan_tasks(index, upstream.extra["input_root"]),
                 str(samples.store_path(ctx.store, features) / config["split"]),
                 features_stage_config(features), spec, inputs)


def run(ctx: RunContext) -> tuple[Manifest, bool]:
    s = setup(ctx)
    keys = [f"{i:06d}" for i in range(len(s.tasks))]

    def build(writer: ArtifactWriter) -> dict:
        def commit(key: str, result: tuple[bytes, bytes, dict]) -> int:
            metrics, rollouts, seconds = result
            writer.write_partial_bytes(f"{key}.rollouts", rollouts)
            writer.write_partial_json(f"{key}.seconds", seconds)
            writer.write_partial_bytes(f"{key}.metrics", metrics)  # last: the shard is done
            return read_ipc(metrics).num_rows

        def done(key: str) -> bool:
            return writer.has_partial(f"{key}.metrics")

        run_tasks(STAGE, simulate_shard, s.tasks, keys, done, commit, ctx.execution,
                  group=s.group, features=s.features, models=s.models, config=s.config,
                  runs=all_runs(s.plan))
        return _assemble(writer, keys, s.config, s.plan, s.group)

    return build_artifact(ctx, STAGE, SCHEMA_VERSION, s.config, s.inputs, build)


def features_stage_config(features: Manifest) -> dict:
    """The scored store's features config as a mapping (its keys that FeatureConfig knows)."""
    return asdict(evaluate.feature_config(features))


def _assemble(writer: ArtifactWriter, keys: list[str], config: dict,
              plan: dict[str, list[SimRun]], group: str) -> dict:
    out: Path = writer.out_dir
    metrics = pl.concat([pl.from_arrow(read_ipc(writer.read_partial_bytes(f"{k}.metrics")))
                         for k in keys], how="diagonal_relaxed")
    rollouts = pl.concat([pl.from_arrow(read_ipc(writer.read_partial_bytes(f"{k}.rollouts")))
                          for k in keys], how="diagonal_relaxed")
    seconds = {}
    for k in keys:
        for part, s in writer.read_partial_json(f"{k}.seconds").items():
            seconds[part] = seconds.get(part, 0.0) + s
    ids = {"sample_id", "sample_index", "scenario_id", "run", "planner", "select", "agents",
           "replan_every", "safety_stop", "status"}
    ran = pl.col("status") == "ok"
    metrics = metrics.with_columns(  # a rollout that did not run has its reason, no numbers
        *[pl.when(ran).then(pl.col(c)).otherwise(None).alias(c)
          for c in metrics.columns if c not in ids],
        pl.lit(config["split"]).alias("split"))
    metrics.write_parquet(out / "metrics.parquet")
    rollouts.write_parquet(out / "rollouts.parquet")
    summary = tables.summarise(metrics, plan)
    (out / "summary.json").write_text(json.dumps({"runs": summary, "seconds": seconds,
                                                  "experiments": {n: [r.key for r in rs]
                                                                  for n, rs in plan.items()}},
                                                 indent=2, allow_nan=True) + "\n")
    (out / "tables.md").write_text(tables.sim_tables(summary, plan, config) + "\n")
    from pipelines.simulation.figures import write_figures

    figures = write_figures(out, metrics, rollouts, group, config)
    return {"samples": int(metrics["sample_id"].n_unique()), "runs": len(summary),
            "rollouts": metrics.height, "failed": int((metrics["status"] != "ok").sum()),
            "split": config["split"], "figures": figures,
            "seconds": {k: round(v, 1) for k, v in seconds.items()}}
