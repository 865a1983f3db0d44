"""Per-rollout closed-loop metrics, waymax- and nuPlan-style (issue 31), on the one geometry
of ``models.geometry`` / ``models.safety`` (box overlap, road-edge off-road, comfort, lanes).

A rollout is ``(B, 80, 4)`` ego states ``[x, y, heading, speed]`` at steps 11..90 in the scene
frame (the start sample's ego frame at step 10: the ego starts at the origin, heading 0) with
``rollout_valid`` (B, 80): only valid steps count. The batch is :func:`rollout_batch` of the
start samples; a reactive run replaces its ``eval_agents_future*`` by the simulated agents.
Agent speeds are their positions' backward differences (the current position before the
first future step; the forward one where the previous step is invalid). Per step (B, 80)
and per rollout (B,):

- ``collision``: the ego's box (its length and width, at the simulated heading) overlaps a
  valid agent's box (``models.safety.collision_pairs``: the open-loop test).
- ``at_fault_collision`` (nuPlan's collision types, judged at the first contact with each
  agent): not at fault when the ego is stopped (speed <= 0.05 m/s: STOPPED_EGO) or, both
  moving, the agent is behind the ego's rear axle (the angle between the ego's heading and
  the rear axle -> agent centre > 150 deg: ACTIVE_REAR). At fault: the agent stopped
  (<= 0.05 m/s: STOPPED_TRACK), the ego's front bumper (front corners' segment) touches the
  agent's box (ACTIVE_FRONT), or a lateral contact (ACTIVE_LATERAL) while the ego is off
  the road or spans two lanes. Deviations: the rear axle is 0.282 of the length behind the
  centre (nuPlan's Pacifica: 1.461 of 5.176 m); "spans two lanes" is the centre farther than
  ``lane_half_width_m`` (1.85 m) minus half the ego's width from every drivable centreline
  (WOMD has no lane polygons); every at-fault contact weighs 1 (nuPlan: 0.5 for one with a
  static object).
- ``offroad``: the road-edge rule of ``models.safety.offroad`` (a box corner beyond a road
  edge) at the simulated heading; ``offroad_unknown`` the share of valid steps not judged.
- ``ade`` / ``fde``: mean / last distance to the logged ego over the steps where both the
  rollout and the log are valid (NaN: none).
- ``kinematic_infeasible``: ``sim.dynamics.kinematic_infeasible`` (waymax's metric) on the
  start state followed by the rollout, with the rollout's speeds (the logged speed first).
- ``progress`` (nuPlan's ``ego_progress_along_expert_route`` ratio on the logged path): the
  path is the polyline origin -> the valid logged positions, each kept only >= 0.5 m from
  the previous kept one (so that a standing car's jitter adds no length), the last always;
  ``log_progress_m`` its arc length L, ``progress_m`` the arc length P at the projection of
  the rollout's last valid position onto it; ratio = min(1, max(P, 2 m) / max(L, 2 m))
  (nuPlan's score_progress_threshold 2 m: a log shorter than 2 m scores 1). Deviation: the
  final position's projection, not the sum of per-frame progress along route lanes.
- ``making_progress``: ratio >= 0.2 (nuPlan's min_progress_threshold).
- ``off_route``: a valid step farther than 5 m from the logged path extended 50 m along the
  logged heading at its last valid step (waymax's MAX_DISTANCE_TO_ROUTE_PATH; there measured
  to the SDC's route paths, here the log, without waymax's relative-distance rule).
- ``direction_compliance`` (nuPlan's driving_direction_compliance, its thresholds): each
  step's progress along the lane is ``speed * 0.1 s * cos(heading - lane direction)`` for the
  drivable lane segment within 2 m of the ego's centre best aligned with its heading
  (eval_lanes are ordered along the lane; 0 where no lane is that near);
  ``max_backward_m`` = the largest backward progress summed over any 1 s window;
  compliance 1 below 2 m, 0.5 below 6 m, else 0 (``wrong_way``); ``step_wrong_way``: the
  step's progress is negative. Deviation: the lanes' direction instead of the expert
  route's baseline (WOMD has no route); the best-aligned lane within 2 m rather than the
  nearest, so that an opposite or crossing lane overlapping the ego's own at an
  intersection does not count (the real egos turning across opposite lanes go back at
  most 4.7 m in 1 s).
- ``ttc_violation`` (nuPlan's time_to_collision_within_bound, its defaults): at each step
  where the ego moves (> 5e-3 m/s), it and every valid agent not behind it (angle from the
  rear axle <= 150 deg) and not yet overlapped (at or before the step) are projected at
  constant velocity (along their headings) at tau = 0.1 .. 0.9 s (nuPlan's
  arange(0.1, 1.0, 0.1)); the step's TTC is the first tau whose boxes overlap (0 at the
  first contact of an at-fault collision, inf none); violation where TTC < 0.95 s.
  Deviation: nuPlan takes the agents ahead (< 30 deg) only, unless the ego is between
  lanes, off the lanes or in an intersection; we cannot tell those apart, so always "not
  behind".
- ``uncomfortable``: ``models.safety.comfort`` (nuPlan's thresholds) on the rollout's
  positions after the logged history.
- ``score`` (nuPlan's closed-loop score): ``no at-fault collision x drivable (not off-road)
  x direction_compliance (1, 0.5 or 0) x making progress`` times
  ``(5 progress + 5 (no TTC violation) + 2 comfortable) / 12``, progress clipped to [0, 1].
  Deviations: no speed-limit term (weight 4 in nuPlan; WOMD speed limits are not stored),
  the at-fault multiplier 0 for any at-fault contact (see above).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from features.schema import AGENT_LENGTH, AGENT_WIDTH, EGO_CHANNELS
from models.geometry import (DT, box_corners, box_signed_distance, boxes_overlap,
                             near_pieces, point_segment_distance, segments_cross)
from models.safety import SafetyConfig, collision_pairs, comfort, eval_batch, offroad
from sim.dynamics import KIM_LIMITS, BicycleLimits, kinematic_infeasible

ROLLOUT_ARRAYS = ("future", "future_heading", "future_valid")
"""Store arrays :func:`rollout_batch` adds to ``models.safety.eval_batch``'s."""

_EGO_V = [EGO_CHANNELS.index("vx"), EGO_CHANNELS.index("vy")]


@dataclass(frozen=True)
class ClosedLoopConfig:
    """Thresholds of the closed-loop metrics (the module docstring says where each is from).

    Attributes:
        progress_min: making progress at a progress ratio >= this.
        progress_floor_m: nuPlan's score_progress_threshold (both arcs floored at it).
        path_spacing_m: logged path points nearer than this to the previous kept one drop.
        off_route_m: off-route farther than this from the (extended) logged path.
        path_extension_m: the logged path's straight extension beyond its last point.
        stopped_speed: ego / agent stopped at or below this (collision types), m/s.
        behind_deg: an agent is behind beyond this angle from the ego's heading.
        rear_axle_frac: the rear axle's distance behind the box centre / the ego's length.
        ttc_s: TTC violation below this, s; ttc_horizon_s: projection horizon (exclusive).
        ttc_moving_speed: TTC only where the ego is faster than this, m/s.
        lane_m: the driving direction is judged against the lanes within this distance.
        direction_window_s: the window of the backward progress, s.
        direction_compliance_m, direction_violation_m: backward progress (m per window)
            from which direction compliance drops to 0.5 / to 0.
        kinematic_limits: sim.dynamics limits of the infeasibility metric (waymax's).
        safety: the shared open-loop thresholds (road edges, lane half width, comfort).
    """

    progress_min: float = 0.2
    progress_floor_m: float = 2.0
    path_spacing_m: float = 0.5
    off_route_m: float = 5.0
    path_extension_m: float = 50.0
    stopped_speed: float = 0.05
    behind_deg: float = 150.0
    rear_axle_frac: float = 1.461 / 5.176
    ttc_s: float = 0.95
    ttc_horizon_s: float = 1.0
    ttc_moving_speed: float = 5e-3
    lane_m: float = 2.0
    direction_window_s: float = 1.0
    direction_compliance_m: float = 2.0
    direction_violation_m: float = 6.0
    kinematic_limits: BicycleLimits = KIM_LIMITS
    safety: SafetyConfig = SafetyConfig()

    def __post_init__(self) -> None:
        for name in ("progress_floor_m", "off_route_m", "ttc_s", "ttc_horizon_s",
                     "lane_m", "direction_window_s", "path_spacing_m"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name}: must be > 0, got {getattr(self, name)}")
        if not 0 <= self.progress_min <= 1:
            raise ValueError(f"progress_min: must be in [0, 1], got {self.progress_min}")


def rollout_batch(arrays: Mapping[str, np.ndarray], rows: slice | np.ndarray,
                  device: torch.device | str = "cpu") -> dict[str, Tensor]:
    """``models.safety.eval_batch(arrays, rows)`` plus the logged ego future (``future``,
    ``future_heading``, ``future_valid``) as float64 / bool tensors: what
    :func:`rollout_metrics` reads (ego history and agents are in eval_batch's)."""
    out = eval_batch(arrays, rows, device)
    for n in ROLLOUT_ARRAYS:
        t = torch.from_numpy(np.ascontiguousarray(np.asarray(arrays[n][rows])))
        out[n] = (t if t.dtype == torch.bool else t.double()).to(device)
    return out


# ---------------------------------------------------------------- the logged path


def logged_path(future: Tensor, valid: Tensor, spacing_m: float) -> tuple[Tensor, Tensor]:
    """(points (B, T + 1, 2), kept (B, T + 1)): the origin then the valid logged positions
    (B, T, 2) each at least spacing_m from the previous kept one, the last valid one always,
    the kept points first in their order (the rest padding)."""
    b, t = valid.shape
    keep = torch.zeros(b, t + 1, dtype=torch.bool, device=valid.device)
    keep[:, 0] = True
    last = future.new_zeros(b, 2)
    for i in range(t):
        far = valid[:, i] & (torch.linalg.vector_norm(future[:, i] - last, dim=-1) >= spacing_m)
        keep[:, i + 1] = far
        last = torch.where(far[:, None], future[:, i], last)
    final = torch.where(valid, torch.arange(t, device=valid.device), -1).amax(dim=1)
    has = final >= 0
    keep[has.nonzero()[:, 0], final[has] + 1] = True
    order = torch.argsort((~keep).to(torch.int8), dim=1, stable=True)
    pts = torch.cat([future.new_zeros(b, 1, 2), future], dim=1)
    return torch.gather(pts, 1, order[..., None].expand(-1, -1, 2)), torch.gather(keep, 1, order)


def _on_path(points: Tensor, pts: Tensor, kept: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """(distance (B, Q), arc length of the nearest path point (B, Q), path length (B,)) of
    points (B, Q, 2) to the path polylines (pts, kept) of :func:`logged_path` (distance inf
    on a path of one point, arc 0)."""
    a, e = pts[:, :-1], pts[:, 1:] - pts[:, :-1]                          # (B, S, 2)
    ok = kept[:, :-1] & kept[:, 1:]
    ee = (e * e).sum(-1)
    rel = points[:, :, None] - a[:, None]                                 # (B, Q, S, 2)
    u = ((rel * e[:, None]).sum(-1) / ee.clamp(min=1e-12)[:, None]).clamp(0.0, 1.0)
    d = torch.linalg.vector_norm(rel - u[..., None] * e[:, None], dim=-1)
    d = torch.where(ok[:, None], d, torch.inf)
    seg = torch.where(ok, ee.sqrt(), 0.0)
    arc = (seg.cumsum(1) - seg)[:, None] + u * seg[:, None]
    k = d.argmin(dim=-1, keepdim=True)
    return d.gather(-1, k)[..., 0], arc.gather(-1, k)[..., 0], seg.sum(1)


def _path_end(pts: Tensor, kept: Tensor, batch: Mapping[str, Tensor]) -> tuple[Tensor, Tensor]:
    """(last path point (B, 2), unit direction (B, 2)): the logged heading at the last valid
    logged step (0, along x, without one)."""
    last = pts[torch.arange(len(pts)), kept.sum(1) - 1]
    fv = batch["future_valid"]
    final = torch.where(fv, torch.arange(fv.shape[1], device=fv.device), 0).amax(dim=1)
    h = torch.where(fv.any(1), batch["future_heading"].gather(1, final[:, None])[:, 0], 0.0)
    return last, torch.stack([torch.cos(h), torch.sin(h)], dim=-1)


# ---------------------------------------------------------------- collisions and lanes


def agent_speeds(batch: Mapping[str, Tensor]) -> Tensor:
    """(B, A, T) m/s: each agent's speed at its future steps from consecutive positions (the
    current position before the first; 0 where no neighbouring valid step defines it)."""
    xy = torch.cat([batch["agents"][:, :, None, :2], batch["eval_agents_future"]], dim=2)
    ok = torch.cat([batch["agents_valid"][:, :, None], batch["eval_agents_future_valid"]], 2)
    seg = torch.linalg.vector_norm(xy.diff(dim=2), dim=-1) / DT            # (B, A, T)
    seg_ok = ok[..., 1:] & ok[..., :-1]
    fwd = torch.cat([seg[..., 1:], torch.zeros_like(seg[..., :1])], dim=-1)
    fwd_ok = torch.cat([seg_ok[..., 1:], torch.zeros_like(seg_ok[..., :1])], dim=-1)
    return torch.where(seg_ok, seg, torch.where(fwd_ok, fwd, 0.0))


def _behind(ego: Tensor, size_e: Tensor, centre: Tensor, config: ClosedLoopConfig) -> Tensor:
    """(...) bool: centre (..., 2) is behind ego states (..., 4) with sizes (..., 2) (the
    angle from the rear axle, nuPlan's is_agent_behind)."""
    u = torch.stack([torch.cos(ego[..., 2]), torch.sin(ego[..., 2])], dim=-1)
    rel = centre - (ego[..., :2] - config.rear_axle_frac * size_e[..., :1] * u)
    cos_limit = math.cos(math.radians(config.behind_deg))
    return (rel * u).sum(-1) < cos_limit * torch.linalg.vector_norm(rel, dim=-1)


def _at_fault(first: Tensor, rollout: Tensor, batch: Mapping[str, Tensor], speed_a: Tensor,
              multi_lane: Tensor, config: ClosedLoopConfig) -> Tensor:
    """(B, A, T) bool: the first contacts `first` (B, A, T) nuPlan counts against the ego."""
    b, a, t = first.nonzero(as_tuple=True)
    fault = torch.zeros_like(first)
    if not b.numel():
        return fault
    ego, size_e = rollout[b, t], batch["eval_ego_size"][b]
    c_a, h_a = batch["eval_agents_future"][b, a, t], batch["eval_agents_future_heading"][b, a, t]
    size_a = batch["agents"][b, a][:, [AGENT_LENGTH, AGENT_WIDTH]]
    dir_a = torch.stack([torch.cos(h_a), torch.sin(h_a)], dim=-1)
    u = torch.stack([torch.cos(ego[:, 2]), torch.sin(ego[:, 2])], dim=-1)
    bumper = box_corners(ego[:, :2], u, size_e)[:, :2]                     # front left, right
    box_a = box_corners(c_a, dir_a, size_a)                                # (n, 4, 2)
    front = segments_cross(bumper[:, None, 0], bumper[:, None, 1], box_a,
                           box_a.roll(-1, dims=1)).any(-1)
    front |= (box_signed_distance(bumper, c_a[:, None], dir_a[:, None],
                                  0.5 * size_a[:, None]) < 0).any(-1)
    moving = ego[:, 3] > config.stopped_speed
    active = ~_behind(ego, size_e, c_a, config) & (front | multi_lane[b, t])
    fault[b, a, t] = moving & ((speed_a[b, a, t] <= config.stopped_speed) | active)
    return fault


def lane_alignment(xy: Tensor, heading: Tensor, batch: Mapping[str, Tensor], within: float
                   ) -> tuple[Tensor, Tensor]:
    """(distance to the nearest drivable lane centreline (B, T), inf beyond `within`; the
    largest cosine between the heading and a lane segment's direction within `within`
    (B, T), -inf without one) of positions (B, T, 2) with headings (B, T)."""
    lanes, lv = batch["eval_lanes"], batch["eval_lanes_valid"]
    shape = xy.shape[:2]
    dist = torch.full((shape.numel(),), torch.inf, dtype=xy.dtype, device=xy.device)
    best = torch.full_like(dist, -torch.inf)
    b, q, piece = near_pieces(xy, lanes, lv, within)
    if b.numel():
        line = lanes[b, piece]                                             # (n, P, 2)
        e = line[:, 1:] - line[:, :-1]
        length = torch.linalg.vector_norm(e, dim=-1)
        d = point_segment_distance(xy[b, q][:, None], line[:, :-1], line[:, 1:])
        d = torch.where(length > 1e-6, d, torch.inf)
        u = torch.stack([torch.cos(heading[b, q]), torch.sin(heading[b, q])], dim=-1)
        cos = (e * u[:, None]).sum(-1) / length.clamp(min=1e-9)
        flat = b * shape[1] + q
        dist = dist.scatter_reduce(0, flat, d.amin(-1), reduce="amin")
        near = torch.where(d <= within, cos, -torch.inf).amax(-1)
        best = best.scatter_reduce(0, flat, near, reduce="amax")
    dist = torch.where(dist <= within, dist, torch.inf)
    return dist.view(shape), best.view(shape)


def _ttc(rollout: Tensor, valid: Tensor, batch: Mapping[str, Tensor], speed_a: Tensor,
         touched: Tensor, config: ClosedLoopConfig) -> Tensor:
    """(B, T) time to collision (s, inf none) at each step: the module docstring's rule,
    `touched` (B, A, T) the agents overlapped at or before each step."""
    taus = torch.arange(1, int(round(config.ttc_horizon_s / DT)), dtype=rollout.dtype,
                        device=rollout.device) * DT                        # 0.1 .. 0.9 s
    fut, fv = batch["eval_agents_future"], batch["eval_agents_future_valid"]
    h_a = batch["eval_agents_future_heading"]
    size_a = batch["agents"][..., [AGENT_LENGTH, AGENT_WIDTH]]             # (B, A, 2)
    size_e = batch["eval_ego_size"]
    ego = rollout[:, None].expand(-1, fut.shape[1], -1, -1)                # (B, A, T, 4)
    moving = valid & (rollout[..., 3] > config.ttc_moving_speed)
    reach = (0.5 * (torch.linalg.vector_norm(size_a, dim=-1)[..., None]
                    + torch.linalg.vector_norm(size_e, dim=-1)[:, None, None])
             + taus[-1] * (rollout[:, None, :, 3] + speed_a))
    gap = torch.linalg.vector_norm(fut - ego[..., :2], dim=-1)
    behind = _behind(ego, size_e[:, None, None].expand(*ego.shape[:3], 2), fut, config)
    cand = moving[:, None] & fv & ~touched & ~behind & (gap < reach)
    b, a, t = cand.nonzero(as_tuple=True)
    ttc = torch.full(valid.shape, torch.inf, dtype=rollout.dtype, device=rollout.device)
    if b.numel():
        e = rollout[b, t]
        v_e = torch.stack([torch.cos(e[:, 2]), torch.sin(e[:, 2])], dim=-1) * e[:, 3:]
        v_a = torch.stack([torch.cos(h_a[b, a, t]), torch.sin(h_a[b, a, t])], -1) \
            * speed_a[b, a, t, None]
        hit = boxes_overlap(e[:, None, :2] + taus[:, None] * v_e[:, None], e[:, 2:3],
                            size_e[b][:, None], fut[b, a, t][:, None] + taus[:, None]
                            * v_a[:, None], h_a[b, a, t][:, None], size_a[b, a][:, None])
        first = torch.where(hit, taus, torch.inf).amin(-1)
        ttc = ttc.flatten().scatter_reduce(0, b * valid.shape[1] + t, first,
                                           reduce="amin").view(valid.shape)
    return ttc


def _max_backward(progress: Tensor, n: int) -> Tensor:
    """(B,) the largest backward progress (>= 0) summed over n consecutive steps of the
    per-step progress (B, T) (over all T where n > T)."""
    n = min(n, progress.shape[-1])
    return (-progress.unfold(-1, n, 1).sum(-1).amin(-1)).clamp(min=0.0) + 0.0  # no -0


# ---------------------------------------------------------------- entry point


def rollout_metrics(rollout: np.ndarray | Tensor, rollout_valid: np.ndarray | Tensor,
                    batch: Mapping[str, Tensor], config: ClosedLoopConfig = ClosedLoopConfig()
                    ) -> dict[str, np.ndarray]:
    """Closed-loop metrics of B rollouts (the module docstring gives every formula).

    Args:
        rollout: (B, 80, 4) ego states [x, y, heading, speed] at steps 11..90, scene frame.
        rollout_valid: (B, 80) bool, the steps that count.
        batch: :func:`rollout_batch` of the B start samples (its ``eval_agents_future*``
            replaced by the simulated agents in a reactive run).
        config: thresholds.

    Returns numpy arrays, per rollout (B,): bool ``collision``, ``at_fault_collision``,
    ``offroad``, ``kinematic_infeasible``, ``making_progress``, ``off_route``,
    ``wrong_way``, ``ttc_violation``, ``uncomfortable``; int ``collision_step`` (first
    overlap, -1 none); float ``offroad_unknown``, ``ade``, ``fde`` (m), ``progress``
    (ratio), ``progress_m``, ``log_progress_m``, ``max_path_distance_m``, ``min_ttc_s``,
    ``max_backward_m``, ``direction_compliance``,
    ``score`` and the comfort peaks (``max_lon_accel``, ``max_decel``, ``max_lat_accel``,
    ``max_lon_jerk``, ``max_jerk``); per step (B, 80) bool: ``step_collision``,
    ``step_at_fault``, ``step_offroad``, ``step_off_route``, ``step_wrong_way``,
    ``step_ttc``, ``step_kinematic_infeasible``.
    """
    device = batch["eval_ego_size"].device
    roll = torch.as_tensor(rollout).to(device=device, dtype=torch.float64)
    valid = torch.as_tensor(rollout_valid, device=device).bool()
    n_b, n_t = valid.shape
    if roll.shape != (n_b, n_t, 4) or n_b != batch["agents"].shape[0]:
        raise ValueError(f"rollout must be (B, T, 4) with B = {batch['agents'].shape[0]} and "
                         f"rollout_valid (B, T), got {tuple(roll.shape)}, {tuple(valid.shape)}")
    xy, heading, speed = roll[..., :2], roll[..., 2], roll[..., 3]
    steps = torch.arange(n_t, device=device)
    out: dict[str, Tensor] = {}

    # overlap, collision types and TTC
    pairs = collision_pairs(xy[:, None], heading[:, None], batch, valid[:, None])[:, 0]
    first = pairs & (pairs.cumsum(-1) == 1)                               # (B, A, T)
    off, judged = (x[:, 0] for x in offroad(xy[:, None], heading[:, None], batch,
                                             valid[:, None], config.safety))
    lane_d, lane_cos = lane_alignment(xy, heading, batch, config.lane_m)
    multi = off | (lane_d + 0.5 * batch["eval_ego_size"][:, 1:] > config.safety.lane_half_width_m)
    speed_a = agent_speeds(batch)
    fault = _at_fault(first, roll, batch, speed_a, multi, config).any(1)
    hit = pairs.any(1)
    ttc = _ttc(roll, valid, batch, speed_a, pairs.cumsum(-1) > 0, config)
    ttc = torch.where(fault, 0.0, ttc)
    first_hit = torch.where(hit, steps, n_t).amin(-1)
    out.update(step_collision=hit, step_at_fault=fault, step_ttc=ttc < config.ttc_s,
               collision=hit.any(-1), at_fault_collision=fault.any(-1),
               collision_step=torch.where(first_hit < n_t, first_hit, -1),
               ttc_violation=(ttc < config.ttc_s).any(-1), min_ttc_s=ttc.amin(-1))

    # road, lanes and route
    counted = valid.sum(-1).clamp(min=1)
    out.update(step_offroad=off, offroad=off.any(-1),
               offroad_unknown=(valid & ~judged).sum(-1).double() / counted)
    along = torch.where(valid & torch.isfinite(lane_cos), speed * DT * lane_cos, 0.0)
    back = _max_backward(along, int(round(config.direction_window_s / DT)))
    compliance = torch.where(back < config.direction_compliance_m, 1.0,
                             torch.where(back < config.direction_violation_m, 0.5, 0.0))
    out.update(step_wrong_way=along < 0, max_backward_m=back,
               direction_compliance=compliance, wrong_way=compliance == 0)
    pts, kept = logged_path(batch["future"], batch["future_valid"], config.path_spacing_m)
    d_path, _, log_m = _on_path(xy, pts, kept)
    end, direction = _path_end(pts, kept, batch)
    d_ext = point_segment_distance(xy, end[:, None],
                                   (end + config.path_extension_m * direction)[:, None])
    d_path = torch.where(valid, torch.minimum(d_path, d_ext), 0.0)
    last = torch.where(valid, steps, -1).amax(-1)
    final = torch.where((last >= 0)[:, None], xy[torch.arange(n_b), last.clamp(min=0)], 0.0)
    _, ego_m, _ = _on_path(final[:, None], pts, kept)
    floor = config.progress_floor_m
    ratio = (ego_m[:, 0].clamp(min=floor) / log_m.clamp(min=floor)).clamp(max=1.0)
    out.update(step_off_route=d_path > config.off_route_m,
               off_route=(d_path > config.off_route_m).any(-1),
               max_path_distance_m=d_path.amax(-1), progress=ratio, progress_m=ego_m[:, 0],
               log_progress_m=log_m, making_progress=ratio >= config.progress_min)

    # log divergence
    both = valid & batch["future_valid"]
    dist = torch.linalg.vector_norm(xy - batch["future"], dim=-1)
    n_both = both.sum(-1)
    last_both = torch.where(both, steps, -1).amax(-1)
    out.update(ade=torch.where(n_both > 0, torch.where(both, dist, 0.0).sum(-1)
                               / n_both.clamp(min=1), torch.nan),
               fde=torch.where(last_both >= 0, dist.gather(1, last_both.clamp(min=0)[:, None])
                               [:, 0], torch.nan))

    # kinematics and comfort
    v0 = torch.linalg.vector_norm(batch["ego_history"][:, -1, _EGO_V], dim=-1)
    pad = lambda x, v: torch.cat([x, v], dim=1).cpu().numpy()  # noqa: E731
    kin = kinematic_infeasible(pad(xy.new_zeros(n_b, 1, 2), xy), pad(heading.new_zeros(n_b, 1),
                               heading), pad(valid.new_ones(n_b, 1), valid),
                               config.kinematic_limits,
                               speed=pad(v0[:, None], speed))
    kin = torch.from_numpy(kin).to(device)
    out.update(step_kinematic_infeasible=kin, kinematic_infeasible=kin.any(-1))
    out.update({k: v[:, 0] for k, v in comfort(xy[:, None], batch, valid[:, None],
                                                config.safety).items()})

    # nuPlan's composite
    multiplier = (~out["at_fault_collision"] & ~out["offroad"]
                  & out["making_progress"]).double() * compliance
    weighted = (5.0 * ratio.clamp(0.0, 1.0) + 5.0 * (~out["ttc_violation"]).double()
                + 2.0 * (~out["uncomfortable"]).double()) / 12.0
    out["score"] = multiplier * weighted
    return {k: v.cpu().numpy() for k, v in out.items()}
