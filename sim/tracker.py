"""Plan tracking: pure pursuit (curvature) + a PD speed controller with the plan's
acceleration as feedforward (numpy, float64, vectorised over B rollouts). Stateless (no
integral term), so a replan needs no reset.

A plan is ``(B, T, 2)`` (T = 80) scene-frame positions at steps t0+1..t0+T of the replan step
t0; ``elapsed`` = k steps since t0 (the ego is at step t0+k, the action moves it to t0+k+1).
The plan's own timing is the reference: plan point ``i`` is where the ego should be at plan
time i+1 (time 0 = the replan step).

- **Plan reference.** The plan smoothed by a Savitzky-Golay filter (9 steps, cubic:
  ``scipy.signal.savgol_filter``, so 10 Hz jitter of a logged or sampled plan does not reach
  the commands) and its velocity (the filter's derivative); the reference position
  ``r(k)`` and speed ``u(k)`` at plan time k (time 0 extrapolated back one step).
- **Longitudinal** (PD on the errors + the plan's acceleration as feedforward)::

      a = (u(k+1) - u(k)) / dt + k_v (u(k) - v) + k_s <r(k) - p, (cos h, sin h)>

  with the position error measured along the ego's heading. Gains: a critically damped
  error ``e'' + k_v e' + k_s e = 0`` of natural frequency ``omega`` = 2 rad/s:
  ``k_s = omega^2`` = 4 1/s^2, ``k_v = 2 omega`` = 4 1/s. A plan that stops pulls the ego to
  its stopping point and holds it there (the dynamics floor the speed at 0: no reverse).
- **Lateral** (geometric pure pursuit): the look-ahead distance
  ``L = clip(lookahead_s v, lookahead_min_m, lookahead_max_m)`` (1.0 s, 4 m, 25 m); the target
  is the first smoothed plan point from index k on at least L from the pursuit origin, else
  the point L beyond the plan's end along its final direction (from the last point >= 2 m
  before the end; the ego's heading for a plan that never moves). Curvature
  ``kappa = 2 sin(alpha) / l`` (alpha the target's bearing, l its distance): exact on a circle
  the ego is on. The bicycle model moves the ego along its current heading whatever kappa
  (:mod:`sim.dynamics`), so the pursuit starts from where this step ends, ``p1``, and from
  the heading the model's path has there, ``h + kappa d / 2`` (d the step's distance; solved
  by 3 fixed-point iterations, a contraction as d / L <= 0.1): without it a constant-curvature
  plan is followed about ``kappa d L / 2`` outside (0.17 m on a 30 m radius at 10 m/s).

The action is clipped to the bicycle limits (the one :func:`sim.dynamics.step` applies).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.signal import savgol_filter

from sim.dynamics import BicycleLimits, clip_action, step, wrap_angle

_EPS = 1e-6


@dataclass(frozen=True)
class TrackerConfig:
    """Gains of the plan tracker.

    Attributes:
        omega: natural frequency of the along-track error dynamics, rad/s
            (k_s = omega^2 on the position error, k_v = 2 omega on the speed error).
        lookahead_s: pure-pursuit look-ahead time, s (look-ahead distance = this x speed).
        lookahead_min_m, lookahead_max_m: bounds of the look-ahead distance, m.
        smooth_window, smooth_order: the Savitzky-Golay filter of the plan (steps, degree).
        end_direction_m: the direction beyond the plan's end is that of the last plan
            point from the last point at least this far before it, m.
    """

    omega: float = 2.0
    lookahead_s: float = 0.5
    lookahead_min_m: float = 2.5
    lookahead_max_m: float = 25.0
    smooth_window: int = 9
    smooth_order: int = 3
    end_direction_m: float = 2.0

    @property
    def k_s(self) -> float:
        """Gain on the along-track position error, 1/s^2."""
        return self.omega ** 2

    @property
    def k_v(self) -> float:
        """Gain on the speed error, 1/s."""
        return 2.0 * self.omega


def plan_reference(plan: np.ndarray, dt: float,
                   config: TrackerConfig = TrackerConfig()) -> tuple[np.ndarray, np.ndarray,
                                                                     np.ndarray]:
    """The plan's smoothed positions, and its reference positions and speeds by plan time.

    Args:
        plan: (B, T, 2) positions at plan times 1..T.

    Returns:
        smooth (B, T, 2) the Savitzky-Golay smoothed plan; ref_xy (B, T+1, 2) and
        ref_speed (B, T+1) at plan times 0..T (time 0 extrapolated back one step).
    """
    smooth = savgol_filter(plan, config.smooth_window, config.smooth_order, axis=-2,
                           mode="interp")
    vel = savgol_filter(plan, config.smooth_window, config.smooth_order, deriv=1,
                        delta=dt, axis=-2, mode="interp")
    speed = np.linalg.norm(vel, axis=-1)
    xy0 = smooth[:, 0] - vel[:, 0] * dt
    u0 = np.maximum(2.0 * speed[:, 0] - speed[:, 1], 0.0)
    return (smooth, np.concatenate([xy0[:, None], smooth], axis=1),
            np.concatenate([u0[:, None], speed], axis=1))


def _end_direction(smooth: np.ndarray, fallback: np.ndarray, min_m: float) -> np.ndarray:
    """Unit direction (B, 2) of the plan's end: from the last point at least ``min_m``
    before the end to the end; ``fallback`` (B, 2) for a plan that never moves that far."""
    back = smooth[:, -1:, :] - smooth
    far = np.linalg.norm(back, axis=-1) >= min_m
    idx = np.where(far, np.arange(smooth.shape[1]), -1).max(axis=-1)
    rows = np.arange(smooth.shape[0])
    vec = back[rows, np.maximum(idx, 0)]
    unit = vec / np.maximum(np.linalg.norm(vec, axis=-1), _EPS)[:, None]
    return np.where((idx >= 0)[:, None], unit, fallback)


def lookahead_point(smooth: np.ndarray, origin: np.ndarray, first: np.ndarray,
                    distance: np.ndarray, end_dir: np.ndarray) -> np.ndarray:
    """The pure-pursuit target (B, 2): the first plan point from index ``first`` (B,) on
    at least ``distance`` (B,) from ``origin`` (B, 2); where none is, the point
    ``distance`` beyond the plan's end along ``end_dir`` (B, 2)."""
    idx = np.arange(smooth.shape[1])
    far = (np.linalg.norm(smooth - origin[:, None], axis=-1) >= distance[:, None]) & (
        idx >= first[:, None])
    found = far.any(axis=-1)
    pick = np.argmax(far, axis=-1)
    rows = np.arange(smooth.shape[0])
    beyond = smooth[:, -1] + distance[:, None] * end_dir
    return np.where(found[:, None], smooth[rows, pick], beyond)


def track(state: np.ndarray, plan: np.ndarray, elapsed: int | np.ndarray,
          config: TrackerConfig = TrackerConfig(),
          limits: BicycleLimits = BicycleLimits()) -> tuple[np.ndarray, np.ndarray]:
    """The action that follows the plan from the current state.

    Args:
        state: (B, 4) ``[x, y, heading, speed]`` at step t0 + elapsed.
        plan: (B, T, 2) positions at steps t0+1..t0+T (scene frame), T >= smooth_window.
        elapsed: steps since the plan's start step t0, an int or (B,) ints in 0..T-1.
        config: gains; limits: the bicycle limits (and dt).

    Returns:
        accel (B,) m/s^2, curvature (B,) 1/m, within the limits.
    """
    state = np.asarray(state, dtype=np.float64)
    plan = np.asarray(plan, dtype=np.float64)
    b, horizon = plan.shape[:2]
    k = np.broadcast_to(np.clip(np.asarray(elapsed, dtype=np.int64), 0, horizon - 1), (b,))
    dt = limits.dt
    rows = np.arange(b)
    xy, h, v = state[:, :2], state[:, 2], state[:, 3]
    ego_dir = np.stack([np.cos(h), np.sin(h)], axis=-1)
    smooth, ref_xy, ref_speed = plan_reference(plan, dt, config)
    along = np.sum((ref_xy[rows, k] - xy) * ego_dir, axis=-1)
    accel = ((ref_speed[rows, k + 1] - ref_speed[rows, k]) / dt
             + config.k_v * (ref_speed[rows, k] - v) + config.k_s * along)
    accel = np.clip(accel, -limits.max_accel, limits.max_accel)
    # The step moves the ego along its current heading whatever the curvature: pursue from
    # where it will be (p1, see the module docstring).
    p1 = step(state, accel, np.zeros(b), limits)[:, :2]
    dist = np.linalg.norm(p1 - xy, axis=-1)
    look = np.clip(config.lookahead_s * v, config.lookahead_min_m, config.lookahead_max_m)
    end_dir = _end_direction(smooth, ego_dir, config.end_direction_m)
    rel = lookahead_point(smooth, p1, k, look, end_dir) - p1
    chord = np.maximum(np.linalg.norm(rel, axis=-1), _EPS)
    bearing = wrap_angle(np.arctan2(rel[:, 1], rel[:, 0]) - h)
    curvature = 2.0 * np.sin(bearing) / chord
    for _ in range(3):  # the tangent at p1 is h + kappa d / 2: a contraction (d / L <= 0.1)
        curvature = 2.0 * np.sin(bearing - 0.5 * curvature * dist) / chord
    return clip_action(accel, curvature, limits)
