"""Trajectory-prediction metrics (numpy only) and the constant-velocity baseline.

Conventions shared by every function here:

- ``pred``: (B, K, T, 2) float metres, K predicted futures per sample in the ego frame.
  T = 80 future steps: index ``i`` is track step ``11 + i`` (10 Hz, current step = 10).
- ``gt``: (B, T, 2) ground-truth future, same frame; ``gt_valid``: (B, T) bool.
- ``gt_heading``: (B, T) radians, ground-truth heading at each future step (same frame;
  need not be wrapped). ``current_speed``: (B,) m/s, ground-truth speed at the current step.

Every per-sample metric is returned as a (B,) array. A sample on which a metric is undefined
(no valid ground truth where it is measured) is NaN there, and ``summarise`` leaves it out of
that metric's mean and count.

The WOMD-style metrics follow ``WOMD_FORMAT.md`` ("The official motion-metric conventions"):
16 points at 2 Hz (track steps 15, 20, ..., 90), measured at 3 s / 5 s / 8 s (track steps
40 / 60 / 90), heading-aligned miss thresholds scaled by the current speed.
"""

from __future__ import annotations

from typing import Final

import numpy as np

FUTURE_STEPS: Final[int] = 80
DT: Final[float] = 0.1

# 2 Hz points: future index 5 (j + 1) - 1 = track step 10 + 5 (j + 1), j = 0..15.
WOMD_2HZ_INDICES: Final[np.ndarray] = np.arange(4, FUTURE_STEPS, 5)
WOMD_MEASUREMENT_INDICES: Final[dict[str, int]] = {"3s": 29, "5s": 49, "8s": 79}
# (lateral, longitudinal) miss thresholds in metres, before speed scaling.
WOMD_MISS_THRESHOLDS: Final[dict[str, tuple[float, float]]] = {
    "3s": (1.0, 2.0),
    "5s": (1.8, 3.6),
    "8s": (3.0, 6.0),
}
SPEED_SCALE_LOW_SPEED: Final[float] = 1.4  # m/s; at or below -> scale 0.5
SPEED_SCALE_HIGH_SPEED: Final[float] = 11.0  # m/s; at or above -> scale 1.0
SPEED_SCALE_MIN: Final[float] = 0.5
SPEED_SCALE_MAX: Final[float] = 1.0


def _errors(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """L2 error per prediction and step: pred (B, K, T, 2), gt (B, T, 2) -> (B, K, T)."""
    return np.linalg.norm(pred - gt[:, None], axis=-1)


def _masked_mean_over_steps(err: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Mean of err (B, K, T) over steps where valid (B, T); NaN where no step is valid -> (B, K).

    Invalid entries are zeroed with ``np.where`` so NaN/garbage there cannot leak in.
    """
    v = valid[:, None, :]
    total = np.where(v, err, 0.0).sum(axis=-1)
    count = v.sum(axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(count > 0, total / np.maximum(count, 1), np.nan)


def _min_over_k(x: np.ndarray) -> np.ndarray:
    """Min over axis 1 of (B, K); NaN rows (all-NaN) stay NaN, without warnings -> (B,)."""
    all_nan = np.isnan(x).all(axis=1)
    return np.where(all_nan, np.nan, np.min(np.where(np.isnan(x), np.inf, x), axis=1))


def _check_shapes(pred: np.ndarray, gt: np.ndarray, gt_valid: np.ndarray) -> None:
    if pred.ndim != 4 or pred.shape[-1] != 2:
        raise ValueError(f"pred must be (B, K, T, 2), got {pred.shape}")
    b, _, t, _ = pred.shape
    if gt.shape != (b, t, 2):
        raise ValueError(f"gt must be {(b, t, 2)}, got {gt.shape}")
    if gt_valid.shape != (b, t):
        raise ValueError(f"gt_valid must be {(b, t)}, got {gt_valid.shape}")


def displacement_metrics(
    pred: np.ndarray, gt: np.ndarray, gt_valid: np.ndarray, miss_threshold_m: float = 2.0
) -> dict[str, np.ndarray]:
    """Full-rate minADE / minFDE / miss over K predictions.

    pred (B, K, T, 2), gt (B, T, 2), gt_valid (B, T) bool. Returns (B,) arrays:

    - ``min_ade``: per k the mean L2 error over valid steps, min over k; NaN if no valid step.
    - ``best_k_ade``: int argmin of that ADE over k (0 where ADE is NaN).
    - ``min_fde``: L2 error at the last step (index T-1), min over k; NaN if it is invalid.
    - ``miss``: 1.0 if min_fde > miss_threshold_m else 0.0; NaN if the last step is invalid.

    Samples without a valid final step are NaN in FDE/miss (left out of those means) but are
    still included in minADE.
    """
    pred = np.asarray(pred, dtype=np.float64)
    gt = np.asarray(gt, dtype=np.float64)
    gt_valid = np.asarray(gt_valid, dtype=bool)
    _check_shapes(pred, gt, gt_valid)

    err = _errors(pred, gt)  # (B, K, T)
    ade = _masked_mean_over_steps(err, gt_valid)  # (B, K)
    min_ade = _min_over_k(ade)
    best_k = np.argmin(np.where(np.isnan(ade), np.inf, ade), axis=1).astype(np.int64)

    final_valid = gt_valid[:, -1]
    fde = np.where(final_valid, err[:, :, -1].min(axis=1), np.nan)
    miss = np.where(final_valid, (fde > miss_threshold_m).astype(np.float64), np.nan)
    return {"min_ade": min_ade, "min_fde": fde, "miss": miss, "best_k_ade": best_k}


def spread_metrics(pred: np.ndarray, gt: np.ndarray, gt_valid: np.ndarray
                   ) -> dict[str, np.ndarray]:
    """How the K samples sit around the truth, (B,) each:

    - ``mean_ade``: ADE of the samples' mean trajectory (is the distribution centred?);
    - ``sample_ade``: a sample's ADE, averaged over the K;
    - ``spread``: mean distance of a sample from the samples' mean, over the steps where
      the ground truth is valid (those the ADEs average over).

    Each is NaN where no ground-truth step is valid.
    """
    _check_shapes(pred, gt, gt_valid)
    mean = pred.mean(axis=1, keepdims=True)
    mean_ade = _masked_mean_over_steps(_errors(mean, gt), gt_valid)[:, 0]
    sample_ade = _masked_mean_over_steps(_errors(pred, gt), gt_valid).mean(axis=1)
    spread = _masked_mean_over_steps(np.linalg.norm(pred - mean, axis=-1),
                                     gt_valid).mean(axis=1)
    return {"mean_ade": mean_ade, "sample_ade": sample_ade, "spread": spread}


def speed_scale(speed: np.ndarray | float) -> np.ndarray:
    """WOMD miss-threshold scale from the current speed (m/s), same shape as ``speed``.

    0.5 below 1.4 m/s, 1.0 above 11 m/s, linear in between (continuous, so the boundary
    values 1.4 and 11 give exactly 0.5 and 1.0).
    """
    s = np.asarray(speed, dtype=np.float64)
    frac = (s - SPEED_SCALE_LOW_SPEED) / (SPEED_SCALE_HIGH_SPEED - SPEED_SCALE_LOW_SPEED)
    return SPEED_SCALE_MIN + (SPEED_SCALE_MAX - SPEED_SCALE_MIN) * np.clip(frac, 0.0, 1.0)


def heading_aligned_errors(
    pred_at: np.ndarray, gt_at: np.ndarray, heading_at: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Split displacement (pred - truth) into (lateral, longitudinal) w.r.t. the truth heading.

    pred_at (B, K, 2), gt_at (B, 2), heading_at (B,) radians -> two (B, K) arrays.
    Longitudinal is along (cos h, sin h); lateral along (-sin h, cos h) (positive = left).
    """
    d = pred_at - gt_at[:, None, :]
    c = np.cos(heading_at)[:, None]
    s = np.sin(heading_at)[:, None]
    lon = d[..., 0] * c + d[..., 1] * s
    lat = -d[..., 0] * s + d[..., 1] * c
    return lat, lon


def womd_metrics(
    pred: np.ndarray,
    gt: np.ndarray,
    gt_valid: np.ndarray,
    gt_heading: np.ndarray,
    current_speed: np.ndarray,
) -> dict[str, np.ndarray]:
    """WOMD-style minADE / minFDE / miss at 3 s, 5 s and 8 s (see WOMD_FORMAT.md).

    pred (B, K, 80, 2), gt (B, 80, 2), gt_valid (B, 80) bool, gt_heading (B, 80) rad,
    current_speed (B,) m/s. Returns (B,) arrays ``min_ade_<t>``, ``min_fde_<t>``, ``miss_<t>``
    for t in 3s, 5s, 8s:

    - minADE: per k the mean error over the valid 2 Hz points up to and including the
      measurement step, min over k; NaN if none is valid.
    - minFDE: error at the measurement step, min over k; NaN if the truth is invalid there.
    - miss: a prediction misses when |lat| > thr_lat * scale or |lon| > thr_lon * scale
      (strict); the sample is 1.0 only when all K miss; NaN if the truth is invalid there.
    """
    pred = np.asarray(pred, dtype=np.float64)
    gt = np.asarray(gt, dtype=np.float64)
    gt_valid = np.asarray(gt_valid, dtype=bool)
    gt_heading = np.asarray(gt_heading, dtype=np.float64)
    _check_shapes(pred, gt, gt_valid)
    if pred.shape[2] != FUTURE_STEPS:
        raise ValueError(f"womd_metrics needs {FUTURE_STEPS} future steps, got {pred.shape[2]}")
    if gt_heading.shape != gt_valid.shape:
        raise ValueError(f"gt_heading must be {gt_valid.shape}, got {gt_heading.shape}")

    err = _errors(pred, gt)  # (B, K, 80)
    scale = speed_scale(np.asarray(current_speed, dtype=np.float64).reshape(-1))  # (B,)
    out: dict[str, np.ndarray] = {}
    for name, idx in WOMD_MEASUREMENT_INDICES.items():
        points = WOMD_2HZ_INDICES[WOMD_2HZ_INDICES <= idx]
        ade = _masked_mean_over_steps(err[:, :, points], gt_valid[:, points])
        out[f"min_ade_{name}"] = _min_over_k(ade)

        valid_at = gt_valid[:, idx]
        out[f"min_fde_{name}"] = np.where(valid_at, err[:, :, idx].min(axis=1), np.nan)

        lat, lon = heading_aligned_errors(pred[:, :, idx], gt[:, idx], gt_heading[:, idx])
        thr_lat, thr_lon = WOMD_MISS_THRESHOLDS[name]
        s = scale[:, None]
        missed = (np.abs(lat) > thr_lat * s) | (np.abs(lon) > thr_lon * s)  # (B, K)
        out[f"miss_{name}"] = np.where(valid_at, missed.all(axis=1).astype(np.float64), np.nan)
    return out


def summarise(values: dict[str, np.ndarray]) -> dict[str, float | int]:
    """Aggregate per-sample metrics: values maps name -> (B,) array.

    Returns ``name`` -> nanmean over samples (NaN if none is non-NaN), ``n_<name>`` -> count
    of non-NaN samples, and ``n`` -> B (the number of samples). Integer-valued entries (such
    as ``best_k_ade``, an index rather than a metric) are not averaged.
    """
    out: dict[str, float | int] = {}
    n = 0
    for name, arr in values.items():
        raw = np.asarray(arr)
        n = max(n, raw.size)
        if not np.issubdtype(raw.dtype, np.floating):
            continue
        a = raw.astype(np.float64).reshape(-1)
        ok = ~np.isnan(a)
        count = int(ok.sum())
        out[name] = float(a[ok].mean()) if count else float("nan")
        out[f"n_{name}"] = count
    out["n"] = n
    return out
