"""Ego dynamics: waymax's invertible kinematic bicycle model (numpy, float64).

State ``(..., 4)`` = ``[x, y, heading, speed]`` (scene frame, metres, radians, m/s; speed >= 0,
no reversing). Action = (acceleration ``a`` m/s^2, curvature ``kappa`` 1/m), clipped to
:class:`BicycleLimits` (waymax ``InvertibleBicycleModel``: |a| <= 6, |kappa| <= 0.3).

One step of ``dt`` (:func:`step`), as waymax's forward model but with a stop instead of a
reverse::

    v' = max(v + a dt, 0)
    d  = (v + v') / 2 * tau,  tau = dt, or the time to stop -v / a where v + a dt < 0
       = v dt + a dt^2 / 2   (waymax's distance, when the speed stays positive)
    x' = x + d cos(h),  y' = y + d sin(h)   (along the heading at the step's start, as waymax)
    h' = wrap(h + kappa d)

:func:`inverse` is its exact inverse: ``a = (v' - v) / dt``, ``kappa = wrap(h' - h) / d`` with
``d = (v + v') dt / 2`` (0 where ``d`` is below 1e-9 m: a standing car has no curvature).

:func:`kinematic_infeasible` is waymax's kinematic infeasibility metric (``comfort.py``,
``KinematicsInfeasibilityMetric``) on a position/heading trajectory: the inverse model needs
|a| > max_accel + 1e-3 or |kappa| > max_curvature + 1e-3.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.signal import savgol_filter

from features.config import STEP_S

_MIN_DISTANCE_M = 1e-9
"""A step shorter than this has no defined curvature (the inverse returns 0)."""

KIM_TOLERANCE = 1e-3
"""waymax's ``_KIM_EPSILON``: a limit is exceeded only beyond limit + this."""


@dataclass(frozen=True)
class BicycleLimits:
    """The action limits of waymax's ``InvertibleBicycleModel``.

    Attributes:
        max_accel: |acceleration| bound, m/s^2.
        max_curvature: |curvature| bound, 1/m (1 / the smallest turning radius).
        dt: seconds per step (10 Hz).
    """

    max_accel: float = 6.0
    max_curvature: float = 0.3
    dt: float = STEP_S


KIM_LIMITS = BicycleLimits(max_accel=10.4, max_curvature=0.3)
"""waymax's kinematic-infeasibility metric thresholds (``KinematicsInfeasibilityMetric``:
max_acc 10.4 m/s^2, max_steering 0.3 1/m): wider in acceleration than the action limits."""


def wrap_angle(angle: np.ndarray) -> np.ndarray:
    """Angles wrapped to [-pi, pi)."""
    return (np.asarray(angle) + np.pi) % (2.0 * np.pi) - np.pi


def clip_action(accel: np.ndarray, curvature: np.ndarray,
                limits: BicycleLimits = BicycleLimits()) -> tuple[np.ndarray, np.ndarray]:
    """The action clipped to the limits: (accel (...), curvature (...))."""
    return (np.clip(accel, -limits.max_accel, limits.max_accel),
            np.clip(curvature, -limits.max_curvature, limits.max_curvature))


def step(state: np.ndarray, accel: np.ndarray, curvature: np.ndarray,
         limits: BicycleLimits = BicycleLimits()) -> np.ndarray:
    """One step of the bicycle model.

    Args:
        state: (B, 4) ``[x, y, heading, speed]``.
        accel, curvature: (B,) the action (clipped to ``limits`` here).
        limits: action limits and dt.

    Returns:
        (B, 4) the state ``dt`` later. A braking action that would reverse stops the car:
        the speed ends at 0 and the distance is the stopping distance ``v^2 / (2 |a|)``.
    """
    state = np.asarray(state, dtype=np.float64)
    a, kappa = clip_action(np.asarray(accel, dtype=np.float64),
                           np.asarray(curvature, dtype=np.float64), limits)
    x, y, h, v = np.moveaxis(state, -1, 0)
    v = np.maximum(v, 0.0)
    dt = limits.dt
    v_new = np.maximum(v + a * dt, 0.0)
    stops = v + a * dt < 0.0
    # Time moving in this step: dt, or the time to stop (a < 0 wherever `stops`).
    tau = np.where(stops, v / np.where(stops, -a, 1.0), dt)
    dist = 0.5 * (v + v_new) * tau
    out = np.stack([x + dist * np.cos(h), y + dist * np.sin(h),
                    wrap_angle(h + kappa * dist), v_new], axis=-1)
    return out


def rollout(state: np.ndarray, accel: np.ndarray, curvature: np.ndarray,
            limits: BicycleLimits = BicycleLimits()) -> np.ndarray:
    """Open-loop rollout of an action sequence: state (B, 4), accel, curvature (B, T) ->
    states (B, T, 4) after each step."""
    out = []
    for t in range(np.shape(accel)[-1]):
        state = step(state, accel[..., t], curvature[..., t], limits)
        out.append(state)
    return np.stack(out, axis=-2)


def inverse(states: np.ndarray,
            limits: BicycleLimits = BicycleLimits()) -> tuple[np.ndarray, np.ndarray]:
    """The actions that move each state to the next (the exact inverse of :func:`step` for
    actions within the limits whose speed stays positive; not clipped).

    Args:
        states: (..., T, 4) ``[x, y, heading, speed]``.

    Returns:
        accel (..., T-1) m/s^2, curvature (..., T-1) 1/m (0 where the step moves < 1e-9 m).
    """
    states = np.asarray(states, dtype=np.float64)
    h, v = states[..., 2], states[..., 3]
    return _actions(h, v, limits.dt)


def _actions(heading: np.ndarray, speed: np.ndarray,
             dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Inverse actions from headings and speeds (..., T): (..., T-1) each."""
    accel = np.diff(speed, axis=-1) / dt
    dist = 0.5 * (speed[..., 1:] + speed[..., :-1]) * dt
    moves = dist >= _MIN_DISTANCE_M
    dh = wrap_angle(np.diff(heading, axis=-1))
    curvature = np.where(moves, dh / np.where(moves, dist, 1.0), 0.0)
    return accel, curvature


def _fill_invalid(xy: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """xy (..., T, 2) with each invalid step replaced by the last valid one before it (the
    first valid one after it before any)."""
    t = np.arange(valid.shape[-1])
    last = np.maximum.accumulate(np.where(valid, t, -1), axis=-1)
    first = np.minimum.accumulate(np.where(valid, t, t.size)[..., ::-1], axis=-1)[..., ::-1]
    idx = np.where(last >= 0, last, np.minimum(first, t.size - 1))
    return np.take_along_axis(xy, idx[..., None], axis=-2)


def speed_from_positions(xy: np.ndarray, valid: np.ndarray, dt: float = STEP_S,
                         window: int = 5) -> np.ndarray:
    """Speed (..., T) m/s at each step from positions (..., T, 2): the norm of the
    Savitzky-Golay velocity (``window`` steps, quadratic; 10 Hz position jitter of 2 cm is
    4 m/s^2 of noise in a plain second difference, about 1 m/s^2 here), invalid steps filled
    by the nearest valid position first. A jump between steps t and t+1 therefore shows as
    an acceleration over the transitions t-2..t+2 (the symmetric filter puts none on
    t -> t+1 itself). Trajectories shorter than 3 steps: the backward difference."""
    xy = _fill_invalid(np.asarray(xy, dtype=np.float64), np.asarray(valid, dtype=bool))
    t_len = xy.shape[-2]
    window = min(window, t_len if t_len % 2 else t_len - 1)
    if window < 3:
        seg = np.linalg.norm(np.diff(xy, axis=-2), axis=-1) / dt
        return np.concatenate([seg[..., :1], seg], axis=-1)
    vel = savgol_filter(xy, window, 2, deriv=1, delta=dt, axis=-2, mode="interp")
    return np.linalg.norm(vel, axis=-1)


def kinematic_infeasible(xy: np.ndarray, heading: np.ndarray, valid: np.ndarray,
                         limits: BicycleLimits = KIM_LIMITS,
                         min_distance_m: float = 0.06,
                         speed: np.ndarray | None = None,
                         tolerance: float = KIM_TOLERANCE) -> np.ndarray:
    """waymax's kinematic infeasibility of each transition of a trajectory.

    The inverse bicycle model (:func:`inverse`) applied to the trajectory, with the speed
    from the positions (:func:`speed_from_positions`, smoothed as waymax's logged
    velocities are) unless ``speed`` is given (e.g. a rollout's speed channel). A
    transition is infeasible where |a| > max_accel + tolerance or |kappa| > max_curvature +
    tolerance; the curvature is judged only where the step moves at least
    ``min_distance_m`` (0.06 m: waymax's 0.6 m/s speed floor at 10 Hz; below it the logged
    heading's noise dominates), here measured as the distance between the two positions.

    Args:
        xy: (..., T, 2) positions; heading: (..., T) radians; valid: (..., T) bool.
        limits: thresholds (default waymax's metric: 10.4 m/s^2, 0.3 1/m) and dt.
        speed: optional (..., T) m/s.

    Returns:
        (..., T-1) bool: True where the transition t -> t+1 is infeasible (False where
        either end is invalid).
    """
    xy = np.asarray(xy, dtype=np.float64)
    heading = np.asarray(heading, dtype=np.float64)
    valid = np.asarray(valid, dtype=bool)
    speed = (speed_from_positions(xy, valid, limits.dt) if speed is None
             else np.asarray(speed, dtype=np.float64))
    accel, _ = _actions(heading, speed, limits.dt)
    step_len = np.linalg.norm(np.diff(xy, axis=-2), axis=-1)
    moves = step_len >= min_distance_m
    dh = wrap_angle(np.diff(heading, axis=-1))
    curvature = np.where(moves, np.abs(dh) / np.where(moves, step_len, 1.0), 0.0)
    ok = valid[..., 1:] & valid[..., :-1]
    bad = (np.abs(accel) > limits.max_accel + tolerance) | (
        curvature > limits.max_curvature + tolerance)
    return bad & ok
