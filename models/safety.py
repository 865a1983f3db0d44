"""Safety metrics of planned trajectories: collision, off-road and comfort (pure torch).

Everything is in the ego frame of the sample store (metres, seconds, radians; 10 Hz), and
vectorised over plans ``(B, K, T, 2)`` (B scenes, K plans each, T = 80 future steps: index
``i`` is 0.1 (i + 1) s after the current step). The ground truth comes from the store's
evaluation-only arrays (``features.schema.EVAL_ONLY_ARRAYS``: the agents' logged futures, the
ego's size, drivable lanes and road edges); it is for scoring only, never a model or guidance
input. Entry point: :func:`safety_metrics` on :func:`eval_batch`'s tensors.

- **Collision**: the ego's box (its stored length and width, centred on the planned
  position, heading = the plan's direction of travel: the direction of the 9-step cubic
  Savitzky-Golay velocity along history and plan, held below 0.5 m/s, the current heading
  before the plan first moves faster, so that a jitter of the logged history never sets
  it; see :func:`plan_heading`) overlaps (separating-axis test, positive overlap area) the
  box of any agent of the scene at the same step where that agent's logged state is valid
  (its current length and width, its logged position and heading). Agents are replayed as
  logged (non-reactive), so a plan slower than the log can be hit from behind, and agents
  that appear after the current step are not in the store's slots and are not checked.
- **Off-road** (the headline; the field's definition: waymax ``offroad``, the Waymo
  sim-agents metric's distance to road edges): a plan step is off-road when a corner of
  the ego's box (as for collision) has a positive signed distance to the road edges,
  :func:`models.geometry.edge_signed_distance`: WOMD draws road edges with the road on
  their left, a point's distance to its nearest edge is positive on the right (off the
  road). Only the road-edge points within ``edge_max_dz_m`` (3 m) of the ego's ground height
  at the current step count, so an overpass or the road under it is not the ego's road
  edge. A step is judged where the stored map covers every corner: the box centre inside
  the convex hull of the stored lane and edge points, and each corner's distance from the
  ego plus its distance to the nearest edge below the road-edge radius (``eval_map_radius``:
  every edge piece nearer is stored); ``offroad_unknown`` is the share of steps not judged.
- **Off-road by lanes** (``offroad_lane``, the previous rule, kept for comparison): a
  planned position farther than ``lane_half_width_m`` (1.85 m: half of a 3.7 m lane; WOMD
  stores no lane widths) from every drivable lane centreline (lanes that are not bike
  lanes), or a plan step (from the previous position, the first from the current one)
  that crosses a road edge unless **both** its ends are within ``edge_lane_tolerance_m``
  (0.5 m) of a drivable centreline; judged inside the hull and nearer than the lane radius
  minus the half width (edges: both step ends nearer than the edge radius).
- **Collision or off-road**: a plan that collides, leaves the road (headline) or both,
  counted once.
- **Comfort** (nuPlan's ``ego_is_comfortable`` thresholds,
  ``models.geometry.ComfortLimits``, unchanged): along the ego's logged history (11 steps)
  followed by the plan, velocity and acceleration are the first and second derivatives of a
  cubic Savitzky-Golay fit to the positions over ``comfort_window`` = 15 steps (1.4 s:
  the window of nuPlan's own jerk filter), so that 10 Hz tracking noise is not
  differentiated into jerk: the calibrated noise of real WOMD tracks
  (``womd_curation.synthetic.noise``) alone gives 99th-percentile peaks below a quarter of
  every limit, where the previous 9-step cubic fit put 23% of noise-only tracks beyond a
  limit. Longitudinal / lateral acceleration are the acceleration's components along /
  across the travel direction (held below 0.5 m/s); longitudinal jerk is the derivative of
  the longitudinal acceleration and jerk that of the acceleration's magnitude (nuPlan's
  ``ego_jerk``), both by nuPlan's filter (quadratic, 15 steps). The travel direction is the
  logged heading along the history and the smoothed velocity's along the plan, held below
  0.5 m/s (the current heading before the plan first moves). Every derivative takes, at
  the plan's last 7 steps, the value of the last centred window (a fit evaluated off its
  centre is biased on a turn and amplifies noise). Limits: longitudinal acceleration in
  [-4.05, 2.40] m/s^2, |lateral| <= 4.89 m/s^2, |longitudinal jerk| <= 4.13 m/s^3,
  |jerk| <= 8.37 m/s^3, checked at the plan's steps. A plan that does not continue the
  history (e.g. starts at rest while the ego moves) is uncomfortable, as it would be to
  drive.

``plan_valid`` (B, K, T) restricts every metric to the steps where it is true (used for the
ground truth as a plan, whose invalid steps are filled): collisions and off-road are checked
there only, and a comfort value only counts where every position it is computed from (the
window of its filter, twice for the jerks) is a valid plan step or a valid history step.
The history's invalid steps are interpolated from its valid ones (for the heading).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from features.config import HISTORY_STEPS as HISTORY
from features.schema import AGENT_LENGTH, AGENT_WIDTH, EGO_CHANNELS
from models.geometry import (DT, ComfortLimits, box_corners, boxes_overlap,
                             edge_signed_distance, inside_convex, motion_direction,
                             plan_heading, polyline_distance, previous_positions,
                             savgol_derivative, step_crossings)

NEAR_PATH_M = 10.0

EVAL_BATCH_ARRAYS = ("ego_history", "ego_history_valid", "agents", "agents_valid",
                     "eval_agents_future", "eval_agents_future_heading",
                     "eval_agents_future_valid", "eval_ego_size", "eval_lanes",
                     "eval_lanes_valid", "eval_road_edges", "eval_road_edges_valid",
                     "eval_road_edges_z", "eval_road_edges_ends", "eval_road_edges_ends_valid",
                     "eval_map_radius")
"""Store arrays :func:`eval_batch` reads."""

_EGO_XY = [EGO_CHANNELS.index("x"), EGO_CHANNELS.index("y")]
_EGO_V = [EGO_CHANNELS.index("vx"), EGO_CHANNELS.index("vy")]
_EGO_HEADING = [EGO_CHANNELS.index("cos_heading"), EGO_CHANNELS.index("sin_heading")]


@dataclass(frozen=True)
class SafetyConfig:
    """Thresholds of the safety metrics (see the module docstring).

    Attributes:
        edge_max_dz_m: road-edge points higher or lower than this above the ego's ground
            (at the current step) are another level's (an overpass) and do not count.
        lane_half_width_m: off-road by lanes beyond this distance from every drivable
            centreline.
        edge_lane_tolerance_m: off-road by lanes: a road-edge crossing does not count when
            both ends of the step are this close to a drivable centreline.
        min_motion_m: a step moving less than this (0.05 m = 0.5 m/s) keeps the previous
            heading (the current heading, 0, before the first real motion).
        comfort: nuPlan's comfort limits (the ones the guidance's comfort cost uses).
        savgol_window: odd number of 10 Hz steps of the heading's velocity filter (cubic).
        comfort_window, comfort_order: the comfort derivatives' Savitzky-Golay filter (the
            positions' fit); jerk_order: the order of the jerks' fit (to accelerations).
    """

    edge_max_dz_m: float = 3.0
    lane_half_width_m: float = 1.85
    edge_lane_tolerance_m: float = 0.5
    min_motion_m: float = 0.05
    comfort: ComfortLimits = ComfortLimits()
    savgol_window: int = 9
    comfort_window: int = 15
    comfort_order: int = 3
    jerk_order: int = 2

    def __post_init__(self) -> None:
        for name in ("savgol_window", "comfort_window"):
            w = getattr(self, name)
            if w < 5 or w % 2 == 0 or w > 41:
                raise ValueError(f"{name}: must be odd, in 5..41, got {w}")
        for name in ("comfort_order", "jerk_order"):
            if not 2 <= getattr(self, name) < self.comfort_window:
                raise ValueError(f"{name}: must be >= 2 and < comfort_window, got "
                                 f"{getattr(self, name)}")
        if self.edge_max_dz_m <= 0:
            raise ValueError(f"edge_max_dz_m: must be > 0, got {self.edge_max_dz_m}")


def has_eval_arrays(arrays: Mapping[str, object]) -> bool:
    """Whether store arrays hold the evaluation-only ground truth (sample schema >= 3)."""
    return all(n in arrays for n in EVAL_BATCH_ARRAYS)


def eval_batch(arrays: Mapping[str, np.ndarray], rows: slice | np.ndarray,
               device: torch.device | str = "cpu") -> dict[str, Tensor]:
    """The rows of in-memory store arrays that :func:`safety_metrics` reads, as float64 /
    bool tensors on `device` (lanes and edges trimmed to the batch's valid pieces: they are
    stored nearest first)."""
    out = {}
    for n in EVAL_BATCH_ARRAYS:
        a = np.asarray(arrays[n][rows])
        kind = next((k for k in ("eval_lanes", "eval_road_edges") if n.startswith(k)), None)
        if kind is not None:
            v = np.asarray(arrays[f"{kind}_valid"][rows])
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
    """(B, K, T) bool: the ego's box overlaps a valid agent's logged box at that step."""
    return collision_pairs(plans, heading, batch, plan_valid).any(dim=2)


def collision_pairs(plans: Tensor, heading: Tensor, batch: Mapping[str, Tensor],
                    plan_valid: Tensor) -> Tensor:
    """(B, K, A, T) bool: the ego's box (centres plans (B, K, T, 2), headings (B, K, T))
    overlaps agent a's box at step t, where that agent's state is valid.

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
    return hit


# ---------------------------------------------------------------- off-road


def edge_inputs(batch: Mapping[str, Tensor], max_dz_m: float
                ) -> tuple[Tensor, Tensor, tuple[Tensor, Tensor], tuple[Tensor, Tensor]]:
    """The stored road edges as :func:`edge_signed_distance` takes them: (polylines
    (B, L, K, 2), point validity (B, L, K), before, after), the points of another level
    (farther than max_dz_m above or below the ego's ground) invalid."""
    ends, ev = batch["eval_road_edges_ends"], batch["eval_road_edges_ends_valid"]
    valid = batch["eval_road_edges_valid"][..., None] \
        & (batch["eval_road_edges_z"].abs() <= max_dz_m)
    level = ev & (ends[..., 2].abs() <= max_dz_m)                          # (B, L, 2)
    return (batch["eval_road_edges"], valid, (ends[:, :, 0, :2], level[:, :, 0]),
            (ends[:, :, 1, :2], level[:, :, 1]))


def offroad(plans: Tensor, heading: Tensor, batch: Mapping[str, Tensor], plan_valid: Tensor,
            config: SafetyConfig) -> tuple[Tensor, Tensor]:
    """((B, K, T) bool off-road, (B, K, T) bool judged): the headline rule (the module
    docstring) for plans (B, K, T, 2) with box headings (B, K, T)."""
    direction = torch.stack([torch.cos(heading), torch.sin(heading)], dim=-1)
    size = batch["eval_ego_size"][:, None, None]                            # (B, 1, 1, 2)
    corners = box_corners(plans, direction, size)                           # (B, K, T, 4, 2)
    lines, valid, before, after = edge_inputs(batch, config.edge_max_dz_m)
    sd = edge_signed_distance(corners.flatten(1, 3), lines, valid, before, after)
    sd = sd.view(corners.shape[:-1])                                        # (B, K, T, 4)
    reach = torch.linalg.vector_norm(corners, dim=-1) + sd.abs()
    covered = (reach < batch["eval_map_radius"][:, 1, None, None, None]).all(-1)  # NaN: False
    judged = plan_valid & inside_convex(plans, batch["map_hull"]) & covered
    return judged & (sd.amax(dim=-1) > 0), judged


def offroad_by_lanes(plans: Tensor, batch: Mapping[str, Tensor], plan_valid: Tensor,
                     config: SafetyConfig) -> Tensor:
    """(B, K, T) bool: off-road by lanes (the previous rule, see the module docstring)."""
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
    return judged & (dist > half_width) | edge_judged & crossing & ~on_lane


# ---------------------------------------------------------------- comfort


def ego_history_xy(batch: Mapping[str, Tensor]) -> Tensor:
    """(B, 11, 2) the ego's logged positions, steps current-10 .. current: an invalid step
    between valid ones linearly interpolated, one before the first valid step extrapolated
    back at that step's logged velocity (the current step is always valid)."""
    hist = batch["ego_history"][..., _EGO_XY]                         # (B, 11, 2)
    vel = batch["ego_history"][..., _EGO_V]
    ok = batch["ego_history_valid"].clone()
    ok[:, -1] = True
    steps = torch.arange(HISTORY, device=hist.device)
    prev = torch.where(ok, steps, -1).cummax(dim=1).values            # last valid at or before
    nxt = torch.where(ok, steps, HISTORY).flip(1).cummin(dim=1).values.flip(1)
    first = nxt[:, :1].expand_as(nxt)                                 # first valid step
    lo, hi = prev.clamp(min=0), nxt.clamp(max=HISTORY - 1)
    take = lambda x, i: torch.gather(x, 1, i[..., None].expand(-1, -1, 2))  # noqa: E731
    span = (hi - lo).clamp(min=1).to(hist.dtype)
    w = ((steps - lo).to(hist.dtype) / span)[..., None]
    inner = take(hist, lo) * (1 - w) + take(hist, hi) * w
    back = take(hist, first) + take(vel, first) * ((steps - first).to(hist.dtype) * DT)[..., None]
    return torch.where(ok[..., None], hist, torch.where((prev < 0)[..., None], back, inner))


def _with_history(plans: Tensor, batch: Mapping[str, Tensor]) -> Tensor:
    """(B, K, 11 + T, 2): the ego's history followed by the plans."""
    hist = ego_history_xy(batch).to(plans)
    return torch.cat([hist[:, None].expand(-1, plans.shape[1], -1, -1), plans], dim=-2)


def _window_valid(valid: Tensor, window: int) -> Tensor:
    """(..., S) bool: the `window` steps a Savitzky-Golay value at each step reads (the
    centred window, the first / last one near the ends) are all valid (..., S)."""
    s_len = valid.shape[-1]
    start = (torch.arange(s_len, device=valid.device) - window // 2).clamp(0, s_len - window)
    return valid.to(torch.uint8).unfold(-1, window, 1)[..., start, :].amin(-1) > 0


def _travel_direction(vel: Tensor, batch: Mapping[str, Tensor], k: int, min_motion_m: float
                      ) -> tuple[Tensor, Tensor]:
    """(hx, hy), each (B, K, S): the logged heading along the history (the current one at
    its invalid steps), the direction of the velocity vel (2, B, K, S) along the plan, held
    below min_motion_m per step (the current heading before the plan's first motion)."""
    hist = batch["ego_history"][..., _EGO_HEADING].to(vel.dtype)            # (B, 11, 2)
    ok = batch["ego_history_valid"][..., None]
    hist = torch.where(ok, hist, torch.tensor([1.0, 0.0], dtype=vel.dtype, device=vel.device))
    hist = hist / torch.linalg.vector_norm(hist, dim=-1, keepdim=True).clamp(min=1e-9)
    hist = hist[:, None].expand(-1, k, -1, -1)                              # (B, K, 11, 2)
    px, py = motion_direction(vel[..., HISTORY:], min_motion_m)
    return torch.cat([hist[..., 0], px], dim=-1), torch.cat([hist[..., 1], py], dim=-1)


def _held(x: Tensor, window: int) -> Tensor:
    """x (..., S) with its last window // 2 values replaced by the one before them: the last
    centred window's (a polynomial fit evaluated off its centre, at the plan's end, is
    biased on a turn and amplifies noise)."""
    h = window // 2
    return torch.cat([x[..., :-h], x[..., -h - 1:-h].expand(*x.shape[:-1], h)], dim=-1)


def comfort(plans: Tensor, batch: Mapping[str, Tensor], plan_valid: Tensor,
            config: SafetyConfig) -> dict[str, Tensor]:
    """Per plan (B, K): max longitudinal acceleration, max deceleration (positive m/s^2),
    max |lateral acceleration|, max |longitudinal jerk|, max |jerk| (m/s^3), and
    `uncomfortable` (any beyond its limit). NaN / False where no step counts."""
    w, order, jerk_order = config.comfort_window, config.comfort_order, config.jerk_order
    series = _with_history(plans, batch)                              # (B, K, S, 2)
    xy = series.movedim(-1, 0)                                        # (2, B, K, S)
    vel = _held(savgol_derivative(xy, w, order, 1), w)
    acc = _held(savgol_derivative(xy, w, order, 2), w)
    hx, hy = _travel_direction(vel, batch, plans.shape[1], config.min_motion_m)
    lon = acc[0] * hx + acc[1] * hy
    lat = acc[1] * hx - acc[0] * hy
    lon_jerk = _held(savgol_derivative(lon, w, jerk_order, 1), w)
    jerk = _held(savgol_derivative(torch.linalg.vector_norm(acc, dim=0), w, jerk_order, 1), w)
    hv = batch["ego_history_valid"][:, None].expand(-1, plans.shape[1], -1)
    valid = torch.cat([hv, plan_valid], dim=-1)                       # (B, K, S)
    once = _window_valid(valid, w)
    twice = _window_valid(valid, 2 * w - 1)   # a derivative of a derivative
    once[..., :HISTORY] = False                # values count at the plan's steps
    twice[..., :HISTORY] = False

    def peak(x: Tensor, ok: Tensor) -> Tensor:
        m = torch.where(ok, x, -torch.inf).amax(dim=-1)
        return torch.where(torch.isinf(m), torch.nan, m)

    out = {"max_lon_accel": peak(lon, once), "max_decel": peak(-lon, once),
           "max_lat_accel": peak(lat.abs(), once), "max_lon_jerk": peak(lon_jerk.abs(), twice),
           "max_jerk": peak(jerk.abs(), twice)}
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
        ``offroad`` bool (the road-edge rule), ``offroad_lane`` bool (the lane rule),
        ``collision_or_offroad`` bool (either or both), ``offroad_unknown`` float (share of
        the counted steps the road-edge rule could not judge), ``max_lon_accel``,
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
    off, judged = offroad(plans, heading, batch, valid, config)
    counted = valid.sum(-1).clamp(min=1)
    out = {"collision": hit.any(-1), "collision_step": torch.where(first < shape[-1], first, -1),
           "offroad": off.any(-1), "collision_or_offroad": hit.any(-1) | off.any(-1),
           "offroad_lane": offroad_by_lanes(plans, batch, valid, config).any(-1),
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
