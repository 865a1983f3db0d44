"""`pipelines run evaluate`: the paper's experiments on a split with ground truth.

Experiments (`evaluate.experiment`):
    main      the ground truth (the safety floor), constant velocity, BC-MLP, diffusion with
              the route goal (DDIM, N, K)
    sweep     the route model with DDIM N in `sweep_steps`: accuracy and time per scene
    ablation  no goal (the route model's goal-dropout path, and its goal embedding zeroed),
              the endpoint model, the route model
    guidance  the route model with cost guidance (models.guidance) at each weight of
              `guidance_weights` (0 = unguided): the trade-off of safety, minADE and time
    all       the four

The models are the newest train artifacts of each kind on the same latents artifact and
with `evaluate.train_preset`. Outputs: `results.parquet` (one row per sample x run x K:
every metric, the safety columns of models.safety (NaN on a features artifact without the
evaluation-only arrays), the maneuver, wall time per scene), `summary.json`, `tables.md`, and the
figures `fanout.png`, `sampler_sweep.png`, `error_by_maneuver.png`,
`guidance_tradeoff.png` and `fanout_guidance.png`.
"""

from __future__ import annotations

import json
import logging
import math
from dataclasses import dataclass, replace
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
from models.figures import plot_by_maneuver, plot_fanout, plot_guidance_tradeoff, plot_sweep
from models.guidance import GuidanceConfig, GuidanceSchedule
from models.planner import Planner
from pipelines import selection
from pipelines.artifacts import ArtifactStore, ArtifactWriter, Manifest
from pipelines.config import ConfigError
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


@dataclass(frozen=True)
class RunSpec:
    """One evaluated configuration. `variant` names the train.VARIANTS model (None: CV)."""

    method: str
    variant: str | None
    goal: str          # the goal given at inference, as reported
    goal_mode: str     # "use", "drop" (no-goal embedding), "zero" (zeroed goal embedding)
    sampler: str
    num_steps: int
    guidance: float = 0.0  # the cost-guidance weight w (0: unguided)

    @property
    def key(self) -> str:
        key = f"{self.method}|{self.variant}|{self.goal}|{self.sampler}|{self.num_steps}"
        return key + (f"|guided {self.guidance:g}" if self.guidance else "")


def check_config(section: dict[str, Any]) -> None:
    if section["k_womd"] > section["k"]:
        raise ConfigError(f"evaluate.k_womd: must be <= evaluate.k ({section['k']}), got "
                          f"{section['k_womd']}")
    if section["guidance_chosen"] not in [0.0, *section["guidance_weights"]]:
        raise ConfigError(f"evaluate.guidance_chosen: must be one of evaluate.guidance_weights "
                          f"{section['guidance_weights']}, got {section['guidance_chosen']}")


def experiments(config: dict[str, Any]) -> dict[str, list[RunSpec]]:
    s = config["sampler"]
    n = config["num_steps"] if s == "ddim" else 0  # DDPM: all T steps, set in run()
    route = RunSpec("diffusion", "diffusion_route", "route", "use", s, n)
    plan = {
        "main": [RunSpec("ground_truth", None, "-", "use", "-", 0),
                 RunSpec("constant_velocity", None, "none", "use", "-", 0),
                 RunSpec("bc_mlp", "bc_mlp", "route", "use", "-", 0), route],
        "sweep": [RunSpec("diffusion", "diffusion_route", "route", "use", "ddim", m)
                  for m in config["sweep_steps"]],
        "ablation": [RunSpec("diffusion", "diffusion_route", "none (goal dropout)", "drop", s, n),
                     RunSpec("diffusion", "diffusion_route", "none (zeroed embedding)", "zero",
                             s, n),
                     RunSpec("diffusion", "diffusion_endpoint", "endpoint", "use", s, n),
                     route],
        "guidance": [route] + [replace(route, guidance=w)
                               for w in sorted(set(config["guidance_weights"]) - {0.0})],
    }
    chosen = list(plan) if config["experiment"] == "all" else [config["experiment"]]
    return {name: plan[name] for name in chosen}


def find_model(store: ArtifactStore, latents: Manifest, variant: str, preset: str,
               selection_fp: str | None = None) -> Manifest:
    """The newest train artifact of a variant, on these latents, with this preset, trained on
    the selection `selection_fp` (None: on every sample)."""
    want = train.VARIANTS[variant]
    hits = [m for m in store.list_stage(train.STAGE)
            if m.inputs.get(latents_stage.STAGE) == latents.fingerprint
            and m.config.get("preset") == preset
            and m.inputs.get(selection.STAGE) == selection_fp
            and all(m.config["model"][k] == v for k, v in want.items())]
    if not hits:
        sets = " ".join(f"--set train.{k}={v}" for k, v in want.items())
        if selection_fp:
            sets += f" --set train.selection={selection.STAGE}@{selection_fp}"
        raise StageError(f"no trained {variant} model ({preset} preset) on {latents.ref}: run "
                         f"`pipelines run train --set train.preset={preset} {sets}`")
    return hits[-1]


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
    if config["split"] == "testing":
        raise StageError("evaluate needs ground-truth futures; WOMD's testing split has none: "
                         "use evaluate.split = \"validation\" (or \"heldout\")")
    latents = ctx.upstream_manifest(latents_stage.STAGE)
    features = ctx.store.resolve(f"{samples.FEATURES_STAGE}@"
                                 f"{latents.inputs[samples.FEATURES_STAGE]}")
    plan = experiments(config)
    preset = (ctx.section(train.STAGE)["preset"] if config["train_preset"] == "train"
              else config["train_preset"])
    variants = sorted({r.variant for runs in plan.values() for r in runs if r.variant})
    chosen = selection.resolve(ctx.store, chosen_ref, features, "evaluate.selection")
    trained_on = selection.resolve(ctx.store, ctx.section(train.STAGE).get("selection", ""),
                                   features, "train.selection")
    models = {v: find_model(ctx.store, latents, v, preset,
                            trained_on[0].fingerprint if trained_on else None)
              for v in variants}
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
    guidance = guidance_config(config).scaled(run.guidance) if run.guidance else None
    return diffusion_predict(planner, config["k"], run.num_steps, config["seed"],
                             run.goal_mode, config["init_noise_scale"],
                             config["cfg_weight"], guidance, model.config.goal, store_config)


def guidance_config(config: dict[str, Any]) -> GuidanceConfig:
    """The cost guidance of the `evaluate.guidance_*` keys, at weight w = 1."""
    return GuidanceConfig(
        collision=config["guidance_collision"], offroad=config["guidance_offroad"],
        route=config["guidance_route"], comfort=config["guidance_comfort"],
        half_lane_width_m=config["guidance_half_lane_width_m"],
        schedule=GuidanceSchedule(step_size=config["guidance_step_size"],
                                  inner_steps=config["guidance_inner_steps"],
                                  active_fraction=config["guidance_active_fraction"],
                                  max_step_m=config["guidance_max_step_m"]))


def _load_models(ctx: RunContext, models: dict[str, Manifest], device: torch.device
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


def _fanout_positions(index: pl.DataFrame, n: int) -> list[int]:
    """Positions (rows of the scored arrays, = sample_index without a selection)."""
    firsts = index.with_row_index("pos").group_by("maneuver", maintain_order=True).first()
    order = ["left", "right", "straight", "u_turn", "stationary"]
    picks = [int(firsts.filter(pl.col("maneuver") == m)["pos"][0]) for m in order
             if m in set(firsts["maneuver"].to_list())]
    rest = [i for i in range(index.height) if i not in picks]
    return (picks + rest)[:n]


def _evaluate(ctx: RunContext, out: Path, config: dict[str, Any], features: Manifest,
              plan: dict[str, list[RunSpec]], models: dict[str, Manifest],
              rows: np.ndarray | None = None) -> dict:
    arrays, index = load_scored_split(ctx, features, config["split"], config["max_samples"],
                                      rows)
    device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    loaded = _load_models(ctx, models, device)
    store_config = features_stage.check_config(features.config)
    ks = sorted({config["k"], config["k_womd"]}, reverse=True)
    fan_pos = _fanout_positions(index, config["fanout_scenes"])
    runs = {r.key: r for rs in plan.values() for r in rs}
    frames, summary, kept = [], {}, {}
    for i, (key, r) in enumerate(runs.items(), 1):
        variant_cfg = ({} if r.variant is None
                       else models[r.variant].config["model"])
        goal = variant_cfg.get("goal", "route")
        p = variant_cfg.get("num_map_polylines", 0)
        metrics, times, keep = evaluate(_predictor(r, loaded, config, store_config), arrays,
                                        goal, p, ks, config["batch_scenes"], device, keep=fan_pos,
                                        truth=r.method == "ground_truth")
        kept[key] = keep
        for k in ks:
            frame = index.select("sample_id", "sample_index", "maneuver").with_columns(
                pl.lit(r.method).alias("method"), pl.lit(r.goal).alias("goal"),
                pl.lit(r.sampler).alias("sampler"), pl.lit(r.num_steps).alias("num_steps"),
                pl.lit(k).alias("k"), pl.lit(r.guidance).alias("guidance"),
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
    guided = ("\n\n" + guidance_table(experiments["guidance"], summary, config["k"],
                                      config["guidance_chosen"])
              if "guidance" in experiments else "")
    (out / "tables.md").write_text(experiment_tables(experiments, summary, ks) + guided
                                   + "\n\n" + safety_tables(experiments, summary, ks) + "\n\n"
                                   + _maneuver_table(results, config["k"]) + "\n")
    (out / "summary.json").write_text(json.dumps(
        {"experiments": experiments, "runs": summary}, indent=2, allow_nan=True) + "\n")
    figures = _figures(out, plan, summary, results, arrays, index, fan_pos, kept, config)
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
                           "guidance": r.guidance}
    for name in METRICS:
        row[name] = _mean(frame[name])
        row[f"n_{name}"] = int(frame[name].is_not_nan().sum())
    row["ms_per_scene"] = 1e3 * float(np.mean(times))
    return row


def _short(row: dict[str, Any]) -> dict[str, Any]:
    return {k: row[k] for k in ("method", "goal", "num_steps", "k", "min_ade", "min_fde",
                                "miss", "ms_per_scene")}


def _fmt(v: Any, digits: int = 3) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "-"
    return f"{v:.{digits}f}" if isinstance(v, float) else str(v)


def experiment_tables(experiments: dict[str, list[str]], runs: dict[str, dict],
                      ks: list[int]) -> str:
    """Markdown tables of summary.json: experiments {name: [run key]}, runs {"key|K": row}.
    The guidance experiment has its own table (:func:`guidance_table`)."""
    cols = ("method", "goal", "sampler", "num_steps", "k", "min_ade", "min_fde", "miss",
            "min_fde_3s", "min_fde_5s", "min_fde_8s", "miss_8s", "mean_ade", "spread",
            "ms_per_scene")
    heads = ("method", "goal", "sampler", "N", "K", "minADE", "minFDE", "MR@2m",
             "minFDE@3s", "@5s", "@8s", "WOMD MR@8s", "mean ADE", "spread", "ms/scene")
    parts = []
    for name, keys in experiments.items():
        if name == "guidance":
            continue
        lines = [f"## {name}", "", "| " + " | ".join(heads) + " |",
                 "|" + "---|" * len(heads)]
        for k in ks:
            for key in keys:
                row = runs[f"{key}|{k}"]
                lines.append("| " + " | ".join(  # runs of older artifacts lack new columns
                    _fmt(row.get(c), 1 if c == "ms_per_scene" else 3) for c in cols) + " |")
        parts.append("\n".join(lines))
    return "\n\n".join(parts)


SAFETY_COLUMNS = (("collision_rate", "collision"), ("collision_best", "best plan collides"),
                  ("offroad_rate", "off-road"), ("offroad_best", "best plan off-road"),
                  ("uncomfortable_rate", "uncomfortable"),
                  ("uncomfortable_best", "best plan uncomfortable"),
                  ("offroad_unknown", "steps off the map"), ("max_lon_accel", "max accel"),
                  ("max_decel", "max decel"), ("max_lat_accel", "max lat accel"),
                  ("max_lon_jerk", "max lon jerk"), ("max_jerk", "max jerk"))


def safety_tables(experiments: dict[str, list[str]], runs: dict[str, dict],
                  ks: list[int]) -> str:
    """Markdown table of the safety means (models.safety) of every run, per K."""
    seen, lines = set(), []
    heads = ("method", "goal", "sampler", "N", "K") + tuple(h for _, h in SAFETY_COLUMNS)
    lines += ["## safety (share of the K plans; comfort peaks in m/s^2, m/s^3, mean over "
              "plans)", "", "| " + " | ".join(heads) + " |", "|" + "---|" * len(heads)]
    for k in ks:
        for name, keys in experiments.items():
            if name == "guidance":  # in the guidance table
                continue
            for key in keys:
                row = runs[f"{key}|{k}"]
                if (key, k) in seen:
                    continue
                seen.add((key, k))
                lines.append("| " + " | ".join(
                    [_fmt(row.get(c)) for c in ("method", "goal", "sampler", "num_steps", "k")]
                    + [_fmt(row.get(c)) for c, _ in SAFETY_COLUMNS]) + " |")
    near = next((r for r in runs.values() if r.get("agent_near_path") is not None), None)
    if near is not None:
        lines += ["", f"Samples with an agent within 10 m of the logged ego path: "
                      f"{round(near['agent_near_path'] * near['n'])} of {near['n']}."]
    else:
        lines += ["", "No safety columns: the features artifact predates the evaluation-only "
                      "ground truth (rebuild it)."]
    return "\n".join(lines)


def safety_line(experiments: dict[str, list[str]], runs: dict[str, dict], k: int) -> str:
    """One line: the collision / off-road / uncomfortable share of the plans of the main
    experiment's runs (else every run), K = k."""
    keys = experiments.get("main") or list(dict.fromkeys(x for v in experiments.values()
                                                         for x in v))
    rows = [runs[f"{key}|{k}"] for key in keys if f"{key}|{k}" in runs]
    rows = [r for r in rows if r.get("collision_rate") is not None]
    if not rows:
        return "safety    no safety columns (the features artifact predates them: rebuild it)"
    parts = [f"{r['method']} {r['collision_rate']:.3f}/{r['offroad_rate']:.3f}/"
             f"{r['uncomfortable_rate']:.3f}" for r in rows]
    near = rows[0]
    return (f"safety    collision/off-road/uncomfortable share of the plans (K = {k}): "
            + ", ".join(parts) + f"; {round(near['agent_near_path'] * near['n'])} of "
            f"{near['n']} samples have an agent within 10 m of the logged path")


GUIDANCE_COLUMNS = (("min_ade", "minADE"), ("min_fde", "minFDE"),
                    ("collision_rate", "collision"), ("offroad_rate", "off-road"),
                    ("unsafe", "collision + off-road"), ("uncomfortable_rate", "uncomfortable"),
                    ("collision_best", "best plan collides"),
                    ("offroad_best", "best plan off-road"), ("ms_per_scene", "ms/scene"))


def guidance_rows(keys: list[str], runs: dict[str, dict], k: int) -> list[dict[str, Any]]:
    """The guidance experiment's rows at K = k, by weight, each with `unsafe` (collision +
    off-road share of the plans) and the changes against the unguided row (w = 0):
    `d_min_ade` and `d_unsafe` (relative), `time_ratio`."""
    rows = sorted((dict(runs[f"{key}|{k}"]) for key in keys), key=lambda r: r["guidance"])
    for r in rows:
        c, o = r.get("collision_rate"), r.get("offroad_rate")
        r["unsafe"] = None if c is None or o is None else c + o
    base = rows[0]

    def rel(r: dict, name: str) -> float | None:
        b = base.get(name)
        return None if r.get(name) is None or not b else r[name] / b - 1
    for r in rows:
        r["d_min_ade"], r["d_unsafe"] = rel(r, "min_ade"), rel(r, "unsafe")
        r["time_ratio"] = r["ms_per_scene"] / base["ms_per_scene"]
    return rows


def guidance_table(keys: list[str], runs: dict[str, dict], k: int, chosen: float) -> str:
    """Markdown: the guidance trade-off (K = k), one row per weight w; * marks `chosen`."""
    heads = ["w"] + [h for _, h in GUIDANCE_COLUMNS] + ["minADE vs w = 0",
                                                        "collision + off-road vs w = 0",
                                                        "time vs w = 0"]
    lines = [f"## guidance (K = {k}; rates: share of the K plans; w = 0: unguided)", "",
             "| " + " | ".join(heads) + " |", "|" + "---|" * len(heads)]
    for r in guidance_rows(keys, runs, k):
        mark = " *" if r["guidance"] == chosen else ""
        pct = [("-" if r[c] is None else f"{100 * r[c]:+.1f}%") for c in ("d_min_ade",
                                                                          "d_unsafe")]
        lines.append("| " + " | ".join(
            [f"{r['guidance']:g}{mark}"]
            + [_fmt(r.get(c), 1 if c == "ms_per_scene" else 3) for c, _ in GUIDANCE_COLUMNS]
            + pct + [f"{r['time_ratio']:.2f}x"]) + " |")
    lines += ["", f"* the chosen weight (evaluate.guidance_chosen = {chosen:g})."]
    return "\n".join(lines)


def _maneuver_table(results: pl.DataFrame, k: int) -> str:
    by_man = (results.filter(pl.col("k") == k)
              .group_by("method", "goal", "sampler", "num_steps", "maneuver")
              .agg(pl.col("min_ade").fill_nan(None).mean(), pl.len().alias("n"))
              .sort("method", "goal", "num_steps", "maneuver"))
    lines = [f"## minADE by maneuver (K = {k})", "",
             "| method | goal | N | maneuver | samples | minADE |", "|---|---|---|---|---|---|"]
    for row in by_man.iter_rows(named=True):
        lines.append(f"| {row['method']} | {row['goal']} | {row['num_steps']} | "
                     f"{row['maneuver']} | {row['n']} | {_fmt(row['min_ade'])} |")
    return "\n".join(lines)


def _figures(out: Path, plan, summary, results: pl.DataFrame, arrays, index: pl.DataFrame,
             fan_pos: list[int], kept: dict, config: dict[str, Any]) -> list[str]:
    k = config["k"]
    written = []
    if "sweep" in plan:
        rows = [summary[f"{r.key}|{k}"] for r in plan["sweep"]]
        written.append(plot_sweep([r["num_steps"] for r in rows], [r["min_ade"] for r in rows],
                                  [r["min_fde"] for r in rows],
                                  [r["ms_per_scene"] for r in rows], out / "sampler_sweep.png"))
    if "ablation" in plan and fan_pos:
        panels = {"none (goal dropout)": plan["ablation"][0], "endpoint": plan["ablation"][2],
                  "route": plan["ablation"][3]}
        scenes = [{name: a[p] for name, a in arrays.items()} for p in fan_pos]
        samples_ = {(i, name): kept[r.key][p] for name, r in panels.items()
                    for i, p in enumerate(fan_pos)}
        by_pos = dict(enumerate(index.iter_rows(named=True)))
        titles = [f"{by_pos[p]['sample_id']} ({by_pos[p]['maneuver']})" for p in fan_pos]
        written.append(plot_fanout(scenes, list(panels), samples_, titles, out / "fanout.png"))
    if "guidance" in plan:
        written += _guidance_figures(out, plan["guidance"], summary, arrays, index, fan_pos,
                                     kept, config)
    if "main" in plan:
        table: dict[str, dict[str, float]] = {}
        main = results.filter(pl.col("k") == k)
        for r in plan["main"]:
            if r.method == "ground_truth":
                continue
            sel = main.filter((pl.col("method") == r.method) & (pl.col("goal") == r.goal)
                              & (pl.col("num_steps") == r.num_steps))
            agg = sel.group_by("maneuver").agg(pl.col("min_ade").fill_nan(None).mean())
            table[r.method] = dict(zip(agg["maneuver"].to_list(), agg["min_ade"].to_list()))
        written.append(plot_by_maneuver(table, out / "error_by_maneuver.png"))
    return [p.name for p in written]


def _guidance_figures(out: Path, runs: list[RunSpec], summary, arrays, index: pl.DataFrame,
                      fan_pos: list[int], kept: dict, config: dict[str, Any]) -> list[Path]:
    rows = guidance_rows([r.key for r in runs], summary, config["k"])
    written = [plot_guidance_tradeoff(rows, config["guidance_chosen"],
                                      out / "guidance_tradeoff.png")]
    chosen = next((r for r in runs if r.guidance == config["guidance_chosen"]), None)
    if fan_pos and chosen is not None and chosen.guidance:
        panels = {"route, unguided": runs[0],
                  f"route, guided w = {chosen.guidance:g}": chosen}
        scenes = [{name: a[p] for name, a in arrays.items()} for p in fan_pos]
        samples_ = {(i, name): kept[r.key][p] for name, r in panels.items()
                    for i, p in enumerate(fan_pos)}
        by_pos = {int(r["sample_index"]): r for r in index.iter_rows(named=True)}
        titles = [f"{by_pos[p]['sample_id']} ({by_pos[p]['maneuver']})" for p in fan_pos]
        written.append(plot_fanout(scenes, list(panels), samples_, titles,
                                   out / "fanout_guidance.png", agents=True))
    return written
