"""Scoring planners on a split: predictions in metres against the stored ground truth.

Predictions are decoded with the codec's full inverse (inside the Planner) and scored against
the raw `future` with `future_valid`, never against the PCA reconstruction of the future.
Each method is a `predict(scene_batch, arrays, start) -> (B, K, 80, 2)` function; batches of
scenes are predicted together and timed, and every sample gets the metrics for each K in `ks`
(the first K of the predicted samples).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping, Sequence

import numpy as np
import torch
from torch import Tensor

from models.baselines import constant_velocity_from_history
from models.inputs import SCENE_ARRAYS, scene_batch
from models.metrics import displacement_metrics, spread_metrics, womd_metrics
from models.networks import BCMLP
from models.planner import Planner

EVAL_ARRAYS = SCENE_ARRAYS + ("future", "future_valid", "future_heading")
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
                      guidance: float = 0.0) -> Predict:
    """Samples K futures; the noise of a batch is seeded with seed + its first row."""
    def predict(batch: dict[str, Tensor], arrays: Mapping[str, np.ndarray],
                start: int) -> np.ndarray:
        out = planner.sample(batch, k=k, num_steps=num_steps, seed=seed + start,
                             goal_mode=goal_mode, noise_scale=noise_scale, guidance=guidance)
        return out.cpu().double().numpy()
    return predict


def score(pred: np.ndarray, arrays: Mapping[str, np.ndarray], rows: slice | np.ndarray,
          ks: Sequence[int]) -> dict[int, dict[str, np.ndarray]]:
    """Metrics (B,) per K in ks for predictions pred (B, K_max, 80, 2) of `rows`."""
    gt = arrays["future"][rows].astype(np.float64)
    valid = arrays["future_valid"][rows]
    heading = arrays["future_heading"][rows].astype(np.float64)
    speed = np.linalg.norm(arrays["ego_history"][rows][:, -1, 4:6].astype(np.float64), axis=-1)
    out = {}
    for k in ks:
        p = pred[:, :k]
        metrics = displacement_metrics(p, gt, valid)
        metrics.pop("best_k_ade")
        metrics.update(womd_metrics(p, gt, valid, heading, speed))
        metrics.update(spread_metrics(p, gt, valid))
        out[k] = metrics
    return out


def evaluate(predict: Predict, arrays: Mapping[str, np.ndarray], goal: str,
             num_map_polylines: int, ks: Sequence[int], batch_scenes: int = 64,
             device: torch.device | str = "cpu", keep: Sequence[int] = ()
             ) -> tuple[dict[int, dict[str, np.ndarray]], np.ndarray, dict[int, np.ndarray]]:
    """Predict and score every sample of in-memory split arrays.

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
        for k, metrics in score(pred, arrays, rows, ks).items():
            per_k[k].append(metrics)
        for p in keep:
            if start <= p < rows.stop:
                kept[p] = pred[p - start]
    merged = {k: {name: np.concatenate([m[name] for m in parts]) for name in parts[0]}
              for k, parts in per_k.items()} if n else {k: {} for k in ks}
    return merged, times, kept
