"""Compiled search of :func:`models.geometry.edge_signed_distance` (numba; imported on first
use, so that importing :mod:`models` does not import numba).

For every point it finds the nearest road-edge polyline, the nearest of that polyline's own
segments and the sign of the distance by the vertex rule. It replaced a torch search that
built (point, candidate polyline, segment) tensors, 80% of a guidance evaluation on a map
with road edges. The rule is the same: the projection, the distances and the cross products
are the same expressions in the points' dtype (no fastmath: no reassociation, no fused
multiply-add). Two things differ:

- segments are compared by their squared distances, so two whose distances round to the same
  float are told apart (the torch search took the first); the value then differs by an ulp;
- a polyline (or segment) is skipped only when its bounding circle, computed in float64 and
  grown by a slack far above any rounding (`_SLACK_REL`, `_SLACK_M`), is farther than the
  best distance so far. The torch search's bound had no slack, and torch.cdist's rounding
  dropped the nearest polyline for a point on the axis of a straight piece beyond its end
  (the circle then touches the point): it measured a farther one, or none (NaN).

Points are searched in their order, each trying first the winners of the last `_RECENT`
points (points come in runs along plans, and a box's corners meet different edges), which
only changes how soon the others are skipped, not the answer.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

# bounding circles are grown by these (float64), far above the rounding of any distance
_SLACK_REL, _SLACK_M = 1.0 + 1e-5, 1e-4
# winners of this many previous points are tried first (a box's corners meet different edges)
_RECENT = 4


@njit(cache=True)
def _circles(pts: np.ndarray, seg_ok: np.ndarray
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Bounding circles in float64: of each polyline's valid own segments (extended segments
    1..S - 2): centre (B, L, 2), radius (B, L), has (B, L) (any valid own segment); and of
    each segment: centre (B, L, S, 2) (its midpoint), radius (B, L, S) (half its length)."""
    n_b, n_l, n_s = seg_ok.shape
    centre = np.zeros((n_b, n_l, 2))
    radius = np.zeros((n_b, n_l))
    has = np.zeros((n_b, n_l), dtype=np.bool_)
    mid = np.zeros((n_b, n_l, n_s, 2))
    half = np.zeros((n_b, n_l, n_s))
    for b in range(n_b):
        for line in range(n_l):
            lo_x = lo_y = np.inf
            hi_x = hi_y = -np.inf
            for j in range(1, n_s - 1):
                if not seg_ok[b, line, j]:
                    continue
                has[b, line] = True
                x0, y0 = float(pts[b, line, j, 0]), float(pts[b, line, j, 1])
                x1, y1 = float(pts[b, line, j + 1, 0]), float(pts[b, line, j + 1, 1])
                lo_x, hi_x = min(lo_x, x0, x1), max(hi_x, x0, x1)
                lo_y, hi_y = min(lo_y, y0, y1), max(hi_y, y0, y1)
                mid[b, line, j, 0], mid[b, line, j, 1] = 0.5 * (x0 + x1), 0.5 * (y0 + y1)
                half[b, line, j] = _SLACK_REL * 0.5 * math.hypot(x1 - x0, y1 - y0) + _SLACK_M
            if not has[b, line]:
                continue
            cx, cy = 0.5 * (lo_x + hi_x), 0.5 * (lo_y + hi_y)
            r = 0.0
            for j in range(1, n_s - 1):
                if seg_ok[b, line, j]:
                    for i in (j, j + 1):
                        r = max(r, math.hypot(float(pts[b, line, i, 0]) - cx,
                                              float(pts[b, line, i, 1]) - cy))
            centre[b, line, 0], centre[b, line, 1] = cx, cy
            radius[b, line] = _SLACK_REL * r + _SLACK_M
    return centre, radius, has, mid, half


@njit(cache=True, inline="always")
def _beyond(px, py, cx, cy, r, limit) -> bool:
    """The point is farther than `limit` from every point of the circle (cx, cy, r)."""
    dx, dy = float(px) - cx, float(py) - cy
    reach = limit + r
    return dx * dx + dy * dy > reach * reach


@njit(cache=True)
def _nearest_circle(px, py, centre, b, lines) -> int:
    """The polyline among `lines` whose bounding circle's centre is nearest the point."""
    best, nearest = lines[0], np.inf
    for line in lines:
        dx, dy = float(px) - centre[b, line, 0], float(py) - centre[b, line, 1]
        if dx * dx + dy * dy < nearest:
            best, nearest = line, dx * dx + dy * dy
    return best


@njit(cache=True, inline="always")
def _remember(recent, line) -> None:
    """Put `line` first in recent (newest first), each line once."""
    last = len(recent) - 1
    for i in range(len(recent)):
        if recent[i] == line:
            last = i
            break
    for i in range(last, 0, -1):
        recent[i] = recent[i - 1]
    recent[0] = line


@njit(cache=True, inline="always")
def _side(px, py, seg_a, seg_e, b, line, j):
    """sign(cross(point - start, end - start)) of extended segment j."""
    rx, ry = px - seg_a[b, line, j, 0], py - seg_a[b, line, j, 1]
    return np.sign(rx * seg_e[b, line, j, 1] - ry * seg_e[b, line, j, 0])


@njit(cache=True, inline="always")
def _polyline(px, py, seg_a, seg_e, seg_ok, convex, mid, half, b, line, limit, zero, one,
              tiny):
    """(signed distance, extended segment, sign) of the point to one polyline: the torch
    ``_pair_signed``'s rule (the first nearest own segment; the vertex rule beyond its
    ends); segment -1 where every own segment is farther than `limit` (the polyline
    cannot win)."""
    n_s = seg_ok.shape[2]
    best_d2 = np.inf
    best_j = -1
    best_t = zero
    for j in range(1, n_s - 1):
        if not seg_ok[b, line, j] or _beyond(px, py, mid[b, line, j, 0], mid[b, line, j, 1],
                                            half[b, line, j], limit):
            continue
        rx, ry = px - seg_a[b, line, j, 0], py - seg_a[b, line, j, 1]
        ex, ey = seg_e[b, line, j, 0], seg_e[b, line, j, 1]
        ee = ex * ex + ey * ey
        if ee < tiny:
            ee = tiny
        t = (rx * ex + ry * ey) / ee
        tc = zero if t < zero else (one if t > one else t)
        ox, oy = rx - tc * ex, ry - tc * ey
        d2 = ox * ox + oy * oy
        if d2 < best_d2:
            best_d2, best_j, best_t = d2, j, t
    if best_j < 0:
        return np.inf, -1, zero
    prev = _side(px, py, seg_a, seg_e, b, line, best_j - 1)
    own = _side(px, py, seg_a, seg_e, b, line, best_j)
    nxt = _side(px, py, seg_a, seg_e, b, line, best_j + 1)
    before = max(own, prev) if convex[b, line, best_j - 1] else min(own, prev)
    after = max(own, nxt) if convex[b, line, best_j] else min(own, nxt)
    if best_t < zero and seg_ok[b, line, best_j - 1]:
        sign = before
    elif best_t > one and seg_ok[b, line, best_j + 1]:
        sign = after
    else:
        sign = own
    return sign * np.sqrt(best_d2), best_j, sign


@njit(cache=True)
def nearest_signed_segments(points, pts, seg_a, seg_e, seg_ok, convex, consts):
    """Per point (B, Q, 2): (winning polyline (B, Q), its extended segment (B, Q), the sign
    (B, Q)); polyline -1 where the point is not finite or no polyline has a valid segment.

    Args:
        points: (B, Q, 2); pts: the extended polylines (B, L, S + 1, 2), seg_a, seg_e their
            segments' starts and vectors (B, L, S, 2), seg_ok (B, L, S), convex (B, L, S - 1)
            (see :func:`models.geometry.edge_signed_distance`); consts: (0, 1, 1e-12) in the
            points' dtype.

    The nearest polyline wins; equally near ones, the larger signed distance, then the last.
    """
    zero, one, tiny = consts[0], consts[1], consts[2]
    centre, radius, has, mid, half = _circles(pts, seg_ok)
    n_b, n_q = points.shape[0], points.shape[1]
    out_line = np.full((n_b, n_q), -1, dtype=np.int64)
    out_seg = np.zeros((n_b, n_q), dtype=np.int64)
    out_sign = np.zeros((n_b, n_q), dtype=points.dtype)
    recent = np.full(_RECENT, -1, dtype=np.int64)   # the last points' winners, newest first
    tried = np.full(seg_ok.shape[1], -1, dtype=np.int64)   # the point a line was tried for
    for b in range(n_b):
        lines = np.nonzero(has[b])[0]
        recent[:] = -1
        tried[:] = -1
        for q in range(n_q):
            px, py = points[b, q, 0], points[b, q, 1]
            if len(lines) == 0 or not (np.isfinite(px) and np.isfinite(py)):
                continue
            if recent[0] < 0:
                recent[0] = _nearest_circle(px, py, centre, b, lines)
            best_abs, best_val, best_line, best_seg, best_sign = np.inf, -np.inf, -1, -1, zero
            for i in range(len(lines) + _RECENT):
                # first the recent winners (a tight bound early), then every other line
                line = recent[i] if i < _RECENT else lines[i - _RECENT]
                if line < 0 or tried[line] == q:
                    continue
                tried[line] = q
                limit = best_abs * _SLACK_REL + _SLACK_M
                if _beyond(px, py, centre[b, line, 0], centre[b, line, 1], radius[b, line],
                           limit):
                    continue
                val, seg, sign = _polyline(px, py, seg_a, seg_e, seg_ok, convex, mid, half, b,
                                           line, limit, zero, one, tiny)
                a = abs(val)
                if seg < 0:
                    continue
                if a < best_abs or (a == best_abs and (val > best_val or (
                        val == best_val and line > best_line))):
                    best_abs, best_val, best_line, best_seg, best_sign = a, val, line, seg, sign
            if best_line != recent[0]:
                _remember(recent, best_line)
            out_line[b, q], out_seg[b, q], out_sign[b, q] = best_line, best_seg, best_sign
    return out_line, out_seg, out_sign
