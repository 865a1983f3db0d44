"""Scoring planners on a split: predictions in metres against the stored ground truth.

Predictions are decoded with the codec's full inverse (inside the Planner) and scored against
the raw `future` with `future_valid`, never against the PCA reconstruction of the future.
Each method is a `predict(scene_batch, arrays, start) -> (B, K, 80, 2)` function; batches of
scenes are predicted together and timed, and every sample gets the metrics for each K in `ks`
(the first K of the predicted samples).
"""

from __future__ import annotations

import time
import warnings
from collections.abc import Callable, Mapping, Sequence

import numpy as np
import torch
from torch import Tensor

from features.config import FeatureConfig
from models.baselines import constant_velocity_from_history
from models.guidance import GuidanceConfig, goal_steps
from models.inputs import SCENE_ARRAYS, scene_batch
from models.metrics import displacement_metrics, spread_metrics, womd_metrics
from models.networks import BCMLP
from models.planner import Planner
from models.safety import (EVAL_BATCH_ARRAYS, SafetyConfig, agents_near_path, eval_batch,
                           has_eval_arrays, safety_metrics)

EVAL_ARRAYS = SCENE_ARRAYS + ("future", "future_valid", "future_heading")
SAFETY_ARRAYS = tuple(n for n in EVAL_BATCH_ARRAYS if n not in EVAL_ARRAYS)
"""The evaluation-only arrays the safety columns need (sample schema >= 2)."""
SAFETY_METRICS = ("collision_rate", "collision_best", "offroad_rate", "offroad_best",
                  "collision_or_offroad_rate", "collision_or_offroad_best",
                  "uncomfortable_rate", "uncomfortable_best", "offroad_unknown",
                  "offroad_lane_rate", "offroad_lane_best",
                  "max_lon_accel", "max_decel", "max_lat_accel", "max_lon_jerk", "max_jerk",
                  "agent_near_path")
"""Per-sample safety columns (NaN without the evaluation-only arrays of sample schema 3):
the share of the K plans that collide / leave the road (a box corner beyond a road edge) /
do either (a plan doing both counted once) / exceed a comfort limit, whether the
best-minADE plan does, the share of plan steps the road edges could not judge, the rate and
best-plan flag of off-road by lanes (farther than half a lane width from every drivable
centreline or across an edge, the previous rule), the comfort peaks averaged over the K
plans, and whether an agent comes within 10 m of the logged ego path (models.safety)."""
Predict = Callable[[dict[str, Tensor], Mapping[str, np.ndarray], int], np.ndarray]


def constant_velocity_predict(batch: dict[str, Tensor], arrays: Mapping[str, np.ndarray],
                              start: int) -> np.ndarray:
    """(B, 1, 80, 2): the ego's velocity at the current step, held."""
    return constant_velocity_from_history(batch["ego_history"].cpu().numpy())[:, None]


def bc_predict(model: BCMLP, goal_mode: str = "use") -> Predict:
    def predict(batch: dict[str, Tensor], arrays: Mapping[str, np.ndarray],
                start: int) -> np.ndarray:
        with torch.no_grad():
            return model.predict(batch, goal_mode).cpu().double().numpy()[:, None]
    return predict


def diffusion_predict(planner: Planner, k: int, num_steps: int | None, seed: int,
                      goal_mode: str = "use", noise_scale: float = 1.0,
                      cfg_weight: float = 0.0, guidance: GuidanceConfig | None = None,
                      goal: str = "route", features: FeatureConfig | None = None) -> Predict:
    """Samples K futures; the noise of a batch is seeded with seed + its first row.

    guidance: cost guidance; its costs are bound to the batch's scenes with every stored map
    polyline (the model may read fewer) and the `goal` kind's goal points, at the steps of
    the store's features config `features` (needed for route guidance; goal "none": no
    route cost).
    """
    goal_indices = None if features is None else goal_steps(goal, features)

    def predict(batch: dict[str, Tensor], arrays: Mapping[str, np.ndarray],
                start: int) -> np.ndarray:
        terms, schedule = [], None
        if guidance is not None:
            rows = slice(start, start + batch["ego_history"].shape[0])
            scene = scene_batch(arrays, rows, goal, 0, planner.device)
            terms, schedule = guidance.terms(scene, goal_indices), guidance.schedule
        out = planner.sample(batch, k=k, num_steps=num_steps, seed=seed + start,
                             goal_mode=goal_mode, noise_scale=noise_scale,
                             cfg_weight=cfg_weight, guidance=terms, guidance_schedule=schedule)
        return out.cpu().double().numpy()
    return predict


def ground_truth_predict(batch: dict[str, Tensor], arrays: Mapping[str, np.ndarray],
                         start: int) -> np.ndarray:
    """(B, 1, 80, 2): the logged future itself (the safety metrics' sanity floor; score it
    with ``truth=True`` so that only its valid steps count)."""
    n = batch["ego_history"].shape[0]
    return arrays["future"][start:start + n].astype(np.float64)[:, None]


def safety_columns(pred: np.ndarray, arrays: Mapping[str, np.ndarray],
                   rows: slice | np.ndarray, ks: Sequence[int], best_k: dict[int, np.ndarray],
                   truth: bool = False, config: SafetyConfig = SafetyConfig()
                   ) -> dict[int, dict[str, np.ndarray]]:
    """SAFETY_METRICS (B,) per K for pred (B, K_max, 80, 2) of `rows`; best_k[k] (B,) is
    the best-minADE plan among the first k. All NaN without the evaluation-only arrays."""
    b = len(pred)
    if not has_eval_arrays(arrays):
        return {k: {n: np.full(b, np.nan) for n in SAFETY_METRICS} for k in ks}
    batch = eval_batch(arrays, rows)
    valid = (torch.from_numpy(np.asarray(arrays["future_valid"][rows]))[:, None]
             if truth else None)
    m = {n: v.double().numpy() for n, v in safety_metrics(pred, batch, config, valid).items()}
    near = agents_near_path(torch.from_numpy(np.asarray(arrays["future"][rows])),
                            torch.from_numpy(np.asarray(arrays["future_valid"][rows])),
                            batch)["near_path"].double().numpy()
    out = {}
    for k in ks:
        first = {n: v[:, :k] for n, v in m.items()}
        pick = best_k[k][:, None]
        with np.errstate(invalid="ignore"), warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN comfort rows
            plans = ("collision", "offroad", "collision_or_offroad", "uncomfortable",
                     "offroad_lane")
            cols = {f"{n}_rate": first[n].mean(1) for n in plans}
            cols |= {f"{n}_best": np.take_along_axis(first[n], pick, 1)[:, 0] for n in plans}
            cols["offroad_unknown"] = first["offroad_unknown"].mean(1)
            cols |= {n: np.nanmean(first[n], 1) for n in ("max_lon_accel", "max_decel",
                                                          "max_lat_accel", "max_lon_jerk",
                                                          "max_jerk")}
        cols["agent_near_path"] = near
        out[k] = cols
    return out


def score(pred: np.ndarray, arrays: Mapping[str, np.ndarray], rows: slice | np.ndarray,
          ks: Sequence[int], truth: bool = False) -> dict[int, dict[str, np.ndarray]]:
    """Metrics (B,) per K in ks for predictions pred (B, K_max, 80, 2) of `rows` (`truth`:
    pred is the logged future, whose invalid steps are filled: the safety metrics count its
    valid steps only)."""
    gt = arrays["future"][rows].astype(np.float64)
    valid = arrays["future_valid"][rows]
    heading = arrays["future_heading"][rows].astype(np.float64)
    speed = np.linalg.norm(arrays["ego_history"][rows][:, -1, 4:6].astype(np.float64), axis=-1)
    out, best = {}, {}
    for k in ks:
        p = pred[:, :k]
        metrics = displacement_metrics(p, gt, valid)
        best[k] = metrics.pop("best_k_ade")
        metrics.update(womd_metrics(p, gt, valid, heading, speed))
        metrics.update(spread_metrics(p, gt, valid))
        out[k] = metrics
    for k, cols in safety_columns(pred[:, :max(ks)], arrays, rows, ks, best, truth).items():
        out[k].update(cols)
    return out


def evaluate(predict: Predict, arrays: Mapping[str, np.ndarray], goal: str,
             num_map_polylines: int, ks: Sequence[int], batch_scenes: int = 64,
             device: torch.device | str = "cpu", keep: Sequence[int] = (), truth: bool = False
             ) -> tuple[dict[int, dict[str, np.ndarray]], np.ndarray, dict[int, np.ndarray]]:
    """Predict and score every sample of in-memory split arrays (`truth`: see score).

    Returns (metrics per K: name -> (N,), wall seconds per scene (N,) (its batch's time /
    its batch's size), {position: (K, 80, 2) prediction} for the positions in `keep`).
    """
    n = len(arrays["future"])
    per_k: dict[int, list[dict[str, np.ndarray]]] = {k: [] for k in ks}
    times = np.zeros(n)
    kept: dict[int, np.ndarray] = {}
    for start in range(0, n, batch_scenes):
        rows = slice(start, min(n, start + batch_scenes))
        batch = scene_batch(arrays, rows, goal, num_map_polylines, device)
        t0 = time.perf_counter()
        pred = predict(batch, arrays, start)
        times[rows] = (time.perf_counter() - t0) / (rows.stop - start)
        for k, metrics in score(pred, arrays, rows, ks, truth).items():
            per_k[k].append(metrics)
        for p in keep:
            if start <= p < rows.stop:
                kept[p] = pred[p - start]
    merged = {k: {name: np.concatenate([m[name] for m in parts]) for name in parts[0]}
              for k, parts in per_k.items()} if n else {k: {} for k in ks}
    return merged, times, kept
