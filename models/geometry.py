"""Planar geometry shared by the safety metrics (`models.safety`), the guidance costs
(`models.guidance`) and the closed-loop simulator: torch (the road-edge search compiled with
numba, :mod:`models._edge_jit`), ego frame, metres, seconds, radians, 10 Hz. Everything
broadcasts over leading axes unless a docstring names them.

- boxes: :func:`boxes_overlap` (separating-axis test), :func:`box_signed_distance`,
  :func:`box_corners`;
- segments and polylines: :func:`point_segment_distance`, :func:`segments_cross`,
  :func:`bounding_circles`, :func:`polyline_distance` (nearest valid polyline, measured only
  where a bounding circle comes near), :func:`step_crossings` (plan steps against polylines),
  :func:`inside_convex` (points in a convex polygon), :func:`edge_signed_distance` (the
  signed distance to oriented road edges, the field's off-road definition);
- motion: :func:`savgol_derivative` (Savitzky-Golay), :func:`motion_direction` and
  :func:`plan_heading` (heading from the smoothed velocity, held while slow),
  :func:`step_direction` (a differentiable direction of travel);
- :class:`ComfortLimits`: nuPlan's comfort thresholds, the one copy.

Plans are (B, K, T, 2): B scenes, K plans each, T future steps (step ``i`` is 0.1 (i + 1) s
after the current step); the current position is the origin.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import torch
from torch import Tensor

from features.config import STEP_S

DT = STEP_S
"""Seconds between steps (10 Hz)."""


@dataclass(frozen=True)
class ComfortLimits:
    """nuPlan's comfort thresholds (``ego_is_comfortable``).

    Attributes:
        max_lon_accel, min_lon_accel: longitudinal acceleration bounds, m/s^2.
        max_abs_lat_accel: |lateral acceleration| bound, m/s^2.
        max_abs_lon_jerk: |longitudinal jerk| bound, m/s^3.
        max_abs_jerk: jerk magnitude bound, m/s^3.
    """

    max_lon_accel: float = 2.40
    min_lon_accel: float = -4.05
    max_abs_lat_accel: float = 4.89
    max_abs_lon_jerk: float = 4.13
    max_abs_jerk: float = 8.37


def cross(u: Tensor, v: Tensor) -> Tensor:
    """z of the cross product of 2-d vectors u, v (..., 2): (...)."""
    return u[..., 0] * v[..., 1] - u[..., 1] * v[..., 0]


# ---------------------------------------------------------------- boxes


def boxes_overlap(c1: Tensor, h1: Tensor, size1: Tensor, c2: Tensor, h2: Tensor,
                  size2: Tensor) -> Tensor:
    """Whether oriented boxes overlap with positive area (separating-axis test).

    c (..., 2) centres, h (...) headings, size (..., 2) = (length, width); broadcastable.
    Touching boxes do not overlap.
    """
    u1 = torch.stack([torch.cos(h1), torch.sin(h1)], dim=-1)
    u2 = torch.stack([torch.cos(h2), torch.sin(h2)], dim=-1)
    n1 = torch.stack([-u1[..., 1], u1[..., 0]], dim=-1)
    n2 = torch.stack([-u2[..., 1], u2[..., 0]], dim=-1)
    half1, half2 = 0.5 * size1, 0.5 * size2
    d = c2 - c1
    apart = torch.zeros(torch.broadcast_shapes(d.shape[:-1], h1.shape, h2.shape),
                        dtype=torch.bool, device=d.device)
    for axis in (u1, n1, u2, n2):
        r1 = (half1[..., 0] * (u1 * axis).sum(-1).abs()
              + half1[..., 1] * (n1 * axis).sum(-1).abs())
        r2 = (half2[..., 0] * (u2 * axis).sum(-1).abs()
              + half2[..., 1] * (n2 * axis).sum(-1).abs())
        apart = apart | ((d * axis).sum(-1).abs() >= r1 + r2)
    return ~apart


def box_signed_distance(points: Tensor, centre: Tensor, cos_sin: Tensor, half: Tensor
                        ) -> Tensor:
    """Signed distance (...) of points (..., 2) to oriented boxes (centre (..., 2), heading
    as (cos, sin) (..., 2), half extents (..., 2)); negative inside. Differentiable
    everywhere (the outside distance carries 1e-12 m^2 under its square root)."""
    d = points - centre
    c, s = cos_sin[..., 0], cos_sin[..., 1]
    local = torch.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], -1)
    q = local.abs() - half
    outside = (q.clamp(min=0).square().sum(-1) + 1e-12).sqrt()
    inside = q.max(dim=-1).values.clamp(max=0)
    return outside + inside


def box_corners(centre: Tensor, direction: Tensor, size: Tensor) -> Tensor:
    """(..., 4, 2) corners of oriented boxes: centre (..., 2), unit heading direction
    (..., 2), size (..., 2) = (length, width); broadcastable. Order: front left, front right,
    rear right, rear left."""
    s = torch.tensor([[1.0, 1.0], [1.0, -1.0], [-1.0, -1.0], [-1.0, 1.0]], dtype=centre.dtype,
                     device=centre.device)
    half_length, half_width = 0.5 * size[..., 0], 0.5 * size[..., 1]
    dx, dy = direction[..., 0], direction[..., 1]
    # per axis, on (..., 4) tensors (faster than broadcasting over a last axis of 2, forward
    # and backward); the across vector is the direction turned left, (-dy, dx)
    axes = [(centre[..., 0], half_length * dx, half_width * -dy),
            (centre[..., 1], half_length * dy, half_width * dx)]
    return torch.stack([c[..., None] + s[:, 0] * a[..., None] + s[:, 1] * n[..., None]
                        for c, a, n in axes], dim=-1)


# ---------------------------------------------------------------- segments and polylines


def point_segment_distance(points: Tensor, a: Tensor, b: Tensor, eps: float = 0.0) -> Tensor:
    """Distance (...) of points (..., 2) to segments a-b (..., 2); broadcasts.

    eps (m^2) is added under the square root: 0 gives the exact distance, eps > 0 a finite
    gradient where the distance is 0 (the guidance costs use 1e-12)."""
    d = b - a
    t = (((points - a) * d).sum(-1) / (d * d).sum(-1).clamp(min=1e-12)).clamp(0.0, 1.0)
    off = points - (a + t[..., None] * d)
    if eps == 0.0:
        return torch.linalg.vector_norm(off, dim=-1)
    return (off.square().sum(-1) + eps).sqrt()


def segments_cross(p: Tensor, q: Tensor, a: Tensor, b: Tensor) -> Tensor:
    """Whether segments p-q and a-b (..., 2) intersect (touching counts; a zero-length p-q
    never does)."""
    e, r = b - a, q - p
    d1, d2 = cross(e, p - a), cross(e, q - a)
    d3, d4 = cross(r, a - p), cross(r, b - p)
    return (d1 * d2 <= 0) & (d3 * d4 <= 0) & ((r * r).sum(-1) > 0)


def bounding_circles(polylines: Tensor) -> tuple[Tensor, Tensor]:
    """Bounding circles (centre (B, L, 2), radius (B, L)) of polylines (B, L, P, 2): the
    centre of the axis-aligned box, the farthest point's distance."""
    centre = 0.5 * (polylines.amin(dim=2) + polylines.amax(dim=2))
    radius = torch.linalg.vector_norm(polylines - centre[:, :, None], dim=-1).amax(dim=-1)
    return centre, radius


def near_pieces(points: Tensor, polylines: Tensor, valid: Tensor, within: Tensor | float
                ) -> tuple[Tensor, Tensor, Tensor]:
    """Indices (b, q, piece), each (n,), of the (point, valid polyline) pairs whose bounding
    circle comes within `within` (a float, or (B, Q)) of the point; points (B, Q, 2),
    polylines (B, L, P, 2), valid (B, L). Every other pair is farther apart than `within`."""
    centre, radius = bounding_circles(polylines)
    if isinstance(within, Tensor):
        reach = radius[:, None, :] + within[..., None]                      # (B, Q, L)
    else:
        reach = (radius + within)[:, None, :]
    near = torch.cdist(points, centre) <= reach
    return (near & valid[:, None, :]).nonzero(as_tuple=True)


def polyline_distance(points: Tensor, polylines: Tensor, valid: Tensor, within: float
                      ) -> Tensor:
    """Distance (B, K, T) from points (B, K, T, 2) to the nearest valid polyline
    (B, L, P, 2) with valid (B, L), exact where it is <= `within`; elsewhere a value above
    `within` (inf where no polyline is that near).

    Only the polylines whose bounding circle comes within `within` of a point are measured
    to it (segment by segment); the others are farther than `within`."""
    flat = points.flatten(1, 2)                                                # (B, Q, 2)
    b, q, piece = near_pieces(flat, polylines, valid, within)
    out = torch.full(flat.shape[:2], torch.inf, dtype=points.dtype, device=points.device)
    if b.numel():
        line = polylines[b, piece]                                             # (n, P, 2)
        d = point_segment_distance(flat[b, q][:, None], line[:, :-1], line[:, 1:]).amin(-1)
        out = out.flatten().scatter_reduce(0, b * flat.shape[1] + q, d, reduce="amin")
    return out.view(points.shape[:-1])


def previous_positions(plans: Tensor) -> Tensor:
    """(..., T, 2): the position before each step of plans (..., T, 2), the current
    position (the origin) before the first."""
    return torch.cat([torch.zeros_like(plans[..., :1, :]), plans[..., :-1, :]], dim=-2)


def step_crossings(plans: Tensor, polylines: Tensor, valid: Tensor) -> Tensor:
    """(B, K, T) bool: the plan's step t (from the previous position, the first from the
    origin) crosses a segment of a valid polyline (B, L, P, 2), valid (B, L).

    Only the polylines whose bounding circle comes within half a step of the step's
    midpoint can meet it; the exact test runs on those."""
    p0, p1 = previous_positions(plans).flatten(1, 2), plans.flatten(1, 2)    # (B, Q, 2)
    half = 0.5 * torch.linalg.vector_norm(p1 - p0, dim=-1)                   # (B, Q)
    b, q, piece = near_pieces(0.5 * (p0 + p1), polylines, valid, half)
    out = torch.zeros(p0.shape[:2], dtype=torch.bool, device=plans.device)
    if b.numel():
        line = polylines[b, piece]                                           # (n, P, 2)
        hit = segments_cross(p0[b, q][:, None], p1[b, q][:, None], line[:, :-1],
                             line[:, 1:]).any(-1)
        out[b[hit], q[hit]] = True
    return out.view(plans.shape[:-1])


def _extended(lines: Tensor, valid: Tensor, before: tuple[Tensor, Tensor] | None,
              after: tuple[Tensor, Tensor] | None) -> tuple[Tensor, Tensor]:
    """(B, L, P + 2, 2) points and (B, L, P + 2) validity: each polyline between the point
    before its first and the point after its last (invalid where not given)."""
    none = (lines[:, :, 0], torch.zeros_like(valid[:, :, 0]))
    (b, bv), (a, av) = before or none, after or none
    pts = torch.cat([b[:, :, None], lines, a[:, :, None]], dim=2)
    return pts, torch.cat([bv[:, :, None], valid, av[:, :, None]], dim=2)


def _dot(u: Tensor, v: Tensor) -> Tensor:
    """Dot product (...) of 2-d vectors u, v (..., 2) (faster than a sum over 2)."""
    return u[..., 0] * v[..., 0] + u[..., 1] * v[..., 1]


def edge_signed_distance(points: Tensor, lines: Tensor, valid: Tensor,
                         before: tuple[Tensor, Tensor] | None = None,
                         after: tuple[Tensor, Tensor] | None = None, eps: float = 0.0
                         ) -> Tensor:
    """Signed distance (B, Q) of points (B, Q, 2) to the nearest oriented polyline (road
    edges: the road on their left), the field's off-road definition (the Waymo sim-agents
    metric's distance to road edges, re-implemented): positive off-road (starboard).

    Args:
        points: (B, Q, 2).
        lines: (B, L, P, 2) polylines in their direction; valid (B, L, P) their usable
            points (a segment needs both ends valid and a positive length).
        before, after: optional ((B, L, 2) point, (B, L) valid): the point before each
            polyline's first one / after its last (its continuation on a longer or closed
            polyline), so that its end vertices are judged like inner ones.
        eps: m^2 under the distances' square roots (a finite gradient at 0).

    Per polyline: the distance to its nearest segment, signed by
    sign(cross(point - start, end - start)); where the point projects before a segment's
    start (after its end) and the segment before (after) it is valid, the sign is the
    larger of the two segments' signs at a convex (left-turning) vertex, the smaller
    otherwise. The polyline with the smallest |distance| wins (ties: the larger value).
    NaN where no polyline has a valid segment (or the point is not finite). Differentiable in
    the points (the signs are piecewise constant): the search (compiled, on the CPU) runs
    without gradient, and only the winning segment's distance is taken with it.
    """
    lines = lines.to(points.dtype)
    before = None if before is None else (before[0].to(points.dtype), before[1])
    after = None if after is None else (after[0].to(points.dtype), after[1])
    pts, ok = _extended(lines, valid, before, after)
    seg_a, seg_e = pts[:, :, :-1], pts[:, :, 1:] - pts[:, :, :-1]           # (B, L, P+1, 2)
    seg_ok = ok[:, :, :-1] & ok[:, :, 1:] & (_dot(seg_e, seg_e) > 1e-12)
    with torch.no_grad():
        flat, b, line, seg, sign = _nearest_signed_segments(points, pts, seg_a, seg_e, seg_ok)
    n = points.shape[0] * points.shape[1]
    out = torch.full((n,), torch.nan, dtype=points.dtype, device=points.device)
    if flat.numel():
        winner = (b * seg_a.shape[1] + line) * seg_a.shape[2] + seg       # into (B*L*S, 2)
        a, e = (x.flatten(0, 2).index_select(0, winner) for x in (seg_a, seg_e))
        every = flat.numel() == n                 # every point has one: no gather, no scatter
        p = points.flatten(0, 1) if every else points.flatten(0, 1)[flat]
        d = sign * _winner_distance(p, a, e, eps)
        out = d if every else out.index_put((flat,), d)
    return out.view(points.shape[:2])


def _winner_distance(p: Tensor, a: Tensor, e: Tensor, eps: float) -> Tensor:
    """(n,) distances of points p (n, 2) to their segments a, a + e (n, 2), under a square
    root with `eps` m^2 added; per axis (faster in torch than (n, 2) tensors, forward and
    backward)."""
    (px, py), (ax, ay), (ex, ey) = (x.unbind(-1) for x in (p, a, e))
    rx, ry = px - ax, py - ay
    t = (rx * ex + ry * ey) / (ex * ex + ey * ey).clamp(min=1e-12)
    t = t.clamp(0.0, 1.0)
    ox, oy = rx - t * ex, ry - t * ey
    return (ox * ox + oy * oy + eps).sqrt()


def _nearest_signed_segments(points: Tensor, pts: Tensor, seg_a: Tensor, seg_e: Tensor,
                             seg_ok: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """For :func:`edge_signed_distance`, without gradient: (point (n,) as b * Q + q in
    increasing order, its scene b (n,), winning polyline (n,), extended segment (n,) and sign
    (n,)) for every point (B, Q, 2) that has a polyline with a valid segment (the compiled
    search, :mod:`models._edge_jit`)."""
    from models._edge_jit import nearest_signed_segments

    convex = cross(seg_e[:, :, :-1], seg_e[:, :, 1:]) > 0                  # (B, L, P)
    arrays = [np.ascontiguousarray(x.detach().cpu().numpy())
              for x in (points, pts, seg_a, seg_e, seg_ok, convex)]
    consts = np.array([0.0, 1.0, 1e-12], dtype=arrays[0].dtype)
    line, seg, sign = nearest_signed_segments(*arrays, consts)              # (B, Q) each
    found = line >= 0
    scene = np.broadcast_to(np.arange(line.shape[0])[:, None], line.shape)[found]
    return tuple(torch.from_numpy(x).to(points.device)
                 for x in (np.flatnonzero(found), scene, line[found], seg[found], sign[found]))


def inside_convex(points: Tensor, hull: Tensor) -> Tensor:
    """(B, K, T) bool: points (B, K, T, 2) inside or on their scene's counter-clockwise
    convex polygon (B, H, 2) (padded by repeating a vertex); False for a polygon without
    area (all its edges of zero length)."""
    a, b = hull, torch.roll(hull, -1, dims=1)                         # (B, H, 2)
    e = (b - a)[:, None, None]                                        # (B, 1, 1, H, 2)
    rel = points[..., None, :] - a[:, None, None]                     # (B, K, T, H, 2)
    length = torch.linalg.vector_norm(e, dim=-1)
    area = (length > 0).any(-1)
    return ((cross(e, rel) >= 0) | (length == 0)).all(-1) & area


# ---------------------------------------------------------------- motion


@lru_cache(maxsize=16)
def _savgol_rows(window: int, order: int, deriv: int) -> np.ndarray:
    """(W, W): row r = the weights giving the `deriv`-th derivative (per step^deriv) of the
    degree-`order` least-squares polynomial through W samples, evaluated at sample r."""
    x = np.arange(window, dtype=np.float64)
    vander = np.vander(x - (window - 1) / 2, order + 1, increasing=True)      # (W, order+1)
    fit = np.linalg.pinv(vander)                                              # coefficients
    powers = np.arange(order + 1)
    factor = np.array([np.prod(np.arange(p - deriv + 1, p + 1)) if p >= deriv else 0.0
                       for p in powers])
    shift = np.clip(powers - deriv, 0, None)
    at = (x - (window - 1) / 2)[:, None] ** shift[None, :] * factor[None, :]  # (W, order+1)
    return at @ fit


def savgol_derivative(y: Tensor, window: int, order: int, deriv: int, dt: float = DT
                      ) -> Tensor:
    """Savitzky-Golay derivative (..., T) along the last axis of y (..., T) (T >= window):
    each point from the window centred on it, the first / last window near the ends."""
    t_len = y.shape[-1]
    h = window // 2
    coef = torch.as_tensor(_savgol_rows(window, order, deriv), dtype=y.dtype, device=y.device)
    windows = y.unfold(-1, window, 1)                                 # (..., T-W+1, W)
    i = torch.arange(t_len, device=y.device)
    start = (i - h).clamp(0, t_len - window)
    rows = coef[i - start]                                            # (T, W)
    return (windows[..., start, :] * rows).sum(-1) / dt ** deriv


def motion_direction(vel: Tensor, min_motion_m: float) -> tuple[Tensor, Tensor]:
    """Unit travel direction (hx, hy), each (..., S), of velocities vel (2, ..., S) (m/s):
    the velocity's direction, held while slower than min_motion_m per step, (1, 0) (the
    current heading in the ego frame) before any motion."""
    speed = torch.linalg.vector_norm(vel, dim=0)
    moving = speed * DT >= min_motion_m
    t = torch.arange(speed.shape[-1], device=vel.device).expand_as(speed)
    last = torch.where(moving, t, torch.full_like(t, -1)).cummax(dim=-1).values
    idx = last.clamp(min=0)
    hx = torch.gather(vel[0] / speed.clamp(min=1e-9), -1, idx)
    hy = torch.gather(vel[1] / speed.clamp(min=1e-9), -1, idx)
    still = last < 0
    return (torch.where(still, torch.ones_like(hx), hx),
            torch.where(still, torch.zeros_like(hy), hy))


def plan_heading(plans: Tensor, min_motion_m: float = 0.05, history: Tensor | None = None,
                 window: int = 9) -> Tensor:
    """Heading of the direction of travel (B, K, T) of plans (B, K, T, 2): the direction of
    the Savitzky-Golay velocity (`window` steps, cubic) along `history` (B, H, 2) followed by
    the plan (without history: the origin, the current position, then the plan), so that
    10 Hz jitter of a plan does not spin its box; a plan step slower than `min_motion_m`
    per 0.1 s keeps the heading of the plan's last real motion, the current heading (0)
    before any (a jitter of the logged history never sets it)."""
    if history is None:
        history = torch.zeros(plans.shape[0], 1, 2, dtype=plans.dtype, device=plans.device)
    series = torch.cat([history[:, None].expand(-1, plans.shape[1], -1, -1), plans], dim=-2)
    vel = savgol_derivative(series.movedim(-1, 0), window, 3, 1)
    hx, hy = motion_direction(vel[..., history.shape[1]:], min_motion_m)
    return torch.atan2(hy, hx)


def strided_waypoints(plans: Tensor, stride: int, floor_m: float = 0.05
                      ) -> tuple[Tensor, Tensor]:
    """(every `stride`-th waypoint (..., T / stride, 2), its :func:`step_direction`): the
    values of plans[..., stride - 1::stride, :] and step_direction(plans, floor_m, stride),
    both from one slice of the plans where T is a multiple of `stride` (a slice's backward
    fills a zero tensor of the plans' size: one instead of three)."""
    t = plans.shape[-2]
    if stride < 2 or t % stride:
        return plans[..., stride - 1::stride, :], step_direction(plans, floor_m, stride)
    pairs = plans.unflatten(-2, (t // stride, stride))[..., stride - 2:, :]  # (..., T/s, 2, 2)
    prev, points = pairs.unbind(-2)
    return points, step_direction(plans, floor_m, steps=points - prev)


def step_direction(plans: Tensor, floor_m: float = 0.05, stride: int = 1,
                   steps: Tensor | None = None) -> Tensor:
    """Unit direction of travel (..., T, 2) of plans (..., T, 2), differentiable: the step
    from the previous waypoint (the first from the origin) plus `floor_m` along the current
    heading (+x), so a stopped plan keeps the current heading instead of an undefined one.

    stride: only at every `stride`-th step ([..., stride - 1::stride, :] of the full
    result, the same values, computed there alone). steps: the steps plans - previous
    positions, where the caller has them (stride 1)."""
    if steps is not None:
        step = steps
    elif stride == 1:
        step = plans - previous_positions(plans)
    else:
        step = plans[..., stride - 1::stride, :] - plans[..., stride - 2::stride, :]
    step = step + torch.tensor([floor_m, 0.0], dtype=plans.dtype, device=plans.device)
    norm = step.norm(dim=-1)
    # per axis: a division broadcast over a last axis of 2 is slow in torch, its backward more
    return torch.stack([u / norm for u in step.unbind(-1)], dim=-1)
