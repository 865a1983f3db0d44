"""Per-sample scalars for the sample index (one Parquet row per sample).

Computed from the sample arrays alone (ego frame), so they can be recomputed from the store.

- ego_speed_mps: |(vx, vy)| at the current step (ego_history[-1]); 0 if invalid.
- future_path_length_m: length of the polyline current position -> future[0] -> ... ->
  future[last], `last` the last valid future step (interpolated gaps are straight lines
  between the valid points, so this is the path through the valid points); 0 with no valid
  future step.
- heading_change_rad: future_heading at the last valid future step (relative to the current
  heading, in [-pi, pi)); 0 with no valid future step.
- maneuver, in the spirit of the WOMD trajectory-type classification, from the displacement
  (dx, dy) = future[last] in the ego frame, the heading change dh and the final speed (from
  the last two points of the path):
    "stationary": |(dx, dy)| < STATIONARY_MAX_DISPLACEMENT_M (5 m) and max(current speed,
        final speed) < STATIONARY_MAX_SPEED_MPS (2 m/s), or no valid future;
    "straight":   |dh| < STRAIGHT_MAX_HEADING_RAD (pi/6, 30 deg) (lane changes included);
    "u_turn":     |dh| >= U_TURN_MIN_HEADING_RAD (5 pi/6, 150 deg), or |dh| >= pi/6 and
        dx < U_TURN_MAX_LONGITUDINAL_M (-5 m: it ends behind where it started);
    "left" / "right": dh >= pi/6 / dh <= -pi/6 otherwise.
- num_agents, num_parked, num_map_polylines: counts of valid entries (parked among agents);
  num_future_valid: valid future steps.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from features.config import STEP_S
from features.schema import AGENT_IS_PARKED

MANEUVERS = ("stationary", "straight", "left", "right", "u_turn")
STATIONARY_MAX_DISPLACEMENT_M = 5.0
STATIONARY_MAX_SPEED_MPS = 2.0
STRAIGHT_MAX_HEADING_RAD = np.pi / 6
U_TURN_MAX_LONGITUDINAL_M = -5.0
U_TURN_MIN_HEADING_RAD = 5 * np.pi / 6


def classify_maneuver(displacement_xy: np.ndarray, heading_change_rad: float,
                      current_speed_mps: float, final_speed_mps: float) -> str:
    """One of MANEUVERS (see the module docstring for the rule)."""
    dx, dy = float(displacement_xy[0]), float(displacement_xy[1])
    if (np.hypot(dx, dy) < STATIONARY_MAX_DISPLACEMENT_M
            and max(current_speed_mps, final_speed_mps) < STATIONARY_MAX_SPEED_MPS):
        return "stationary"
    dh = float(heading_change_rad)
    if abs(dh) < STRAIGHT_MAX_HEADING_RAD:
        return "straight"
    if abs(dh) >= U_TURN_MIN_HEADING_RAD or dx < U_TURN_MAX_LONGITUDINAL_M:
        return "u_turn"
    return "left" if dh > 0 else "right"


def sample_summary(sample: Mapping[str, Any]) -> dict[str, Any]:
    """The index-row scalars of one sample (numpy arrays or tensors accepted)."""
    a = {k: np.asarray(sample[k]) for k in ("ego_history", "ego_history_valid", "agents",
                                            "agents_valid", "map_valid", "future",
                                            "future_heading", "future_valid")}
    cur = a["ego_history"][-1].astype(np.float64)
    speed = float(np.hypot(cur[4], cur[5])) if a["ego_history_valid"][-1] else 0.0
    fv = a["future_valid"].astype(bool)
    valid_idx = np.flatnonzero(fv)
    if valid_idx.size:
        last = int(valid_idx[-1])
        path = np.concatenate([np.zeros((1, 2)), a["future"][:last + 1].astype(np.float64)])
        seg = np.hypot(*np.diff(path, axis=0).T)
        length = float(seg.sum())
        final_speed = float(seg[-1] / STEP_S)
        dh = float(a["future_heading"][last])
        maneuver = classify_maneuver(path[-1], dh, speed, final_speed)
    else:
        length, dh, maneuver = 0.0, 0.0, "stationary"
    av = a["agents_valid"].astype(bool)
    return {
        "ego_speed_mps": speed,
        "future_path_length_m": length,
        "heading_change_rad": dh,
        "maneuver": maneuver,
        "num_agents": int(av.sum()),
        "num_parked": int((av & (a["agents"][:, AGENT_IS_PARKED] > 0.5)).sum()),
        "num_map_polylines": int(a["map_valid"].astype(bool).sum()),
        "num_future_valid": int(fv.sum()),
    }
