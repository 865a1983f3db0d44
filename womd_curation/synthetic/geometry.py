"""Polyline geometry of the synthetic generator: resampling, normals, offsets, Hermite
connectors, rectangles (local metric frame)."""

from __future__ import annotations

import numpy as np

from womd_curation.synthetic import fmath as fm

LANE_SPACING = 0.5  # metres between polyline points (WOMD: ~0.49 m)


def resample(pts: np.ndarray, spacing: float = LANE_SPACING) -> np.ndarray:
    """(n, 2) polyline -> (m, 2) with equal steps of ~`spacing` metres (ends kept)."""
    d = pts[1:] - pts[:-1]
    s = np.empty(len(pts))
    s[0] = 0.0
    np.cumsum(np.sqrt(d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1]), out=s[1:])
    m = max(2, int(round(s[-1] / spacing)) + 1)
    t = np.arange(m) * (s[-1] / (m - 1))
    out = np.empty((m, 2))
    out[:, 0] = np.interp(t, s, pts[:, 0])
    out[:, 1] = np.interp(t, s, pts[:, 1])
    return out


def normals(pts: np.ndarray) -> np.ndarray:
    """Unit left normals of a polyline, (n, 2)."""
    d = np.empty_like(pts)
    d[1:-1] = pts[2:] - pts[:-2]
    d[0] = pts[1] - pts[0]
    d[-1] = pts[-1] - pts[-2]
    norm = np.sqrt(d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1])
    out = np.empty_like(pts)
    out[:, 0] = -d[:, 1] / norm
    out[:, 1] = d[:, 0] / norm
    return out


def offset(pts: np.ndarray, d: float | np.ndarray, nrm: np.ndarray | None = None) -> np.ndarray:
    """The polyline moved `d` metres to its left (negative: right)."""
    nrm = normals(pts) if nrm is None else nrm
    return pts + nrm * np.asarray(d, dtype=float).reshape(-1, 1)


_U = np.linspace(0.0, 1.0, 48)[:, None]
_U2 = _U * _U
_U3 = _U2 * _U  # not `_U**3`: numpy's pow differs between CPUs
_HERMITE_B = (2 * _U3 - 3 * _U2 + 1, _U3 - 2 * _U2 + _U, -2 * _U3 + 3 * _U2, _U3 - _U2)  # (48, 1) each


def hermite(p0: np.ndarray, t0: np.ndarray, p1: np.ndarray, t1: np.ndarray,
            scale: float = 1.0) -> np.ndarray:
    """Cubic Hermite curve from p0 (unit tangent t0) to p1 (unit tangent t1), (48, 2)."""
    m = scale * fm.hypot(*(p1 - p0).tolist())
    b0, b1, b2, b3 = _HERMITE_B  # the basis weights summed in a fixed order, not a BLAS product
    return ((b0 * p0 + b1 * (m * t0)) + b2 * p1) + b3 * (m * t1)


def blend(ra: np.ndarray, rb: np.ndarray, s0: float, start: float, dur: float
          ) -> tuple[np.ndarray, float, float]:
    """A lane change from polyline ra to rb (point-aligned, (n, 2)): a quintic smoothstep
    over `dur` metres from arc length `start` (moved so that it begins after s0 + 2 m and
    completes 5 m before ra's end where it can). Returns the path and the change's start and
    end arc lengths."""
    d = ra[1:] - ra[:-1]
    sa = np.empty(len(ra))
    sa[0] = 0.0
    np.cumsum(np.sqrt(d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1]), out=sa[1:])
    end = sa[-1] - 5.0
    dur = min(dur, max(end - s0 - 5.0, 10.0))
    start = max(min(start, end - dur), s0 + 2.0)
    u = np.clip((sa - start) / dur, 0.0, 1.0)
    w = (u * u * u) * (10 - 15 * u + 6 * (u * u))  # quintic smoothstep (no `**`: pow differs by CPU)
    return resample(ra * (1 - w)[:, None] + rb * w[:, None]), start, start + dur


def unit(angle: float) -> np.ndarray:
    return fm.unit(angle)


def rect(c0: np.ndarray, c1: np.ndarray, nrm: np.ndarray, left: float, right: float) -> np.ndarray:
    """Polygon (4, 2) spanning from c0 to c1 (along a road), `left` / `right` metres aside."""
    return np.array([c0 - nrm * right, c1 - nrm * right, c1 + nrm * left, c0 + nrm * left])
