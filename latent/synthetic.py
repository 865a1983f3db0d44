"""Smooth, plausible synthetic ego futures for tests and benchmarks (not WOMD data).

A unicycle model integrated at 0.1 s for 80 steps from the origin, heading +x (the ego frame):
speed from a mix of stopped / urban / highway regimes with a constant jerk-limited
acceleration, and curvature that is a constant plus a linear drift plus, for a share of the
samples, a smooth turn pulse (a Gaussian bump in time). Optional isotropic Gaussian noise
models localisation jitter. Deterministic for a seed.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np

from latent.arrays import FUTURE_STEPS, Chunk

DT = 0.1


def smooth_trajectories(
    n: int, seed: int | np.random.Generator = 0, noise_m: float = 0.0, turn_share: float = 0.3
) -> np.ndarray:
    """``(n, 80, 2)`` float64 futures in metres (waypoints at t = 0.1 .. 8.0 s)."""
    rng = np.random.default_rng(seed)
    t = np.arange(1, FUTURE_STEPS + 1) * DT  # (80,)
    regime = rng.choice(3, size=n, p=[0.15, 0.7, 0.15])  # stopped / urban / fast
    v0 = np.select(
        [regime == 0, regime == 1], [rng.uniform(0.0, 1.0, n), rng.uniform(2.0, 12.0, n)], rng.uniform(12.0, 20.0, n)
    )
    acc = rng.normal(0.0, 0.7, n)
    jerk = rng.normal(0.0, 0.1, n)
    speed = np.clip(v0[:, None] + acc[:, None] * t + 0.5 * jerk[:, None] * t**2, 0.0, 25.0)  # (n, 80)
    kappa = rng.normal(0.0, 0.002, n)[:, None] + rng.normal(0.0, 0.0003, n)[:, None] * t
    turning = rng.random(n) < turn_share
    peak = np.where(turning, rng.uniform(0.02, 0.1, n) * rng.choice([-1.0, 1.0], n), 0.0)
    centre = rng.uniform(1.0, 6.0, n)
    width = rng.uniform(0.5, 1.5, n)
    kappa = kappa + peak[:, None] * np.exp(-0.5 * ((t - centre[:, None]) / width[:, None]) ** 2)
    # Bound the yaw rate (|v kappa| <= 0.5 rad/s) so fast samples do not spin.
    yaw_rate = np.clip(speed * kappa, -0.5, 0.5)
    heading = np.cumsum(yaw_rate * DT, axis=1) - 0.5 * yaw_rate * DT  # midpoint heading of each step
    step = speed * DT
    xy = np.stack([np.cumsum(step * np.cos(heading), axis=1), np.cumsum(step * np.sin(heading), axis=1)], axis=-1)
    if noise_m > 0:
        xy = xy + rng.normal(0.0, noise_m, xy.shape)
    return xy


def truncated_valid(n: int, seed: int | np.random.Generator = 0, share: float = 0.1) -> np.ndarray:
    """``(n, 80)`` bool: all valid, except ``share`` of rows whose tail from a random step is invalid."""
    rng = np.random.default_rng(seed)
    valid = np.ones((n, FUTURE_STEPS), dtype=bool)
    rows = np.flatnonzero(rng.random(n) < share)
    first_invalid = rng.integers(1, FUTURE_STEPS, len(rows))
    valid[rows] = np.arange(FUTURE_STEPS)[None, :] < first_invalid[:, None]
    return valid


def iter_smooth_chunks(
    n: int, chunk_size: int = 65536, seed: int = 0, noise_m: float = 0.0, dtype: type = np.float32
) -> Iterator[Chunk]:
    """``n`` synthetic futures in chunks of ``chunk_size`` (as a store would serve them), all valid.

    Chunk ``i`` is generated from ``(seed, i)``, so the stream is deterministic for a given
    ``(n, chunk_size, seed)``.
    """
    for i, start in enumerate(range(0, n, chunk_size)):
        m = min(chunk_size, n - start)
        yield smooth_trajectories(m, np.random.default_rng([seed, i]), noise_m=noise_m).astype(dtype), None
