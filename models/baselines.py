"""The constant-velocity baseline (no training): the ego keeps its velocity at the current
step. The other baseline, the BC-MLP regressor, is models.networks.BCMLP."""

from __future__ import annotations

import numpy as np

from models.metrics import DT, FUTURE_STEPS


def constant_velocity(
    position: np.ndarray, velocity: np.ndarray, steps: int = FUTURE_STEPS, dt: float = DT
) -> np.ndarray:
    """Constant-velocity rollout: position (B, 2), velocity (B, 2) -> (B, steps, 2).

    Point i is position + velocity * (i + 1) * dt (i.e. the first point is one step ahead).
    """
    position = np.asarray(position, dtype=np.float64)
    velocity = np.asarray(velocity, dtype=np.float64)
    t = (np.arange(steps, dtype=np.float64) + 1.0) * dt  # (steps,)
    return position[:, None, :] + velocity[:, None, :] * t[None, :, None]


def constant_velocity_from_history(
    ego_history: np.ndarray, steps: int = FUTURE_STEPS, dt: float = DT
) -> np.ndarray:
    """Constant-velocity baseline from ego history (B, 11, 6) -> (B, steps, 2).

    Channels x, y, cos_heading, sin_heading, vx, vy; the last step (index -1 = 10) is current.
    """
    ego_history = np.asarray(ego_history, dtype=np.float64)
    if ego_history.ndim != 3 or ego_history.shape[-1] < 6:
        raise ValueError(f"ego_history must be (B, T_hist, 6), got {ego_history.shape}")
    current = ego_history[:, -1]
    return constant_velocity(current[:, 0:2], current[:, 4:6], steps=steps, dt=dt)
