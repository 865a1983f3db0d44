"""Compiled loops of :mod:`features.polylines` and :mod:`features.flatten` (numba;
imported on first use, so that importing :mod:`features` does not import numba).

They compute exactly what the numpy expressions they replace computed, operation for
operation in the same order, with IEEE arithmetic (no fastmath: no reassociation, no fused
multiply-add), so the values are bit for bit the same:

- :func:`at`: ``polylines._at`` (searchsorted on the arc lengths, the segment clamped to the
  feature: searched inside the feature, the same index; the fraction along it clipped to
  [0, 1] as ``np.clip`` clips, -0.0 to 0.0);
- :func:`layout`: the piece split, the resampling positions and points, and the runs of
  original vertices by the piece they fall in (``MapPolylines._layout``).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

_EPS = 1e-9  # = flatten.EPS


@njit(cache=True, inline="always")
def _seg(arc: np.ndarray, lo: int, hi: int, g: float, start: int) -> int:
    """np.clip(np.searchsorted(arc, g, side="right") - 1, lo, hi) (arc sorted, no NaN;
    lo <= hi): the last i in [lo, hi] with arc[i] <= g, lo if none. Only arc[lo..hi] decide
    it, so it is searched there: by bisection (start < 0), or by walking from `start` (the
    previous point's, for increasing g)."""
    if start < 0:
        if arc[lo] > g:
            return lo
        a, b = lo, hi  # arc[a] <= g
        while a < b:
            m = (a + b + 1) >> 1
            if arc[m] <= g:
                a = m
            else:
                b = m - 1
        return a
    i = min(max(start, lo), hi)
    while i < hi and arc[i + 1] <= g:
        i += 1
    while i > lo and arc[i] > g:
        i -= 1
    return i


@njit(cache=True, inline="always")
def _point(arc, x, y, z, f_first, f_last, g, out_x, out_y, out_z, out_seg, r, c, start):
    seg = _seg(arc, f_first, max(f_first, f_last - 1), g, start)
    nxt = min(seg + 1, f_last)
    span = arc[nxt] - arc[seg]
    frac = (g - arc[seg]) / (span if span > _EPS else np.inf)
    frac = frac if frac > 0.0 else 0.0  # np.clip(frac, 0.0, 1.0), no NaN here
    frac = frac if frac < 1.0 else 1.0
    out_x[r, c] = x[seg] + frac * (x[nxt] - x[seg])
    out_y[r, c] = y[seg] + frac * (y[nxt] - y[seg])
    out_z[r, c] = z[seg] + frac * (z[nxt] - z[seg])
    out_seg[r, c] = seg
    return seg


@njit(cache=True)
def at(arc, x, y, z, first, last, feat, g):
    """(x, y, z, segment) (n, m) of the points at flat arc positions g (n, m) on the
    features feat (n,) (first / last: their flat first / last vertex, by feature)."""
    n, m = g.shape
    ox, oy, oz = np.empty((n, m)), np.empty((n, m)), np.empty((n, m))
    seg = np.empty((n, m), np.int64)
    for r in range(n):
        f = feat[r]
        for c in range(m):
            _point(arc, x, y, z, first[f], last[f], g[r, c], ox, oy, oz, seg, r, c, -1)
    return ox, oy, oz, seg


@njit(cache=True)
def layout(arc, x, y, z, first, last, feature_of, t, max_length_m):
    """The pieces of the flattened features: (piece_feat, piece_j, n_pieces, piece_len,
    qx, qy, qz, seg, vstart, hit), as MapPolylines._layout computes them."""
    nf = first.size
    length = np.empty(nf)
    n_pieces = np.empty(nf, np.int64)
    piece_len = np.empty(nf)
    piece_first = np.empty(nf, np.int64)
    total = 0
    for f in range(nf):
        length[f] = arc[last[f]] - arc[first[f]]
        if max_length_m > 0:
            v = math.ceil(length[f] / max_length_m - 1e-9)
            n_pieces[f] = np.int64(v if v > 1.0 else 1.0)  # np.maximum(1, v).astype(int64)
        else:
            n_pieces[f] = 1
        piece_len[f] = length[f] / np.float64(n_pieces[f])
        piece_first[f] = total
        total += n_pieces[f]
    k = t.size
    piece_feat = np.empty(total, np.int64)
    piece_j = np.empty(total, np.int64)
    qx, qy, qz = np.empty((total, k)), np.empty((total, k)), np.empty((total, k))
    seg = np.empty((total, k), np.int64)
    p = 0
    for f in range(nf):
        start = arc[first[f]]
        for j in range(n_pieces[f]):
            piece_feat[p] = f
            piece_j[p] = j
            prev = -1
            for c in range(k):
                g = start + (np.float64(j) + t[c]) * piece_len[f]
                prev = _point(arc, x, y, z, first[f], last[f], g, qx, qy, qz, seg, p, c, prev)
            p += 1
    # The original vertices by the piece they fall in, as runs.
    q = arc.size
    vstart = np.empty(q, np.int64)
    hit = np.empty(q, np.int64)
    runs = 0
    prev = -1
    for i in range(q):
        f = feature_of[i]
        if n_pieces[f] == 1:  # min(j, 0) with j >= 0: the arc never decreases
            vp = piece_first[f]
        else:
            pl = piece_len[f]
            s_local = arc[i] - arc[first[f]]
            j = np.int64(math.floor(s_local / (pl if pl > _EPS else np.inf)))
            vp = piece_first[f] + min(j, n_pieces[f] - 1)
        if i == 0 or vp != prev:
            vstart[runs] = i
            hit[runs] = vp
            runs += 1
        prev = vp
    return (piece_feat, piece_j, n_pieces, piece_len, qx, qy, qz, seg, vstart[:runs].copy(),
            hit[:runs].copy())


@njit(cache=True)
def _vertex_arrays(counts):
    """(first, last) vertex of each feature laid out one after another with `counts`
    vertices each, and the empty per-vertex arrays x, y, z, src, feature_of."""
    first = np.empty(counts.size, np.int64)
    last = np.empty(counts.size, np.int64)
    total = 0
    for i in range(counts.size):
        first[i] = total
        total += counts[i]
        last[i] = total - 1
    return (first, last, np.empty(total), np.empty(total), np.empty(total),
            np.empty(total, np.int64), np.empty(total, np.int64))


@njit(cache=True)
def flatten_from(bx, by, bz, bsrc, bfirst, blast, bseg_len, bux, buy, features):
    """flatten.flatten_from: (x, y, z, src, feature_of, first, last, arc, ux, uy,
    seg_len) of `features` from the flattening of all features (b*; per-segment arrays
    padded to one entry per vertex). arc is np.cumsum's sequential sum."""
    nf = features.size
    counts = np.empty(nf, np.int64)
    for i in range(nf):
        counts[i] = blast[features[i]] - bfirst[features[i]] + 1
    first, last, x, y, z, src, feature_of = _vertex_arrays(counts)
    total = x.size
    nseg = max(total - 1, 0)
    seg_len, ux, uy = np.empty(nseg), np.empty(nseg), np.empty(nseg)
    q = 0
    for i in range(nf):
        f = features[i]
        for v in range(bfirst[f], blast[f] + 1):
            x[q], y[q], z[q], src[q] = bx[v], by[v], bz[v], bsrc[v]
            feature_of[q] = i
            if q < nseg:
                seg_len[q], ux[q], uy[q] = bseg_len[v], bux[v], buy[v]
            q += 1
    arc = np.empty(nseg + 1)
    arc[0] = 0.0
    for i in range(nseg):
        arc[i + 1] = seg_len[i] if i == 0 else arc[i] + seg_len[i]
    return x, y, z, src, feature_of, first, last, arc, ux, uy, seg_len


@njit(cache=True)
def flatten_vertices(offsets, px, py, pz, features, closed):
    """flatten.flatten's vertices: (x, y, z, src, feature_of, first, last, dx, dy) of
    `features` (a closed one's first vertex repeated at its end)."""
    nf = features.size
    counts = np.empty(nf, np.int64)
    for i in range(nf):
        counts[i] = offsets[features[i] + 1] - offsets[features[i]] + (1 if closed[i] else 0)
    first, last, x, y, z, src, feature_of = _vertex_arrays(counts)
    total = x.size
    q = 0
    for i in range(nf):
        f = features[i]
        n = offsets[f + 1] - offsets[f]
        for local in range(last[i] - first[i] + 1):
            s = offsets[f] + (local % n if closed[i] else local)
            x[q], y[q], z[q], src[q] = px[s], py[s], pz[s], s
            feature_of[q] = i
            q += 1
    nseg = max(total - 1, 0)
    dx, dy = np.empty(nseg), np.empty(nseg)
    for i in range(nseg):
        dx[i] = x[i + 1] - x[i]
        dy[i] = y[i + 1] - y[i]
    return x, y, z, src, feature_of, first, last, dx, dy


@njit(cache=True)
def flatten_segments(feature_of, first, last, dx, dy, seg_len, eps):
    """flatten.flatten's segments from their lengths (np.hypot(dx, dy)): the lengths
    with 0 across feature boundaries (in place), the arc lengths (np.cumsum's sequential
    sum), and the unit directions, a degenerate in-feature segment taking that of the
    nearest good segment of its feature before it, else after it, else (0, 0)."""
    nseg = seg_len.size
    ux, uy = np.empty(nseg), np.empty(nseg)
    fill = False
    for i in range(nseg):
        within = feature_of[i + 1] == feature_of[i]
        if not within:
            seg_len[i] = 0.0
        good = seg_len[i] > eps
        inv = 1.0 / (seg_len[i] if good else 1.0)
        ux[i] = dx[i] * inv
        uy[i] = dy[i] * inv
        if within and not good:
            fill = True
    arc = np.empty(nseg + 1)
    arc[0] = 0.0
    for i in range(nseg):
        arc[i + 1] = seg_len[i] if i == 0 else arc[i] + seg_len[i]
    if fill:
        fwd = np.empty(nseg, np.int64)
        bwd = np.empty(nseg, np.int64)
        m = -1
        for i in range(nseg):
            if seg_len[i] > eps:
                m = i
            fwd[i] = m
        m = nseg
        for i in range(nseg - 1, -1, -1):
            if seg_len[i] > eps:
                m = i
            bwd[i] = m
        fx, fy = np.empty(nseg), np.empty(nseg)
        for i in range(nseg):
            f = feature_of[i]
            use_fwd = fwd[i] >= 0 and fwd[i] >= first[f]
            use_bwd = (not use_fwd) and bwd[i] < last[f]
            if use_fwd:
                fx[i], fy[i] = ux[fwd[i]], uy[fwd[i]]
            elif use_bwd:
                fx[i], fy[i] = ux[bwd[i]], uy[bwd[i]]
            else:
                fx[i], fy[i] = 0.0, 0.0
        ux, uy = fx, fy
    return arc, ux, uy


@njit(cache=True)
def select(px, py, offsets, ox, oy, num):
    """MapPolylines._select for more than `num` features: the features no farther from
    (ox, oy) than the num-th nearest (squared distance of their nearest point), sorted."""
    nf = offsets.size - 1
    d2 = np.empty(nf)
    for f in range(nf):
        m = np.inf
        for i in range(offsets[f], offsets[f + 1]):
            ex, ey = px[i] - ox, py[i] - oy
            v = ex * ex + ey * ey
            if v < m or i == offsets[f]:
                m = v
        d2[f] = m
    cut = np.partition(d2, num - 1)[num - 1]
    return np.flatnonzero(d2 <= cut)


@njit(cache=True)
def rank(qx, qy, fx, fy, vstart, hit, ox, oy, num):
    """The `num` nearest pieces, nearest first (ties by index): a piece's squared distance
    is that of its nearest resampled point or original vertex (runs `vstart` of the flat
    vertices fx, fy, in piece `hit`)."""
    n, k = qx.shape
    d2 = np.empty(n)
    for p in range(n):
        m = np.inf
        for c in range(k):
            dx, dy = qx[p, c] - ox, qy[p, c] - oy
            v = dx * dx + dy * dy
            if v < m or c == 0:
                m = v
        d2[p] = m
    q = fx.size
    for r in range(vstart.size):
        end = vstart[r + 1] if r + 1 < vstart.size else q
        m = np.inf
        for i in range(vstart[r], end):
            ex, ey = fx[i] - ox, fy[i] - oy
            v = ex * ex + ey * ey
            if v < m or i == vstart[r]:
                m = v
        h = hit[r]
        if m < d2[h]:
            d2[h] = m
    return np.argsort(d2, kind="mergesort")[:num]
