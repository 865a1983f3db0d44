"""Where in its lane a synthetic driver drives: a lateral offset from the path (lane centreline
or explicit path) as a function of arc length, so that a standing vehicle stays put.

d(s) = bias + a sin(2 pi s / lambda + phase) + cut * clip(kappa(s) * R_CUT, -1, 1)

- bias: the driver holds the lane off-centre (left positive);
- a slow sinusoid (wavelength 60-200 m): the wander within the lane, whose slope turns
  the heading by a few hundredths of a radian on straight roads (real WOMD: 0.03 rad median
  |heading change| over 8 s);
- cut: inside a turn (kappa: signed path curvature, smoothed over ~12 m) the driver cuts the
  corner (cut > 0, towards the inside) or swings wide (cut < 0), fully where the turn radius
  is at most R_CUT (left turns at LEFT_CUT of it: a left turner waiting in the junction
  would otherwise stand in the oncoming lane).

The SDC (an automated vehicle) keeps closer to the centreline than the other drivers (real
WOMD egos: 0.10 m median for the SDC, 0.32 m for the other tracks to predict).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from womd_curation.synthetic import fmath as fm

R_CUT = 15.0  # m
EDGE_ROOM = 0.45  # m: the most a driver drifts from the centreline towards oncoming traffic / the curb
NEIGHBOUR_ROOM = 0.6  # m: ... towards a lane of its own direction
LEFT_CUT = 0.3  # left turns cut less: the inside of a left turn is the oncoming traffic
SMOOTH = 25  # grid points (of 0.5 m) of the curvature average


@dataclass(frozen=True)
class LateralStyle:
    """A population of drivers: bias std and clip, wander amplitude range, cut range (m)."""

    bias_sd: float
    bias_max: float
    wander: tuple[float, float]  # amplitude of the sinusoid
    cut: tuple[float, float]


STYLES = {
    "sdc": LateralStyle(0.12, 0.35, (0.0, 0.15), (-0.1, 0.5)),
    "vehicle": LateralStyle(0.4, 1.0, (0.05, 0.55), (-0.5, 1.5)),
    "cyclist": LateralStyle(0.15, 0.3, (0.0, 0.2), (0.0, 0.3)),
}


@dataclass(frozen=True)
class Offsets:
    """Per-mover parameters, (n,) each."""

    bias: np.ndarray
    amp: np.ndarray
    wavenumber: np.ndarray  # 2 pi / lambda
    phase: np.ndarray
    cut: np.ndarray


def draw_offsets(rng: np.random.Generator, roles: list[str], lengths: np.ndarray,
                 edge_left: np.ndarray, edge_right: np.ndarray, extra: np.ndarray) -> Offsets:
    """Offset parameters for movers of the given roles ("sdc", "cyclist", anything else a
    vehicle) and lengths (n,) (m), whose lanes have oncoming traffic on the left (edge_left,
    (n,) bool: the lane next to the centre line) or the curb on the right (edge_right: parked
    cars, bike lane). Bias and wander together stay within EDGE_ROOM of the centreline
    towards such an edge and within NEIGHBOUR_ROOM towards a lane of the same direction,
    half of `extra` (n,) more in a lane that much wider; trucks and buses (> 7 m) never swing
    wide (their boxes would sweep the next lane)."""
    n = len(roles)
    st = [STYLES.get(r, STYLES["vehicle"]) for r in roles]
    sd = np.array([s.bias_sd for s in st])
    cap = np.array([s.bias_max for s in st])
    lo_w, hi_w = np.array([s.wander for s in st]).T
    lo_c, hi_c = np.array([s.cut for s in st]).T
    bias = np.clip(sd * rng.standard_normal(n), -cap, cap)
    amp = lo_w + (hi_w - lo_w) * rng.random(n)
    wavenumber = 2 * np.pi / rng.uniform(60.0, 200.0, n)
    phase = rng.uniform(0.0, 2 * np.pi, n)
    cut = lo_c + (hi_c - lo_c) * rng.random(n)
    cut = np.where(lengths > 7.0, np.maximum(cut, 0.0), cut)
    left = np.where(edge_left, EDGE_ROOM, NEIGHBOUR_ROOM) + extra / 2  # the most it drifts
    right = np.where(edge_right, EDGE_ROOM, NEIGHBOUR_ROOM) + extra / 2  # each way
    # a bias points away from a single edge (oncoming traffic, the curb)
    bias = np.where(edge_left & ~edge_right, -np.abs(bias),
                    np.where(edge_right & ~edge_left, np.abs(bias), bias))
    bias = np.clip(bias, -right, left)
    amp = np.minimum(amp, np.minimum(left - bias, right + bias))
    return Offsets(bias, amp, wavenumber, phase, cut)


def offsets(p: Offsets, s: np.ndarray, heading: np.ndarray, ds: float) -> np.ndarray:
    """Lateral offsets (n, M) at absolute arc lengths s (n, M) of paths with tangent heading
    (n, M, unwrapped) on a grid of step ds."""
    d = p.bias[:, None] + p.amp[:, None] * fm.sin(p.wavenumber[:, None] * s + p.phase[:, None])
    kappa = np.gradient(heading, ds, axis=1)
    h = SMOOTH // 2
    c = np.cumsum(np.pad(kappa, ((0, 0), (h + 1, h)), mode="edge"), axis=1)
    kappa = (c[:, SMOOTH:] - c[:, :-SMOOTH]) / SMOOTH
    turn = np.clip(kappa * R_CUT, -1.0, 1.0)
    return d + p.cut[:, None] * np.where(turn > 0.0, LEFT_CUT * turn, turn)


def shift(px: np.ndarray, py: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Paths (n, M), points ~equally spaced, moved d (n, M) metres to their left (normals from
    central differences)."""
    dx = np.empty_like(px)
    dy = np.empty_like(py)
    dx[:, 1:-1], dy[:, 1:-1] = px[:, 2:] - px[:, :-2], py[:, 2:] - py[:, :-2]
    dx[:, 0], dy[:, 0] = px[:, 1] - px[:, 0], py[:, 1] - py[:, 0]
    dx[:, -1], dy[:, -1] = px[:, -1] - px[:, -2], py[:, -1] - py[:, -2]
    k = d / np.maximum(np.sqrt(dx * dx + dy * dy), 1e-9)
    return px - dy * k, py + dx * k
