"""The nearest-pieces queries give, bit for bit, what the plain numpy algorithm gives.

features.polylines shares work between queries (a kept flattening, subsets that use their
root's, a kept layout of every piece) and runs compiled loops (features._pieces_jit); the
sample store's bytes must not move. The reference below is the numpy implementation they
replaced, on random maps with the degenerate cases (duplicated points, single points,
zero-length features, closed polygons and lanes).
"""

from __future__ import annotations

import numpy as np
import pytest

from features.polylines import CLOSED_TOL_M, NUM_ATTRIBUTES, MapPolylines
from womd_curation.scenario import POLYGON_KINDS

EPS = 1e-9


def _ref_flatten(kind, offsets, px, py, pz, features):
    n = np.diff(offsets)[features]
    closed = np.isin(kind[features], np.asarray(POLYGON_KINDS, np.int8)) & (n >= 3)
    n_eff = n + closed
    first = np.concatenate([[0], np.cumsum(n_eff)[:-1]]).astype(np.int64)
    last = first + n_eff - 1
    feature_of = np.repeat(np.arange(features.size), n_eff)
    local = np.arange(feature_of.size) - first[feature_of]
    if closed.any():
        local = local % n[feature_of]
    src = offsets[features][feature_of] + local
    x, y = px[src], py[src]
    dx, dy = np.diff(x), np.diff(y)
    seg_len = np.hypot(dx, dy)
    within = feature_of[1:] == feature_of[:-1]
    seg_len[~within] = 0.0
    arc = np.concatenate([[0.0], np.cumsum(seg_len)])
    good = seg_len > EPS
    inv = 1.0 / np.where(good, seg_len, 1.0)
    ux, uy = dx * inv, dy * inv
    if not good[within].all():
        pos = np.arange(seg_len.size)
        fwd = np.maximum.accumulate(np.where(good, pos, -1))
        bwd = np.minimum.accumulate(np.where(good, pos, pos.size)[::-1])[::-1]
        seg_feat = feature_of[:-1]
        use_fwd = (fwd >= 0) & (fwd >= first[seg_feat])
        use_bwd = ~use_fwd & (bwd < last[seg_feat])
        take = np.where(use_fwd, fwd, np.where(use_bwd, bwd, 0))
        ok = use_fwd | use_bwd
        ux, uy = np.where(ok, ux[take], 0.0), np.where(ok, uy[take], 0.0)
    return dict(x=x, y=y, z=pz[src], src=src, first=first, last=last, arc=arc, ux=ux, uy=uy,
                feature_of=feature_of)


def _ref_at(fl, feat, g):
    f_first, f_last = fl["first"][feat][:, None], fl["last"][feat][:, None]
    seg = np.searchsorted(fl["arc"], g, side="right") - 1
    seg = np.clip(seg, f_first, np.maximum(f_first, f_last - 1))
    nxt = np.minimum(seg + 1, f_last)
    span = fl["arc"][nxt] - fl["arc"][seg]
    frac = np.clip((g - fl["arc"][seg]) / np.where(span > EPS, span, np.inf), 0.0, 1.0)
    return tuple(fl[c][seg] + frac * (fl[c][nxt] - fl[c][seg]) for c in "xyz") + (seg,)


def _ref_query(p: MapPolylines, origin, num, k, max_length_m):
    """(points, directions, attributes, points 3-d, ends, ends valid) of the original code."""
    ox, oy = float(origin[0]), float(origin[1])
    ex, ey = p.px - ox, p.py - oy
    d2_point = ex * ex + ey * ey
    d2_feature = np.minimum.reduceat(d2_point, p.offsets[:-1])
    sel = np.arange(p.num_features)
    if sel.size > num:
        sel = sel[d2_feature <= np.partition(d2_feature, num - 1)[num - 1]]
    fl = _ref_flatten(p.kind, p.offsets, p.px, p.py, p.pz, sel)
    length = fl["arc"][fl["last"]] - fl["arc"][fl["first"]]
    n_pieces = (np.maximum(1, np.ceil(length / max_length_m - 1e-9)).astype(np.int64)
                if max_length_m > 0 else np.ones(sel.size, np.int64))
    piece_len = length / n_pieces
    feat = np.repeat(np.arange(sel.size), n_pieces)
    piece_first = np.concatenate([[0], np.cumsum(n_pieces)[:-1]])
    j = np.arange(feat.size) - piece_first[feat]
    g = (fl["arc"][fl["first"][feat]][:, None]
         + (j[:, None] + np.linspace(0.0, 1.0, k)[None, :]) * piece_len[feat][:, None])
    qx, qy, qz, seg = _ref_at(fl, feat, g)
    d2_piece = ((qx - ox) ** 2 + (qy - oy) ** 2).min(axis=1)
    fo = fl["feature_of"]
    pl = piece_len[fo]
    jv = np.floor((fl["arc"] - fl["arc"][fl["first"]][fo])
                  / np.where(pl > EPS, pl, np.inf)).astype(np.int64)
    vpiece = piece_first[fo] + np.minimum(jv, n_pieces[fo] - 1)
    vstart = np.flatnonzero(np.concatenate([[True], vpiece[1:] != vpiece[:-1]]))
    hit = vpiece[vstart]
    d2_piece[hit] = np.minimum(d2_piece[hit], np.minimum.reduceat(d2_point[fl["src"]], vstart))
    o = np.argsort(d2_piece, kind="stable")[:num]
    if fl["ux"].size:
        sidx = np.minimum(seg, fl["ux"].size - 1)
        has_len = (fl["last"] > fl["first"])[feat][:, None]
        dx, dy = np.where(has_len, fl["ux"][sidx], 0.0), np.where(has_len, fl["uy"][sidx], 0.0)
    else:
        dx, dy = np.zeros_like(qx), np.zeros_like(qy)
    f, jo = feat[o], j[o]
    first, last = fl["first"][f], fl["last"][f]
    start, total = fl["arc"][first], fl["arc"][last] - fl["arc"][first]
    step = piece_len[f] / (k - 1)
    closed = (np.hypot(fl["x"][last] - fl["x"][first], fl["y"][last] - fl["y"][first])
              <= CLOSED_TOL_M) & (last > first)
    before = np.where(jo > 0, jo * piece_len[f] - step, total - step)
    after = np.where(jo < n_pieces[f] - 1, (jo + 1) * piece_len[f] + step, step)
    bx, by, bz, _ = _ref_at(fl, f, start[:, None] + np.stack([before, after], -1))
    valid = np.stack([(jo > 0) | closed, (jo < n_pieces[f] - 1) | closed], -1) \
        & (step > EPS)[:, None]
    return (np.stack([qx[o], qy[o]], -1), np.stack([dx[o], dy[o]], -1),
            p.attributes[sel[f]], np.stack([qx[o], qy[o], qz[o]], -1),
            np.where(valid[..., None], np.stack([bx, by, bz], -1), 0.0), valid)


def _random_map(rng) -> MapPolylines:
    f = int(rng.integers(1, 30))
    kinds = rng.integers(1, 8, f).astype(np.int8)
    counts = rng.choice([1, 2, 3, 4, 7, 20, 60], f)
    pts = []
    for c in counts:
        steps = rng.normal(0, rng.choice([0.0, 0.5, 5.0, 30.0]), (c, 2))
        if rng.random() < 0.3:
            steps[rng.random(c) < 0.4] = 0.0  # duplicated points
        xy = rng.uniform(-300, 300, 2) + np.cumsum(steps, 0)
        if c > 3 and rng.random() < 0.2:
            xy[-1] = xy[0]  # closed
        pts.append(np.concatenate([xy, rng.normal(0, 3, (c, 1))], 1))
    p = np.concatenate(pts)
    offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    attrs = rng.normal(size=(f, NUM_ATTRIBUTES)).astype(np.float32)
    return MapPolylines(np.arange(f, dtype=np.int64), kinds, offsets, p[:, 0].copy(),
                        p[:, 1].copy(), attrs, p[:, 2].copy())


def _same(a, b) -> bool:
    return all(x.dtype == y.dtype and x.shape == y.shape and x.tobytes() == y.tobytes()
               for x, y in zip(a, b))


@pytest.mark.parametrize("seed", range(4))
def test_queries_match_the_numpy_reference_bit_for_bit(seed):
    rng = np.random.default_rng(seed)
    for _ in range(40):
        root = _random_map(rng)
        maps = [root]
        keep = rng.random(root.num_features) < 0.5
        if keep.any():
            maps.append(root.subset(keep))  # shares the root's flattening
        if rng.random() < 0.5:
            root._base()  # later queries of the root take their features out of it
        for p in maps:
            for _ in range(5):
                origin = rng.uniform(-350, 350, 2)
                k = int(rng.choice([2, 3, 10]))
                length = float(rng.choice([0.0, 3.0, 20.0]))
                num = int(rng.choice([1, 3, 10, 1000]))  # 1000: every feature
                ref = _ref_query(p, origin, num, k, length)
                assert _same(p.nearest_pieces(origin, num, k, length), ref[:3])
                assert _same(p.nearest_pieces_3d(origin, num, k, length), ref[3:])
                assert _same([p.nearest_points(origin, num, k, length)], ref[:1])
