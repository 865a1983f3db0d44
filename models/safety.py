"""Safety metrics of planned trajectories: collision, off-road and comfort (pure torch).

Everything is in the ego frame of the sample store (metres, seconds, radians; 10 Hz), and
vectorised over plans ``(B, K, T, 2)`` (B scenes, K plans each, T = 80 future steps: index
``i`` is 0.1 (i + 1) s after the current step). The ground truth comes from the store's
evaluation-only arrays (``features.schema.EVAL_ONLY_ARRAYS``: the agents' logged futures, the
ego's size, drivable lanes and road edges); it is for scoring only, never a model or guidance
input. Entry point: :func:`safety_metrics` on :func:`eval_batch`'s tensors.

- **Collision**: the ego's box (its stored length and width, centred on the planned
  position, heading = the plan's direction of travel: the direction of the smoothed
  velocity used for comfort, see :func:`plan_heading`) overlaps
  (separating-axis test, positive overlap area) the box of any agent of the scene at the same
  step where that agent's logged state is valid (its current length and width, its logged
  position and heading). Agents are replayed as logged (non-reactive), so a plan slower than
  the log can be hit from behind, and agents that appear after the current step are not in
  the store's slots and are not checked.
- **Off-road**: a planned position farther than ``lane_half_width_m`` (1.85 m: half of a
  3.7 m lane, the US 12 ft standard; the synthetic lanes are 3.3-3.9 m wide; WOMD stores no
  lane widths) from every drivable lane centreline (lanes that are not bike lanes), or a
  plan step (the segment from the previous position, the first from the current one) that
  crosses a road edge, unless **both** its ends are within ``edge_lane_tolerance_m`` (0.5 m)
  of a drivable centreline. Both, not either: lanes may cut curb corners in turns (the
  synthetic right-turn lanes do), so a step that follows a lane across an edge is on the
  road; a step that starts on a lane and ends off it across an edge is the departure the
  metric is for (cutting a corner more than the lane does, leaving across a curb or median
  beside the lane), and excusing it would miss exactly the departures where an edge runs
  near a centreline. The first step's start, the current position, is measured too (not
  assumed on a lane). A position is only judged where the stored map covers it: inside the
  convex hull of the stored lane and edge points (a plan past the end of the mapped area is
  not off-road, it is unknown) and nearer to the ego than ``eval_map_radius`` minus the half
  width (edges: both segment ends nearer than the edge radius); ``offroad_unknown`` is the
  share of steps that could not be judged.
- **Collision or off-road**: a plan that collides, leaves the road or both, counted once.
- **Comfort** (nuPlan's ``ego_is_comfortable`` thresholds,
  ``models.geometry.ComfortLimits``): along the ego's logged history (11 steps) followed by
  the plan, Savitzky-Golay derivatives (window ``savgol_window`` = 9 steps = 0.8 s, cubic)
  give velocity and acceleration; longitudinal / lateral acceleration are its components
  along / across the travel direction, longitudinal jerk the derivative of the longitudinal
  acceleration (quadratic fit), jerk magnitude the third derivative's norm. Limits:
  longitudinal acceleration in [-4.05, 2.40] m/s^2, |lateral| <= 4.89 m/s^2, |longitudinal
  jerk| <= 4.13 m/s^3, |jerk| <= 8.37 m/s^3, checked at the plan's steps. A plan that does
  not continue the history (e.g. starts at rest while the ego moves) is uncomfortable, as it
  would be to drive.

``plan_valid`` (B, K, T) restricts every metric to the steps where it is true (used for the
ground truth as a plan, whose invalid steps are filled): collisions and off-road are checked
there only, and a comfort value only counts where its whole derivative window is valid.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from features.config import HISTORY_STEPS as HISTORY
from features.schema import AGENT_LENGTH, AGENT_WIDTH, EGO_CHANNELS
from models.geometry import (DT, ComfortLimits, boxes_overlap, inside_convex, motion_direction,
                             plan_heading, polyline_distance, previous_positions,
                             savgol_derivative, step_crossings)

NEAR_PATH_M = 10.0

EVAL_BATCH_ARRAYS = ("ego_history", "ego_history_valid", "agents", "agents_valid",
                     "eval_agents_future", "eval_agents_future_heading",
                     "eval_agents_future_valid", "eval_ego_size", "eval_lanes",
                     "eval_lanes_valid", "eval_road_edges", "eval_road_edges_valid",
                     "eval_map_radius")
"""Store arrays :func:`eval_batch` reads."""

_EGO_XY = [EGO_CHANNELS.index("x"), EGO_CHANNELS.index("y")]
_EGO_V = [EGO_CHANNELS.index("vx"), EGO_CHANNELS.index("vy")]


@dataclass(frozen=True)
class SafetyConfig:
    """Thresholds of the safety metrics (see the module docstring).

    Attributes:
        lane_half_width_m: off-road beyond this distance from every drivable centreline.
        edge_lane_tolerance_m: a road-edge crossing does not count when both ends of the
            step are this close to a drivable centreline (a lane that cuts a curb corner).
        min_motion_m: a step moving less than this (0.05 m = 0.5 m/s) keeps the previous
            heading (the current heading, 0, before the first real motion).
        comfort: nuPlan's comfort limits (the ones the guidance's comfort cost uses).
        savgol_window: odd number of 10 Hz steps of the derivative filter.
    """

    lane_half_width_m: float = 1.85
    edge_lane_tolerance_m: float = 0.5
    min_motion_m: float = 0.05
    comfort: ComfortLimits = ComfortLimits()
    savgol_window: int = 9

    def __post_init__(self) -> None:
        if self.savgol_window < 5 or self.savgol_window % 2 == 0:
            raise ValueError(f"savgol_window: must be odd and >= 5, got {self.savgol_window}")


def has_eval_arrays(arrays: Mapping[str, object]) -> bool:
    """Whether store arrays hold the evaluation-only ground truth (sample schema >= 2)."""
    return all(n in arrays for n in EVAL_BATCH_ARRAYS)


def eval_batch(arrays: Mapping[str, np.ndarray], rows: slice | np.ndarray,
               device: torch.device | str = "cpu") -> dict[str, Tensor]:
    """The rows of in-memory store arrays that :func:`safety_metrics` reads, as float64 /
    bool tensors on `device` (lanes and edges trimmed to the batch's valid pieces: they are
    stored nearest first)."""
    out = {}
    for n in EVAL_BATCH_ARRAYS:
        a = np.asarray(arrays[n][rows])
        if n in ("eval_lanes", "eval_road_edges", "eval_lanes_valid", "eval_road_edges_valid"):
            v = np.asarray(arrays[n.removesuffix("_valid") + "_valid"][rows])
            a = a[:, :max(1, int(v.sum(axis=1).max(initial=0)))]
        t = torch.from_numpy(np.ascontiguousarray(a))
        out[n] = (t if t.dtype == torch.bool else t.double()).to(device)
    out["map_hull"] = torch.from_numpy(map_hulls(arrays, rows)).double().to(device)
    return out


def map_hulls(arrays: Mapping[str, np.ndarray], rows: slice | np.ndarray) -> np.ndarray:
    """(B, H, 2) counter-clockwise convex hull of each scene's stored lane and road-edge
    points (padded by repeating the last vertex; all zeros for fewer than 3 points)."""
    from scipy.spatial import ConvexHull, QhullError

    lanes, lv = arrays["eval_lanes"][rows], arrays["eval_lanes_valid"][rows]
    edges, ev = arrays["eval_road_edges"][rows], arrays["eval_road_edges_valid"][rows]
    hulls = []
    for i in range(len(lanes)):
        pts = np.concatenate([lanes[i][lv[i]].reshape(-1, 2), edges[i][ev[i]].reshape(-1, 2)])
        try:
            hulls.append(pts[ConvexHull(pts.astype(np.float64)).vertices]
                         if len(pts) >= 3 else np.zeros((1, 2)))
        except QhullError:  # collinear points: no area to judge
            hulls.append(np.zeros((1, 2)))
    h = max(len(x) for x in hulls) if hulls else 1
    return np.stack([np.concatenate([x, np.repeat(x[-1:], h - len(x), axis=0)])
                     for x in hulls]) if hulls else np.zeros((0, 1, 2))


# ---------------------------------------------------------------- collision


def collisions(plans: Tensor, heading: Tensor, batch: Mapping[str, Tensor],
               plan_valid: Tensor) -> Tensor:
    """(B, K, T) bool: the ego's box overlaps a valid agent's logged box at that step.

    Only (plan step, agent) pairs whose centres are nearer than the sum of the boxes' half
    diagonals can overlap; the separating-axis test runs on those alone."""
    fut = batch["eval_agents_future"][:, None]                 # (B, 1, A, T, 2)
    fv = batch["eval_agents_future_valid"][:, None]            # (B, 1, A, T)
    size_a = batch["agents"][..., [AGENT_LENGTH, AGENT_WIDTH]]     # (B, A, 2)
    size_e = batch["eval_ego_size"]                             # (B, 2)
    reach = 0.5 * (torch.linalg.vector_norm(size_a, dim=-1)[:, None, :, None]
                   + torch.linalg.vector_norm(size_e, dim=-1)[:, None, None, None])
    gap = torch.linalg.vector_norm(plans[:, :, None] - fut, dim=-1)   # (B, K, A, T)
    cand = (gap < reach) & fv & plan_valid[:, :, None]
    b, k, a, t = cand.nonzero(as_tuple=True)
    hit = torch.zeros_like(cand)
    if b.numel():
        hit[b, k, a, t] = boxes_overlap(
            plans[b, k, t], heading[b, k, t], size_e[b],
            batch["eval_agents_future"][b, a, t], batch["eval_agents_future_heading"][b, a, t],
            size_a[b, a])
    return hit.any(dim=2)


# ---------------------------------------------------------------- off-road

def offroad(plans: Tensor, batch: Mapping[str, Tensor], plan_valid: Tensor,
            config: SafetyConfig) -> tuple[Tensor, Tensor]:
    """((B, K, T) bool off-road, (B, K, T) bool judged) for plans (B, K, T, 2)."""
    half_width = config.lane_half_width_m
    radius = batch["eval_map_radius"]                                       # (B, 2)
    lanes, lanes_valid = batch["eval_lanes"], batch["eval_lanes_valid"]
    r_plan = torch.linalg.vector_norm(plans, dim=-1)
    on_map = inside_convex(plans, batch["map_hull"])
    judged = on_map & (r_plan + half_width < radius[:, 0, None, None]) & plan_valid
    dist = polyline_distance(plans, lanes, lanes_valid, half_width)          # (B, K, T)
    # the step ends before each position: the previous one, the current position first
    prev_r = torch.linalg.vector_norm(previous_positions(plans), dim=-1)
    here = polyline_distance(plans.new_zeros(plans.shape[0], 1, 1, 2), lanes, lanes_valid,
                             half_width).expand(-1, plans.shape[1], -1)     # (B, K, 1)
    prev_d = torch.cat([here, dist[..., :-1]], dim=-1)
    edge_judged = judged & (torch.maximum(r_plan, prev_r) < radius[:, 1, None, None])
    crossing = step_crossings(plans, batch["eval_road_edges"], batch["eval_road_edges_valid"])
    on_lane = torch.maximum(dist, prev_d) <= config.edge_lane_tolerance_m  # both ends
    off = judged & (dist > half_width) | edge_judged & crossing & ~on_lane
    return off, judged


# ---------------------------------------------------------------- comfort


def ego_history_xy(batch: Mapping[str, Tensor]) -> Tensor:
    """(B, 11, 2) the ego's logged positions, steps current-10 .. current (invalid steps:
    the current velocity held backwards)."""
    hist = batch["ego_history"][..., _EGO_XY]                         # (B, 11, 2)
    v0 = batch["ego_history"][:, -1, _EGO_V]                          # (B, 2)
    back = torch.arange(-HISTORY + 1, 1, device=hist.device, dtype=hist.dtype) * DT
    cv = back[None, :, None] * v0[:, None, :]
    return torch.where(batch["ego_history_valid"][..., None], hist, cv)


def _with_history(plans: Tensor, batch: Mapping[str, Tensor]) -> Tensor:
    """(B, K, 11 + T, 2): the ego's history followed by the plans."""
    hist = ego_history_xy(batch).to(plans)
    return torch.cat([hist[:, None].expand(-1, plans.shape[1], -1, -1), plans], dim=-2)


def comfort(plans: Tensor, batch: Mapping[str, Tensor], plan_valid: Tensor,
            config: SafetyConfig) -> dict[str, Tensor]:
    """Per plan (B, K): max longitudinal acceleration, max deceleration (positive m/s^2),
    max |lateral acceleration|, max |longitudinal jerk|, max |jerk|, and `uncomfortable`
    (any beyond its limit). NaN / False where no step counts."""
    w = config.savgol_window
    series = _with_history(plans, batch)                              # (B, K, S, 2)
    xy = series.movedim(-1, 0)                                        # (2, B, K, S)
    vel = savgol_derivative(xy, w, 3, 1)
    acc = savgol_derivative(xy, w, 3, 2)
    jerk = savgol_derivative(xy, w, 3, 3)
    hx, hy = motion_direction(vel, config.min_motion_m)  # the travel direction
    s_len = series.shape[-2]
    lon = acc[0] * hx + acc[1] * hy
    lat = acc[1] * hx - acc[0] * hy
    lon_jerk = savgol_derivative(lon, w, 2, 1)
    jerk_mag = torch.linalg.vector_norm(jerk, dim=0)
    # A value counts at a plan step whose whole window is valid (history always counts).
    valid = torch.cat([torch.ones_like(plan_valid[..., :1]).expand(-1, -1, HISTORY),
                       plan_valid], dim=-1).to(plans.dtype)
    h = w // 2
    start = (torch.arange(s_len, device=plans.device) - h).clamp(0, s_len - w)
    ok = valid.unfold(-1, w, 1)[..., start, :].amin(-1) > 0          # (B, K, S)
    ok[..., :HISTORY] = False

    def peak(x: Tensor) -> Tensor:
        m = torch.where(ok, x, -torch.inf).amax(dim=-1)
        return torch.where(torch.isinf(m), torch.nan, m)

    out = {"max_lon_accel": peak(lon), "max_decel": peak(-lon), "max_lat_accel": peak(lat.abs()),
           "max_lon_jerk": peak(lon_jerk.abs()), "max_jerk": peak(jerk_mag)}
    lim = config.comfort
    bad = ((out["max_lon_accel"] > lim.max_lon_accel)
           | (out["max_decel"] > -lim.min_lon_accel)
           | (out["max_lat_accel"] > lim.max_abs_lat_accel)
           | (out["max_lon_jerk"] > lim.max_abs_lon_jerk)
           | (out["max_jerk"] > lim.max_abs_jerk))
    out["uncomfortable"] = bad  # NaN comparisons are False
    return out


# ---------------------------------------------------------------- entry points


def safety_metrics(plans: Tensor | np.ndarray, batch: Mapping[str, Tensor],
                   config: SafetyConfig = SafetyConfig(), plan_valid: Tensor | None = None
                   ) -> dict[str, Tensor]:
    """Safety metrics of K plans per scene.

    Args:
        plans: (B, K, 80, 2) planned ego centre positions in metres, ego frame (a
            ``Planner.sample`` output); numpy or torch, any float dtype (computed in float64
            on batch's device).
        batch: ``eval_batch(arrays, rows)`` of the same B scenes.
        config: thresholds.
        plan_valid: optional (B, K, 80) bool (or broadcastable), steps that count.

    Returns (torch, on batch's device), per plan (B, K):
        ``collision`` bool, ``collision_step`` int64 (first colliding step, -1 none),
        ``offroad`` bool, ``collision_or_offroad`` bool (either or both), ``offroad_unknown``
        float (share of the counted steps the map did not cover), ``max_lon_accel``,
        ``max_decel``, ``max_lat_accel`` (m/s^2), ``max_lon_jerk``, ``max_jerk`` (m/s^3),
        ``uncomfortable`` bool.
    """
    device = batch["eval_ego_size"].device
    plans = torch.as_tensor(plans).to(device=device, dtype=torch.float64)
    if plans.ndim != 4 or plans.shape[-1] != 2 or plans.shape[0] != batch["agents"].shape[0]:
        raise ValueError(f"plans must be (B, K, T, 2) with B = {batch['agents'].shape[0]}, "
                         f"got {tuple(plans.shape)}")
    shape = plans.shape[:-1]
    valid = (torch.ones(shape, dtype=torch.bool, device=device) if plan_valid is None
             else torch.as_tensor(plan_valid, device=device).bool().expand(shape))
    heading = plan_heading(plans, config.min_motion_m, ego_history_xy(batch).to(plans),
                           config.savgol_window)
    hit = collisions(plans, heading, batch, valid)
    steps = torch.arange(shape[-1], device=device).expand(shape)
    first = torch.where(hit, steps, shape[-1]).amin(dim=-1)
    off, judged = offroad(plans, batch, valid, config)
    counted = valid.sum(-1).clamp(min=1)
    out = {"collision": hit.any(-1), "collision_step": torch.where(first < shape[-1], first, -1),
           "offroad": off.any(-1), "collision_or_offroad": hit.any(-1) | off.any(-1),
           "offroad_unknown": (valid & ~judged).sum(-1).double() / counted}
    out.update(comfort(plans, batch, valid, config))
    return out


def agents_near_path(future: Tensor, future_valid: Tensor, batch: Mapping[str, Tensor],
                     radius_m: float = NEAR_PATH_M) -> dict[str, Tensor]:
    """How close the scene's agents come to the logged ego path, (B,) each:

    ``near_path``: an agent at a valid logged step within `radius_m` of any valid point of
    the ego's logged future path (any time); ``near_ego``: ... of the ego at the same step;
    ``min_gap_m``: the smallest same-step distance between centres (inf: none).
    """
    fut = batch["eval_agents_future"]                                   # (B, A, T, 2)
    fv = batch["eval_agents_future_valid"]
    gt = future.to(fut)
    gv = future_valid.to(fut.device).bool()
    d_any = torch.cdist(fut.flatten(1, 2), gt)                          # (B, A*T, T)
    ok = fv.flatten(1)[..., None] & gv[:, None, :]
    near_path = (torch.where(ok, d_any, torch.inf) <= radius_m).flatten(1).any(-1)
    d_same = torch.linalg.vector_norm(fut - gt[:, None], dim=-1)         # (B, A, T)
    d_same = torch.where(fv & gv[:, None], d_same, torch.inf)
    gap = d_same.flatten(1).amin(-1)
    return {"near_path": near_path, "near_ego": gap <= radius_m, "min_gap_m": gap}
