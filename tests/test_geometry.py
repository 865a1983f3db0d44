"""models.geometry, the one copy of the geometry the safety metrics and the guidance costs
share: distances, crossings and convex polygons on hand-made values, the pruned nearest-piece
queries against brute force, Savitzky-Golay derivatives of known polynomials, directions of
travel, and one set of comfort limits for both users."""

from __future__ import annotations

import math

import pytest
import torch

from models.geometry import (ComfortLimits, box_signed_distance, inside_convex,
                             plan_heading, point_segment_distance, polyline_distance,
                             savgol_derivative, segments_cross, step_crossings,
                             step_direction)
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


def test_one_set_of_comfort_limits_for_metrics_and_guidance():
    limits = ComfortLimits()
    assert SafetyConfig().comfort == limits == GuidanceConfig().comfort_limits
    assert type(SafetyConfig().comfort) is type(GuidanceConfig().comfort_limits) is ComfortLimits
    assert (limits.min_lon_accel, limits.max_lon_accel, limits.max_abs_lat_accel,
            limits.max_abs_lon_jerk, limits.max_abs_jerk) == (-4.05, 2.40, 4.89, 4.13, 8.37)
