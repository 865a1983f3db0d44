"""models.geometry, the one copy of the geometry the safety metrics and the guidance costs
share: distances, crossings and convex polygons on hand-made values, the pruned nearest-piece
queries against brute force, the signed distance to oriented road edges (sides, ends, the
vertex rule at convex and concave corners, pieces joined by their ends, closed polylines,
invalid points, chunking, gradients), box corners, Savitzky-Golay derivatives of known
polynomials, directions of travel, and one set of comfort limits for both users."""

from __future__ import annotations

import math

import pytest
import torch

from models.geometry import (ComfortLimits, box_corners, box_signed_distance,
                             edge_signed_distance, inside_convex, plan_heading,
                             point_segment_distance, polyline_distance, savgol_derivative,
                             segments_cross, step_crossings, step_direction)
from models.guidance import GuidanceConfig
from models.safety import SafetyConfig

pytestmark = pytest.mark.usefixtures("one_torch_thread")
F64 = torch.float64
T = 80


def _t(*v: float) -> torch.Tensor:
    return torch.tensor(v, dtype=F64)


def test_point_segment_distance_values_and_a_finite_gradient_on_the_segment():
    a, b = _t(0, 0), _t(10, 0)
    pts = torch.tensor([[5.0, 3.0], [-4.0, 3.0], [13.0, -4.0], [2.0, 0.0]], dtype=F64)
    torch.testing.assert_close(point_segment_distance(pts, a, b), _t(3, 5, 5, 0))
    # a zero-length segment is its point
    assert float(point_segment_distance(_t(3, 4), a, a)) == pytest.approx(5.0)
    on = _t(2.0, 0.0).requires_grad_(True)
    point_segment_distance(on, a, b, eps=1e-12).backward()
    assert bool(torch.isfinite(on.grad).all())
    assert float(point_segment_distance(_t(2.0, 0.0), a, b, eps=1e-12)) == pytest.approx(1e-6)


def test_segments_cross_touching_counts_and_a_point_never_crosses():
    p, q = _t(0, 0), _t(2, 0)
    assert bool(segments_cross(p, q, _t(1, -1), _t(1, 1)))
    assert bool(segments_cross(p, q, _t(2, 0), _t(2, 1)))          # touching the end
    assert not bool(segments_cross(p, q, _t(2.01, -1), _t(2.01, 1)))
    assert not bool(segments_cross(p, p, _t(0, -1), _t(0, 1)))    # zero-length step


def test_box_signed_distance_outside_inside_and_rotated():
    half = _t(2.0, 1.0)
    unrotated, quarter = _t(1.0, 0.0), _t(0.0, 1.0)
    assert float(box_signed_distance(_t(5, 0), _t(0, 0), unrotated, half)) == pytest.approx(3.0)
    assert float(box_signed_distance(_t(5, 5), _t(0, 0), unrotated, half)) == pytest.approx(5.0)
    inside = float(box_signed_distance(_t(0.5, 0), _t(0, 0), unrotated, half))
    assert inside == pytest.approx(-1.0, abs=1e-5)          # 1e-6 m: the gradient-safe root
    # turned 90 deg the box reaches 1 m along x
    assert float(box_signed_distance(_t(5, 0), _t(0, 0), quarter, half)) == pytest.approx(4.0)


def test_inside_convex_polygon_and_a_polygon_without_area():
    square = torch.tensor([[[0.0, 0.0], [4.0, 0.0], [4.0, 4.0], [0.0, 4.0], [0.0, 4.0]]],
                          dtype=F64)                              # ccw, last vertex repeated
    pts = torch.tensor([[[[2.0, 2.0], [4.0, 1.0], [5.0, 1.0], [-0.1, 3.0]]]], dtype=F64)
    assert inside_convex(pts, square)[0, 0].tolist() == [True, True, False, False]
    assert not bool(inside_convex(pts, torch.zeros(1, 1, 2, dtype=F64)).any())


def _random_lines(g: torch.Generator, b: int = 3, n: int = 20, p: int = 10):
    lines = (torch.randn(b, n, 1, 2, generator=g, dtype=F64) * 30
             + torch.randn(b, n, p, 2, generator=g, dtype=F64).cumsum(2) * 2)
    return lines, torch.rand(b, n, generator=g) < 0.8


def test_pruned_map_queries_equal_brute_force():
    """polyline_distance and step_crossings measure only nearby pieces: the same answers as
    every point against every segment, on random polylines."""
    g = torch.Generator().manual_seed(0)
    lines, valid = _random_lines(g)
    b = lines.shape[0]
    s0, s1 = lines[:, :, :-1], lines[:, :, 1:]
    pts = torch.randn(b, 4, T, 2, generator=g, dtype=F64) * 30
    brute = point_segment_distance(pts[..., None, None, :], s0[:, None, None], s1[:, None, None])
    brute = torch.where(valid[:, None, None, :, None], brute, torch.inf).flatten(-2).amin(-1)
    got = polyline_distance(pts, lines, valid, 1.85)
    close = brute <= 1.85
    assert int(close.sum()) > 20
    torch.testing.assert_close(got[close], brute[close])
    assert bool((got[~close] > 1.85).all())
    plans = torch.randn(b, 4, T, 2, generator=g, dtype=F64).cumsum(2) * 3
    prev = torch.cat([torch.zeros_like(plans[..., :1, :]), plans[..., :-1, :]], dim=-2)
    brute_x = segments_cross(prev[..., None, None, :], plans[..., None, None, :],
                             s0[:, None, None], s1[:, None, None])
    brute_x = (brute_x & valid[:, None, None, :, None]).flatten(-2).any(-1)
    assert int(brute_x.sum()) > 20
    assert torch.equal(step_crossings(plans, lines, valid), brute_x)


@pytest.mark.parametrize("deriv, expected", [(1, lambda t: 3 - 4 * t + 1.5 * t ** 2),
                                             (2, lambda t: -4 + 3 * t),
                                             (3, lambda t: 3 + 0 * t)])
def test_savgol_derivatives_of_a_cubic_are_exact(deriv, expected):
    t = torch.arange(30, dtype=F64) * 0.1
    y = 1 + 3 * t - 2 * t ** 2 + 0.5 * t ** 3                     # ends use the edge windows
    torch.testing.assert_close(savgol_derivative(y, 9, 3, deriv), expected(t))


def test_directions_of_travel():
    t = torch.arange(1, T + 1, dtype=F64) * 0.1
    north = torch.stack([torch.zeros_like(t), 5.0 * t], -1)[None, None]
    torch.testing.assert_close(plan_heading(north)[0, 0, 10:],
                               torch.full((T - 10,), math.pi / 2, dtype=F64))
    stopped = torch.zeros(1, 1, T, 2, dtype=F64)
    torch.testing.assert_close(step_direction(stopped),
                               torch.tensor([1.0, 0.0], dtype=F64).expand(1, 1, T, 2))
    u = step_direction(north)                                      # 0.5 m steps + 0.05 m on x
    torch.testing.assert_close(u[0, 0, 5], torch.tensor([0.05, 0.5], dtype=F64)
                               / math.hypot(0.05, 0.5))
    wiggly = torch.cumsum(torch.randn(2, 3, T, 2, generator=torch.Generator().manual_seed(0),
                                      dtype=F64), dim=2)
    full = step_direction(wiggly)
    for stride in (2, 4, 8):                                # at the strided steps alone: equal
        assert torch.equal(step_direction(wiggly, stride=stride), full[:, :, stride - 1::stride])
    steps = wiggly - torch.cat([torch.zeros_like(wiggly[:, :, :1]), wiggly[:, :, :-1]], dim=2)
    assert torch.equal(step_direction(wiggly, steps=steps), full)


def test_one_set_of_comfort_limits_for_metrics_and_guidance():
    limits = ComfortLimits()
    assert SafetyConfig().comfort == limits == GuidanceConfig().comfort_limits
    assert type(SafetyConfig().comfort) is type(GuidanceConfig().comfort_limits) is ComfortLimits
    assert (limits.min_lon_accel, limits.max_lon_accel, limits.max_abs_lat_accel,
            limits.max_abs_lon_jerk, limits.max_abs_jerk) == (-4.05, 2.40, 4.89, 4.13, 8.37)


# ---------------------------------------------------------------- signed distance to road edges


def _lines(*polylines) -> tuple[torch.Tensor, torch.Tensor]:
    """(1, L, P, 2) polylines padded by repeating their last point, (1, L, P) valid."""
    p = max(len(x) for x in polylines)
    out = torch.zeros(1, len(polylines), p, 2, dtype=F64)
    valid = torch.zeros(1, len(polylines), p, dtype=torch.bool)
    for i, x in enumerate(polylines):
        x = torch.tensor(x, dtype=F64)
        out[0, i, :len(x)], out[0, i, len(x):] = x, x[-1]
        valid[0, i, :len(x)] = True
    return out, valid


def _sd(points, lines, valid, **kw) -> list[float]:
    return edge_signed_distance(torch.tensor([points], dtype=F64), lines, valid, **kw)[0].tolist()


def test_signed_distance_is_positive_on_the_right_of_a_road_edge():
    """An edge along +x (the road on its left, y > 0): 1 m left is -1, 1 m right +1; past
    its ends the distance is to the end point, signed by its line."""
    lines, valid = _lines([(-10.0, 0.0), (0.0, 0.0), (10.0, 0.0)])
    got = _sd([(0.0, 1.0), (3.0, -1.0), (13.0, -4.0), (-13.0, 4.0)], lines, valid)
    assert got == pytest.approx([-1.0, 1.0, 5.0, -5.0])
    # reversed, the same points change sides
    back, _ = _lines([(10.0, 0.0), (0.0, 0.0), (-10.0, 0.0)])
    assert _sd([(0.0, 1.0), (3.0, -1.0)], back, valid) == pytest.approx([1.0, -1.0])


LEFT = [(-10.0, 0.0), (-5.0, 0.0), (0.0, 0.0), (-4.33, 2.5), (-8.66, 5.0)]     # 150 deg left
RIGHT = [(-10.0, 0.0), (-5.0, 0.0), (0.0, 0.0), (-4.33, -2.5), (-8.66, -5.0)]  # 150 deg right


@pytest.mark.parametrize("corner, point, expected", [
    (LEFT, (1.0, 1.0), math.sqrt(2.0)),       # beyond the tip of a sharp convex corner: off
    (LEFT, (-5.0, 1.0), -1.0),                 # inside the corner (on the road)
    (RIGHT, (1.0, -1.0), -math.sqrt(2.0)),    # beyond the tip of a concave corner: on the road
    (RIGHT, (-5.0, -1.0), 1.0),                # inside the thin wedge: off the road
])
def test_the_vertex_rule_at_convex_and_concave_corners(corner, point, expected):
    """Beyond the vertex, the two segments' sides disagree: the larger sign at a convex
    (left-turning) vertex, the smaller at a concave one (the Waymo rule)."""
    lines, valid = _lines(corner)
    assert _sd([point], lines, valid) == pytest.approx([expected])


@pytest.mark.parametrize("corner, point, expected", [(LEFT, (1.0, 1.0), math.sqrt(2.0)),
                                                     (RIGHT, (1.0, -1.0), -math.sqrt(2.0))])
def test_pieces_joined_by_their_ends_equal_the_whole_polyline(corner, point, expected):
    """The corner cut into two pieces at its vertex: with each piece's neighbouring point
    (before / after) the vertex is judged as in the whole polyline; without them the concave
    corner's tip reads as off the road (each end alone follows its own segment)."""
    lines, valid = _lines(corner[:3], corner[2:])
    before = (torch.tensor([[[0.0, 0.0], list(corner[1])]], dtype=F64),
              torch.tensor([[False, True]]))
    after = (torch.tensor([[list(corner[3]), [0.0, 0.0]]], dtype=F64),
             torch.tensor([[True, False]]))
    assert _sd([point], lines, valid, before=before, after=after) == pytest.approx([expected])
    alone = _sd([point], lines, valid)[0]
    assert alone == pytest.approx(abs(expected))       # right only by chance at the convex one


def test_a_closed_island_and_the_nearest_polyline_wins():
    """A median island drawn clockwise (the road outside it on the left): inside is off the
    road; a road edge farther away does not change the nearest one's verdict."""
    island = [(0.0, 0.0), (0.0, 4.0), (10.0, 4.0), (10.0, 0.0), (0.0, 0.0)]
    far = [(-50.0, -20.0), (50.0, -20.0)]
    lines, valid = _lines(island, far)
    before = (torch.tensor([[island[-2], [0.0, 0.0]]], dtype=F64), torch.tensor([[True, False]]))
    after = (torch.tensor([[island[1], [0.0, 0.0]]], dtype=F64), torch.tensor([[True, False]]))
    got = _sd([(5.0, 2.0), (5.0, -1.0), (-1.0, -1.0), (5.0, -19.0)], lines, valid,
              before=before, after=after)
    assert got == pytest.approx([2.0, -1.0, -math.sqrt(2.0), -1.0])


def test_invalid_points_are_ignored_and_no_edge_is_nan():
    """Points of another level (invalid) are not the edge: the road edge 1 m to the right is
    measured, not the overpass's edge above it; without any valid segment the answer is NaN."""
    lines, valid = _lines([(-10.0, -1.0), (10.0, -1.0)], [(-10.0, 0.5), (10.0, 0.5)])
    assert _sd([(0.0, 0.0)], lines, valid) == pytest.approx([0.5])     # the overpass's
    valid[0, 1] = False
    assert _sd([(0.0, 0.0)], lines, valid) == pytest.approx([-1.0])
    valid[0, 0, 1] = False                                  # one valid point: no segment
    assert math.isnan(_sd([(0.0, 0.0)], lines, valid)[0])


def _random_edges(seed: int, dtype=F64):
    g = torch.Generator().manual_seed(seed)
    lines = torch.cumsum(torch.randn(3, 20, 6, 2, generator=g, dtype=dtype), dim=2) * 3.0
    valid = torch.rand(3, 20, 6, generator=g) < 0.9
    # runs of nearby points (as along plans) and scattered ones
    runs = torch.cumsum(torch.randn(3, 40, 2, generator=g, dtype=dtype), dim=1) * 0.7
    points = torch.cat([runs, torch.randn(3, 40, 2, generator=g, dtype=dtype) * 6.0], dim=1)
    return points, lines, valid


@pytest.mark.parametrize("dtype", [F64, torch.float32])
def test_signed_distance_is_the_nearest_polyline_in_any_point_order_and_has_a_gradient(dtype):
    """The search (pruned, each point starting from the previous one's winner) gives each
    polyline alone's answer of smallest |distance|, whatever the order of the points."""
    points, lines, valid = _random_edges(0, dtype)
    whole = edge_signed_distance(points, lines, valid)
    for b in range(3):                                      # each polyline alone, brute force
        alone = torch.stack([edge_signed_distance(points[b:b + 1], lines[b:b + 1, i:i + 1],
                                                  valid[b:b + 1, i:i + 1])[0]
                             for i in range(20)], dim=-1)                  # (80, 20)
        alone = torch.where(alone.isnan(), torch.inf, alone)
        pick = alone.abs().argmin(dim=-1, keepdim=True)
        assert torch.equal(whole[b], alone.gather(1, pick)[:, 0])
    order = torch.randperm(points.shape[1], generator=torch.Generator().manual_seed(1))
    assert torch.equal(edge_signed_distance(points[:, order], lines, valid), whole[:, order])
    p = points[:1, :5].to(F64).clone().requires_grad_(True)
    torch.autograd.gradcheck(
        lambda x: edge_signed_distance(x, lines[:1].to(F64), valid[:1], eps=1e-12), (p,))


def test_a_point_on_a_straight_pieces_axis_beyond_its_end_finds_that_piece():
    """There the piece's bounding circle touches the point (its lower bound equals the
    distance), so a bound computed without slack for rounding can drop the nearest piece:
    the previous torch search measured the next one instead (a float32 plan in a store)."""
    end = torch.tensor([46.95846, -2.8567142])
    step = torch.tensor([0.1110878, -0.0023298])
    piece = end + torch.arange(10.0)[:, None] * step
    far = torch.tensor([[38.3222, -12.5204]]) + torch.arange(10.0)[:, None] * torch.tensor(
        [[0.96, 1.08]])
    lines = torch.stack([far, piece])[None]                                # (1, 2, 10, 2)
    clutter = far[None, None] + 40.0 + torch.arange(30.0)[None, :, None, None]
    lines = torch.cat([lines, clutter], dim=1)
    valid = torch.ones(lines.shape[:3], dtype=torch.bool)
    unit = step / step.norm()
    points = piece[-1] + torch.linspace(1.0, 9.0, 33)[:, None] * unit     # on the axis
    got = edge_signed_distance(points[None], lines, valid)[0]
    want = torch.linalg.vector_norm(points - piece[-1], dim=-1)
    torch.testing.assert_close(got.abs(), want, rtol=1e-5, atol=1e-5)


def test_a_point_that_is_not_finite_has_no_distance():
    points, lines, valid = _random_edges(2)
    points[0, 3] = torch.nan
    points[1, 7, 0] = torch.inf
    got = edge_signed_distance(points, lines, valid)
    assert got[0, 3].isnan() and got[1, 7].isnan()
    assert torch.isfinite(got).sum() == got.numel() - 2


def test_box_corners():
    c = box_corners(_t(1.0, 2.0), _t(0.0, 1.0), _t(4.0, 2.0))          # facing +y
    assert c.tolist() == [[0.0, 4.0], [2.0, 4.0], [2.0, 0.0], [0.0, 0.0]]
