"""`pipelines run evaluate`: the paper's experiments on a split with ground truth.

Experiments (`evaluate.experiment`):
    main      the ground truth (the safety floor), constant velocity, BC-MLP, diffusion with
              the route goal (DDIM, N, K)
    sweep     the route model with DDIM N in `sweep_steps`: accuracy and time per scene
    ablation  no goal (the route model's goal-dropout path, and its goal embedding zeroed),
              the endpoint model, the route model
    guidance  the route model with cost guidance (models.guidance) at each weight of
              `guidance_weights` (0 = unguided) and with each cost mix of `guidance_mixes`
              ("all"; "no_oracle": no route cost, which reads the logged future): the
              trade-off of safety, minADE and time
    all       the four

The models (pipelines.evaluation.lookup): per train.VARIANTS kind, the train artifact on the
same latents whose configuration is the resolved `[train]` section (with
`evaluate.train_preset`), or the one `evaluate.models` (or `--from train@FP`) names.
Outputs: `results.parquet` (one row per sample x run x K: every metric, the safety columns
of models.safety (NaN on a features artifact without the evaluation-only arrays), the
maneuver, the guidance weight and cost mix, wall time per scene), `summary.json`,
`tables.md` (pipelines.evaluation.tables), and the figures `fanout.png`,
`sampler_sweep.png`, `error_by_maneuver.png`, `guidance_tradeoff.png` and
`fanout_guidance.png` (pipelines.evaluation.figures).
"""

from __future__ import annotations

import json
import logging
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl
import torch
import zarr

from features.config import FeatureConfig
from features.dataset import load_split
from features.schema import SCHEMA_VERSION as SAMPLE_SCHEMA_VERSION
from models.checkpoint import CheckpointError, load_checkpoint, restore_model
from models.evaluation import (EVAL_ARRAYS, SAFETY_ARRAYS, SAFETY_METRICS, Predict, bc_predict,
                               constant_velocity_predict, diffusion_predict, evaluate,
                               ground_truth_predict)
from models.planner import Planner
from pipelines import selection
from pipelines.artifacts import ArtifactWriter, Manifest
from pipelines.config import ConfigError
from pipelines.evaluation.figures import fanout_positions, write_figures
from pipelines.evaluation.lookup import find_models, model_refs
from pipelines.evaluation.runs import RunSpec, experiments, guidance_config
from pipelines.evaluation.tables import (experiment_tables, guidance_tables, maneuver_table,
                                         safety_tables)
from pipelines.stages import features as features_stage
from pipelines.stages import latents as latents_stage
from pipelines.stages import samples, train
from pipelines.stages.base import RunContext, StageError, build_artifact

STAGE = "evaluate"
SCHEMA_VERSION = 1
log = logging.getLogger("pipelines")
METRICS = ("min_ade", "min_fde", "miss", "min_ade_3s", "min_fde_3s", "miss_3s",
           "min_ade_5s", "min_fde_5s", "miss_5s", "min_ade_8s", "min_fde_8s", "miss_8s",
           "mean_ade", "sample_ade", "spread", *SAFETY_METRICS)


def check_config(section: dict[str, Any]) -> None:
    if section["k_womd"] > section["k"]:
        raise ConfigError(f"evaluate.k_womd: must be <= evaluate.k ({section['k']}), got "
                          f"{section['k_womd']}")
    if section["guidance_chosen"] not in [0.0, *section["guidance_weights"]]:
        raise ConfigError(f"evaluate.guidance_chosen: must be one of evaluate.guidance_weights "
                          f"{section['guidance_weights']}, got {section['guidance_chosen']}")
    bad = [r for r in model_refs(section["models"])
           if "@" in r and not r.startswith(f"{train.STAGE}@")]
    if bad:
        raise ConfigError(f"evaluate.models: expected train@FINGERPRINT references separated "
                          f"by commas, got {bad[0]!r}")


def load_scored_split(ctx: RunContext, features: Manifest, split: str, limit: int,
                      rows: np.ndarray | None = None
                      ) -> tuple[dict[str, np.ndarray], pl.DataFrame]:
    """(in-memory arrays, index rows) of the split scored, its first `limit` samples (0: all);
    `rows`: the sorted sample indices of a selection (None: every sample)."""
    names = samples.splits(ctx.store, features)
    if split not in names:
        raise StageError(f"{features.ref} has no {split!r} split (it has {names})")
    group = samples.store_path(ctx.store, features) / split
    present = set(zarr.open_group(str(group), mode="r").array_keys())
    safety = [n for n in SAFETY_ARRAYS if n in present]
    if len(safety) < len(SAFETY_ARRAYS):
        log.warning("%s has no evaluation-only ground truth (sample schema < %d): the safety "
                    "columns are NaN; they need a rebuilt features artifact (`pipelines run "
                    "features`, then the stages after it)", features.ref, SAMPLE_SCHEMA_VERSION)
        safety = []
    arrays = load_split(group, EVAL_ARRAYS + tuple(safety))
    if rows is not None:
        if not len(rows):
            raise StageError(f"evaluate.selection has no {split!r} sample of {features.ref}")
        arrays = {k: v[rows] for k, v in arrays.items()}
    if limit > 0:
        arrays = {k: v[:limit] for k, v in arrays.items()}
    if len(arrays["future"]) == 0 or not arrays["future_valid"].any():
        raise StageError(f"{features.ref}/{split} has no valid ground-truth future to score")
    index = pl.read_parquet(ctx.store.path(features_stage.STAGE, features.fingerprint)
                            / features_stage.INDEX_FILE,
                            columns=["split", "sample_index", "sample_id", "maneuver"])
    index = index.filter(pl.col("split") == split)
    if rows is not None:
        index = index.filter(pl.col("sample_index").is_in(rows.tolist()))
    index = index.sort("sample_index").head(len(arrays["future"]))
    return arrays, index


def run(ctx: RunContext) -> tuple[Manifest, bool]:
    config = ctx.section(STAGE)
    chosen_ref = config.pop("selection", "")  # enters the fingerprint as an input, when set
    refs = model_refs(config.pop("models", ""))  # the models are inputs, however chosen
    if config["split"] == "testing":
        raise StageError("evaluate needs ground-truth futures; WOMD's testing split has none: "
                         "use evaluate.split = \"validation\" (or \"heldout\")")
    latents = ctx.upstream_manifest(latents_stage.STAGE)
    features = samples.features_of(ctx.store, latents)
    plan = experiments(config)
    chosen = selection.resolve(ctx.store, chosen_ref, features, "evaluate.selection")
    models = _models(ctx, config, latents, features, plan, refs)
    plan = {name: [replace(r, num_steps=models[r.variant].config["model"]["num_train_timesteps"])
                   if r.sampler == "ddpm" else r for r in runs] for name, runs in plan.items()}
    inputs = {latents_stage.STAGE: latents.fingerprint,
              samples.FEATURES_STAGE: features.fingerprint,
              **{f"{train.STAGE}.{v}": m.fingerprint for v, m in models.items()}}
    rows = None
    if chosen is not None:
        inputs[selection.STAGE] = chosen[0].fingerprint
        rows = selection.split_rows(chosen[1], config["split"])

    def build(writer: ArtifactWriter) -> dict:
        return _evaluate(ctx, writer.out_dir, config, features, plan, models, rows)

    return build_artifact(ctx, STAGE, SCHEMA_VERSION, config, inputs, build)


def _models(ctx: RunContext, config: dict[str, Any], latents: Manifest, features: Manifest,
            plan: dict[str, list[RunSpec]], refs: list[str]) -> dict[str, Manifest]:
    """{variant: train artifact} of every model the plan scores."""
    variants = {r.variant for runs in plan.values() for r in runs if r.variant}
    return scored_models(ctx, config, latents, features, variants, refs)


def scored_models(ctx: RunContext, config: dict[str, Any], latents: Manifest,
                  features: Manifest, variants: set[str], refs: list[str]
                  ) -> dict[str, Manifest]:
    """{variant: train artifact} of `variants` (pipelines.evaluation.lookup), with the
    `train_preset` of `config` (an evaluate or simulate section) and the `refs` it names."""
    section = ctx.section(train.STAGE)
    if config["train_preset"] != "train":
        section["preset"] = config["train_preset"]
    trained_on = selection.resolve(ctx.store, section.get("selection", ""), features,
                                   "train.selection")
    if train.STAGE in ctx.upstream:
        refs = [*refs, ctx.upstream[train.STAGE]]
    return find_models(ctx.store, latents, variants, section,
                       trained_on[0].fingerprint if trained_on else None, refs)


def _predictor(run: RunSpec, loaded: dict[str, Any], config: dict[str, Any],
               store_config: FeatureConfig) -> Predict:
    """`store_config`: the scored store's features config (where its goal points are)."""
    if run.method == "ground_truth":
        return ground_truth_predict
    if run.variant is None:
        return constant_velocity_predict
    model, codec = loaded[run.variant]
    if run.method == "bc_mlp":
        return bc_predict(model, run.goal_mode)
    planner = Planner(model, codec, run.sampler, config["eta"], config["clip_sample"])
    guidance = (guidance_config(config, run.costs).scaled(run.guidance) if run.guidance
                else None)
    return diffusion_predict(planner, config["k"], run.num_steps, config["seed"],
                             run.goal_mode, config["init_noise_scale"],
                             config["cfg_weight"], guidance, model.config.goal, store_config)


def feature_config(features: Manifest) -> FeatureConfig:
    """The features config a store was built with (keys it predates: their defaults)."""
    try:
        return FeatureConfig.from_stored(features.config)
    except (TypeError, ValueError) as e:
        raise StageError(f"{features.ref}: its features config: {e}") from None


def load_models(ctx: RunContext, models: dict[str, Manifest], device: torch.device
                 ) -> dict[str, Any]:
    loaded = {}
    for variant, m in models.items():
        path = ctx.store.path(train.STAGE, m.fingerprint) / "best.pt"
        try:
            payload = load_checkpoint(path)
            model, codec = restore_model(payload, device)
        except (CheckpointError, KeyError, RuntimeError) as e:
            raise StageError(f"{m.ref}: {e}") from None
        loaded[variant] = (model, codec)
    return loaded


def _evaluate(ctx: RunContext, out: Path, config: dict[str, Any], features: Manifest,
              plan: dict[str, list[RunSpec]], models: dict[str, Manifest],
              rows: np.ndarray | None = None) -> dict:
    arrays, index = load_scored_split(ctx, features, config["split"], config["max_samples"],
                                      rows)
    device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    loaded = load_models(ctx, models, device)
    store_config = feature_config(features)
    ks = sorted({config["k"], config["k_womd"]}, reverse=True)
    fan_pos = fanout_positions(index, config["fanout_scenes"])
    runs = {r.key: r for rs in plan.values() for r in rs}
    frames, summary, kept = [], {}, {}
    for i, (key, r) in enumerate(runs.items(), 1):
        variant_cfg = ({} if r.variant is None
                       else models[r.variant].config["model"])
        goal = variant_cfg.get("goal", "route")
        p = variant_cfg.get("num_map_polylines", 0)
        metrics, times, keep = evaluate(_predictor(r, loaded, config, store_config), arrays,
                                        goal, p, ks, config["batch_scenes"], device,
                                        keep=fan_pos, truth=r.method == "ground_truth")
        kept[key] = keep
        for k in ks:
            frame = index.select("sample_id", "sample_index", "maneuver").with_columns(
                pl.lit(r.method).alias("method"), pl.lit(r.goal).alias("goal"),
                pl.lit(r.sampler).alias("sampler"), pl.lit(r.num_steps).alias("num_steps"),
                pl.lit(k).alias("k"), pl.lit(r.guidance).alias("guidance"),
                pl.lit(r.guidance_costs).alias("guidance_costs"),
                pl.lit(models[r.variant].ref if r.variant else None, pl.String).alias("model"),
                *[pl.Series(name, metrics[k][name]) for name in METRICS],
                pl.Series("wall_time_per_scene_s", times))
            frames.append(frame)
            summary[f"{key}|{k}"] = _summarise(frame, r, k, times)
        log.info("evaluate %d/%d: %s goal=%s %s N=%s: minADE %.3f m, minFDE %.3f m (K=%d), "
                 "%.1f ms/scene", i, len(runs), r.method, r.goal, r.sampler, r.num_steps,
                 summary[f"{key}|{ks[0]}"]["min_ade"], summary[f"{key}|{ks[0]}"]["min_fde"],
                 ks[0], 1e3 * float(np.mean(times)))
    results = pl.concat(frames).with_columns(pl.lit(config["split"]).alias("split"))
    results.write_parquet(out / "results.parquet")
    experiments = {name: [r.key for r in rs] for name, rs in plan.items()}
    guided = ("\n\n" + guidance_tables(experiments["guidance"], summary, config["k"],
                                       config["guidance_chosen"])
              if "guidance" in experiments else "")
    (out / "tables.md").write_text(experiment_tables(experiments, summary, ks) + guided
                                   + "\n\n" + safety_tables(experiments, summary, ks) + "\n\n"
                                   + maneuver_table(results, config["k"]) + "\n")
    (out / "summary.json").write_text(json.dumps(
        {"experiments": experiments, "runs": summary}, indent=2, allow_nan=True) + "\n")
    figures = write_figures(out, plan, summary, results, arrays, index, fan_pos, kept, config)
    return {"samples": len(index), "runs": len(runs), "rows": results.height,
            "split": config["split"], "figures": figures,
            "experiments": {name: [_short(summary[f"{r.key}|{config['k']}"]) for r in rs]
                            for name, rs in plan.items()}}




def _mean(series: pl.Series) -> float | None:
    v = series.drop_nans().drop_nulls()
    return float(v.mean()) if len(v) else None


def _summarise(frame: pl.DataFrame, r: RunSpec, k: int, times: np.ndarray) -> dict[str, Any]:
    row: dict[str, Any] = {"method": r.method, "goal": r.goal, "sampler": r.sampler,
                           "num_steps": r.num_steps, "k": k, "n": frame.height,
                           "guidance": r.guidance, "guidance_costs": r.guidance_costs}
    for name in METRICS:
        row[name] = _mean(frame[name])
        row[f"n_{name}"] = int(frame[name].is_not_nan().sum())
    row["ms_per_scene"] = 1e3 * float(np.mean(times))
    return row


def _short(row: dict[str, Any]) -> dict[str, Any]:
    return {k: row[k] for k in ("method", "goal", "num_steps", "k", "min_ade", "min_fde",
                                "miss", "ms_per_scene")}
