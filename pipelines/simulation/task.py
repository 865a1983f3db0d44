"""One shard's closed-loop rollouts (a Dask task of `pipelines run simulate`).

The task reads the shard's scored records at their byte offsets, builds a ``sim.World`` per
sample (a world that cannot be simulated gets its reason as its status), rolls every run
out on those worlds in batches, scores each rollout (``sim.metrics``) and returns two Arrow
IPC buffers: the per-rollout metrics and the per-step rollouts.
"""

from __future__ import annotations

import functools
import time
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import pyarrow as pa
import torch
import zarr

from features.config import FUTURE_STEPS, FeatureConfig
from models.checkpoint import load_checkpoint, restore_model
from models.guidance import GuidanceConfig
from models.planner import Planner
from pipelines.simulation.runs import SimRun
from pipelines.stages.base import StageError
from pipelines.stages.curate import ipc_bytes
from sim import planners
from sim.metrics import ClosedLoopConfig, rollout_batch, rollout_metrics
from sim.rollout import SimConfig, simulate
from sim.world import SimError, World
from womd_curation.decode import decode_scenario
from womd_curation.errors import ShardError
from womd_curation.tfrecord import read_records_at

OK = "ok"
AGENT_ARRAYS = ("eval_agents_future", "eval_agents_future_heading", "eval_agents_future_valid")


@dataclass(frozen=True)
class SimTask:
    """The scored samples of one shard, in store order."""

    shard: str
    path: str
    sample_index: tuple[int, ...]
    sample_id: tuple[str, ...]
    scenario_id: tuple[str, ...]
    record_index: tuple[int, ...]
    byte_offset: tuple[int, ...]
    ego_track_index: tuple[int, ...]


@dataclass(frozen=True)
class Models:
    """What a task needs to run the learned planners: {variant: (checkpoint path, goal,
    map polylines read)}, and the sampling settings."""

    checkpoints: Mapping[str, tuple[str, str, int]]
    k: int
    num_steps: int
    seed: int
    eta: float
    clip_sample: bool
    noise_scale: float
    guidance: GuidanceConfig
    guidance_weight: float


@functools.lru_cache(maxsize=8)
def _load(path: str) -> tuple[Any, Any]:
    return restore_model(load_checkpoint(path), "cpu")


def _planner(run: SimRun, models: Models, features: FeatureConfig) -> planners.PlanFn:
    plan = _plan_fn(run, models, features)
    return planners.with_safety_stop(plan, planners.SafetyStop()) if run.stop else plan


def _plan_fn(run: SimRun, models: Models, features: FeatureConfig) -> planners.PlanFn:
    if run.planner == "log_replay":
        return planners.log_replay
    if run.planner == "constant_velocity":
        return planners.constant_velocity
    path, goal, p = models.checkpoints[run.variant]
    model, codec = _load(path)
    if run.planner == "bc_mlp":
        return planners.bc_mlp(model, goal, p)
    guided = (models.guidance.scaled(models.guidance_weight)
              if run.planner == "diffusion_guided" else None)
    return planners.diffusion(Planner(model, codec, "ddim", models.eta, models.clip_sample),
                              goal, features, models.k, models.num_steps, models.seed,
                              run.select, models.noise_scale, guided, models.guidance, p)


def _worlds(task: SimTask, features: FeatureConfig) -> list[World | str]:
    """A World per sample, or the reason it cannot be simulated."""
    where = sorted(set(zip(task.record_index, task.byte_offset)))
    try:
        scenarios = {raw.index: decode_scenario(raw.data, path=task.path, offset=raw.offset,
                                                record_index=raw.index)
                     for raw in read_records_at(task.path, where)}
    except ShardError as e:
        raise StageError(f"{e} (a scored record: was the shard changed since features?)") \
            from None
    out: list[World | str] = []
    for rec, ego, sid in zip(task.record_index, task.ego_track_index, task.scenario_id):
        sc = scenarios[rec]
        if sc.scenario_id != sid:
            raise StageError(f"{task.path} record {rec}: scenario {sc.scenario_id}, the "
                             f"sample index has {sid} (was the shard changed?)")
        try:
            out.append(World.build(sc, ego, features))
        except SimError as e:
            out.append(str(e))
    return out


def _start_arrays(group: str, rows: tuple[int, ...]) -> dict[str, np.ndarray]:
    """The store samples of `rows` (contiguous in a shard's part of the store)."""
    g = zarr.open_group(group, mode="r")
    lo, hi = min(rows), max(rows) + 1
    take = np.asarray(rows) - lo
    return {n: np.asarray(g[n][lo:hi])[take] for n in g.array_keys()}


def _log_status(start: Mapping[str, np.ndarray], i: np.ndarray) -> list[str]:
    """The expert's status: the log must hold the ego at every simulated step."""
    fv = start["future_valid"][i]
    return [OK if v.all() else f"the logged ego is invalid at {int((~v).sum())} of the "
            f"{FUTURE_STEPS} simulated steps (first: step {int(np.argmin(v)) + 11})"
            for v in fv]


def simulate_shard(task: SimTask, group: str, features: dict, models: Models,
                   config: dict, runs: list[SimRun]) -> tuple[bytes, bytes, dict[str, float]]:
    """(metrics IPC, rollouts IPC, seconds by part) of every run on the shard's samples."""
    fcfg = FeatureConfig.from_mapping(features)
    worlds = _worlds(task, fcfg)
    start = _start_arrays(group, task.sample_index)
    ok = np.array([isinstance(w, World) for w in worlds])
    metric_rows: list[dict[str, np.ndarray]] = []
    step_rows: list[dict[str, np.ndarray]] = []
    seconds = {"features": 0.0, "planning": 0.0, "dynamics": 0.0, "metrics": 0.0}
    score = ClosedLoopConfig()
    for run in runs:
        sim = SimConfig(replan_every=run.replan_every, agents=run.agents,
                        goals_past_log=config["goals_past_log"])
        plan = _planner(run, models, fcfg)
        idx = np.flatnonzero(ok)
        for b0 in range(0, len(idx), config["batch_scenes"]):
            rows = idx[b0:b0 + config["batch_scenes"]]
            batch_start = {k: v[rows] for k, v in start.items()}
            out = simulate([worlds[i] for i in rows], batch_start, plan, sim)
            for k, v in out.seconds.items():
                seconds[k] += v
            t0 = time.perf_counter()
            batch = rollout_batch(batch_start, slice(None))
            if run.agents != "log":
                sim_agents = (out.agents_xy, out.agents_heading, out.agents_valid)
                batch.update({n: torch.as_tensor(a) for n, a in zip(AGENT_ARRAYS, sim_agents)})
            valid = np.ones(out.states.shape[:2], bool)
            m = rollout_metrics(out.states, valid, batch, score)
            seconds["metrics"] += time.perf_counter() - t0
            status = (_log_status(start, rows) if run.planner == "log_replay"
                      else [OK] * len(rows))
            first = out.plans[:, 0]
            fv = batch_start["future_valid"]
            ade = (np.linalg.norm(first - batch_start["future"], axis=-1) * fv).sum(-1) \
                / np.maximum(fv.sum(-1), 1)
            metric_rows.append(_metric_columns(task, run, rows, status, ade, m))
            step_rows.append(_step_columns(task, run, rows, out.states, m))
        bad = np.flatnonzero(~ok)
        if len(bad):
            metric_rows.append(_metric_columns(task, run, bad, [worlds[i] for i in bad], None,
                                               None))
    return (ipc_bytes(_table(metric_rows)), ipc_bytes(_table(step_rows)), seconds)


def _ids(task: SimTask, run: SimRun, rows: np.ndarray) -> dict[str, Any]:
    n = len(rows)
    return {"sample_id": np.asarray(task.sample_id)[rows].astype(str),
            "sample_index": np.asarray(task.sample_index, np.int64)[rows],
            "scenario_id": np.asarray(task.scenario_id)[rows].astype(str),
            "run": np.full(n, run.key), "planner": np.full(n, run.planner),
            "select": np.full(n, run.select), "agents": np.full(n, run.agents),
            "replan_every": np.full(n, run.replan_every, np.int64),
            "safety_stop": np.full(n, run.stop)}


def _metric_columns(task: SimTask, run: SimRun, rows: np.ndarray, status: list[str],
                    ade: np.ndarray | None, m: Mapping[str, np.ndarray] | None) -> dict:
    cols = _ids(task, run, rows) | {"status": np.asarray(status, dtype=str)}
    cols["open_loop_ade"] = (np.full(len(rows), np.nan) if ade is None
                             else ade.astype(np.float64))
    if m is not None:
        cols |= {k: np.asarray(v) for k, v in m.items() if np.ndim(v) == 1}
    return cols


def _step_columns(task: SimTask, run: SimRun, rows: np.ndarray, states: np.ndarray,
                  m: Mapping[str, np.ndarray]) -> dict:
    n, t = states.shape[:2]
    ids = {k: np.repeat(v, t) for k, v in _ids(task, run, rows).items()
           if k in ("sample_id", "run")}
    cols = ids | {"step": np.tile(np.arange(11, 11 + t, dtype=np.int64), n),
                  "x": states[..., 0].ravel(), "y": states[..., 1].ravel(),
                  "heading": states[..., 2].ravel(), "speed": states[..., 3].ravel()}
    return cols | {k: np.asarray(v).ravel() for k, v in m.items() if np.ndim(v) == 2}


def _table(parts: list[dict]) -> pa.Table:
    if not parts:
        return pa.table({})
    tables = [pa.table(p) for p in parts]
    return pa.concat_tables(tables, promote_options="default")
