"""Map polylines: selection of the nearest ones and resampling evenly by arc length.

:class:`MapPolylines` is built once per scenario (cheap: per-feature attributes, contiguous
coordinates); for one ego, :meth:`MapPolylines.nearest_pieces` gives the P nearest polyline
pieces, each resampled to K points, in the world frame. Everything is vectorised over points.

Rules:

- Lanes, road lines and road edges are open polylines. Crosswalks, speed bumps and driveways
  are polygons: with 3 or more points their ring is closed (the first point is appended) and
  resampled along the perimeter. A stop sign is its single position (K equal points, no
  direction). Features without points, and (corrupt data) features with a non-finite point
  or one beyond +-womd_curation.curation.MAX_ABS_COORDINATE (1e7 m), are skipped.
- A polyline longer than ``map_polyline_max_length_m`` (> 0) is split into
  ceil(length / max) pieces of equal arc length; every piece is a candidate polyline with the
  attributes of its feature. Real lanes are up to ~130 m long: 10 points over the whole lane
  would be 13 m apart; the default 20 m keeps them at most 2.2 m apart.
- Distance of a piece to the ego = the distance of its closest point, taken over the original
  vertices that fall in the piece and its resampled points (which include its end points).
  Pieces are ordered by that distance, ties by record order (feature, then piece along it).
- Resampling: K points at equal arc-length steps from the start to the end of the piece,
  linearly interpolated on the original segments (z too). Duplicated points (zero-length
  segments), single-point features and zero-length polylines give finite values. The
  direction of a point is that of the original segment it lies on; a zero-length segment
  takes that of the nearest non-degenerate segment of the same polyline, (0, 0) when there is
  none. A piece keeps its polyline's direction (first point to last).
- Ends (:meth:`MapPolylines.nearest_pieces_3d`): the point one resampling step before a
  piece's first point and one after its last, on its polyline (the neighbouring piece's
  second / second-to-last point), so that the piece's end vertices know their neighbouring
  segments. An open polyline has none before its first piece nor after its last; a closed
  one (first and last vertex within ``CLOSED_TOL_M``) wraps around.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from features.schema import MAP_CHANNELS, MAP_KIND_CHANNELS
from womd_curation.curation import MAX_ABS_COORDINATE
from womd_curation.scenario import (POLYGON_KINDS, FeatureKind, MapFeatures, SignalState,
                                    TrafficSignals)

KIND_BY_NAME = {
    "lane": FeatureKind.LANE, "road_line": FeatureKind.ROAD_LINE,
    "road_edge": FeatureKind.ROAD_EDGE, "stop_sign": FeatureKind.STOP_SIGN,
    "crosswalk": FeatureKind.CROSSWALK, "speed_bump": FeatureKind.SPEED_BUMP,
    "driveway": FeatureKind.DRIVEWAY,
}
# FeatureKind code -> position in MAP_KIND_CHANNELS (-1: no channel).
_KIND_SLOT = np.full(256, -1, np.int64)
for _slot, _kind in enumerate((FeatureKind.LANE, FeatureKind.ROAD_LINE, FeatureKind.ROAD_EDGE,
                               FeatureKind.STOP_SIGN, FeatureKind.CROSSWALK,
                               FeatureKind.SPEED_BUMP, FeatureKind.DRIVEWAY)):
    _KIND_SLOT[_kind] = _slot
SIGNAL_STOP = (SignalState.ARROW_STOP, SignalState.STOP, SignalState.FLASHING_STOP)
SIGNAL_CAUTION = (SignalState.ARROW_CAUTION, SignalState.CAUTION, SignalState.FLASHING_CAUTION)
SIGNAL_GO = (SignalState.ARROW_GO, SignalState.GO)
# Signal state code -> (stop, caution, go).
_SIGNAL_GROUPS = np.zeros((256, 3), np.float32)
for _col, _group in enumerate((SIGNAL_STOP, SIGNAL_CAUTION, SIGNAL_GO)):
    _SIGNAL_GROUPS[list(_group), _col] = 1.0

NUM_ATTRIBUTES = len(MAP_CHANNELS) - 4  # the channels after x, y, dir_cos, dir_sin
_EPS = 1e-9
CLOSED_TOL_M = 0.01
"""A polyline whose first and last vertex are this close (x, y) is closed (a cycle)."""


def signal_states_at(signals: TrafficSignals, step: int) -> tuple[np.ndarray, np.ndarray]:
    """Lane ids (sorted, unique) with a signal state at `step`, and that state (the last
    listed for the lane when one lane is listed twice)."""
    idx = signals.at_step(step)
    if idx.size == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int8)
    u, inv = np.unique(signals.lane[idx], return_inverse=True)
    last = np.full(u.shape, -1, np.int64)
    np.maximum.at(last, inv, np.arange(idx.size))
    return u, signals.state[idx][last]


def feature_attributes(mf: MapFeatures, signal_lanes: np.ndarray,
                       signal_state: np.ndarray) -> np.ndarray:
    """(F, NUM_ATTRIBUTES) float32 per-feature channels (MAP_CHANNELS[4:]) of all features."""
    f = mf.num_features
    out = np.zeros((f, NUM_ATTRIBUTES), np.float32)
    slot = _KIND_SLOT[mf.kind.astype(np.uint8)]
    has_slot = slot >= 0
    out[np.flatnonzero(has_slot), slot[has_slot]] = 1.0
    base = len(MAP_KIND_CHANNELS)
    out[:, base] = mf.type_code
    if signal_lanes.size and f:
        pos = np.clip(np.searchsorted(signal_lanes, mf.feature_id), 0, signal_lanes.size - 1)
        has = (signal_lanes[pos] == mf.feature_id) & (mf.kind == FeatureKind.LANE)
        state = np.where(has, signal_state[pos], 0).astype(np.uint8)
        out[:, base + 1] = has
        out[:, base + 2:base + 5] = _SIGNAL_GROUPS[state] * has[:, None]
        out[:, base + 5] = state
    return out


@dataclass(frozen=True, eq=False)
class _Flat:
    """Some features flattened, vertices feature after feature (polygons closed).

    x, y, z, src: (Q,) world coordinates and index into the map's points; feature_of: (Q,)
    position in the flattened feature list; first, last: (F,) first / last vertex of each;
    arc: (Q,) cumulative arc length, flat across features and constant across their
    boundaries (vertex q sits at arc[q]); ux, uy: (Q - 1,) unit direction of the segment
    q -> q + 1 (filled for degenerate segments, see the module docstring).
    """

    x: np.ndarray
    y: np.ndarray
    z: np.ndarray
    src: np.ndarray
    feature_of: np.ndarray
    first: np.ndarray
    last: np.ndarray
    arc: np.ndarray
    ux: np.ndarray
    uy: np.ndarray


def _flatten(kind: np.ndarray, offsets: np.ndarray, px: np.ndarray, py: np.ndarray,
             pz: np.ndarray, features: np.ndarray) -> _Flat:
    """Flatten `features` (indices into kind / offsets; points px, py, pz)."""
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
    good = seg_len > _EPS  # (False across boundaries)
    inv = 1.0 / np.where(good, seg_len, 1.0)
    ux, uy = dx * inv, dy * inv
    if not good[within].all():  # duplicated points or zero-length features: fill
        pos = np.arange(seg_len.size)
        fwd = np.maximum.accumulate(np.where(good, pos, -1))
        bwd = np.minimum.accumulate(np.where(good, pos, pos.size)[::-1])[::-1]
        seg_feat = feature_of[:-1]
        use_fwd = (fwd >= 0) & (fwd >= first[seg_feat])
        use_bwd = ~use_fwd & (bwd < last[seg_feat])
        take = np.where(use_fwd, fwd, np.where(use_bwd, bwd, 0))
        ok = use_fwd | use_bwd
        ux, uy = np.where(ok, ux[take], 0.0), np.where(ok, uy[take], 0.0)
    return _Flat(x, y, pz[src], src, feature_of, first, last, arc, ux, uy)


def _gather(point_offsets: np.ndarray, npts: np.ndarray, features: np.ndarray) -> np.ndarray:
    """Indices into the map's points of the points of `features`, feature after feature."""
    n = npts[features]
    offsets = np.concatenate([[0], np.cumsum(n)]).astype(np.int64)
    owner = np.repeat(np.arange(features.size), n)
    return point_offsets[features][owner] + np.arange(owner.size) - offsets[owner]


@dataclass(frozen=True, eq=False)
class _Pieces:
    """The candidate pieces of one nearest-pieces query (see MapPolylines.nearest_pieces).

    fl: the flattened features; sel: (F',) their indices in the MapPolylines; feat, j: (n,)
    each piece's position in `fl` and its index along its feature; count, length: (F',)
    pieces per feature and their arc length; order: the selected pieces, nearest first;
    qx, qy, seg: (n, K) resampled points and the flat segment each lies on.
    """

    fl: _Flat
    sel: np.ndarray
    feat: np.ndarray
    j: np.ndarray
    count: np.ndarray
    length: np.ndarray
    order: np.ndarray
    qx: np.ndarray
    qy: np.ndarray
    seg: np.ndarray


def _at(fl: _Flat, feat: np.ndarray, g: np.ndarray
        ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(x, y, z, segment) of the points at flat arc positions g (n, m) on features feat (n,)."""
    f_first, f_last = fl.first[feat][:, None], fl.last[feat][:, None]
    seg = np.searchsorted(fl.arc, g, side="right") - 1
    seg = np.clip(seg, f_first, np.maximum(f_first, f_last - 1))
    nxt = np.minimum(seg + 1, f_last)
    span = fl.arc[nxt] - fl.arc[seg]
    frac = np.clip((g - fl.arc[seg]) / np.where(span > _EPS, span, np.inf), 0.0, 1.0)
    return (fl.x[seg] + frac * (fl.x[nxt] - fl.x[seg]), fl.y[seg] + frac * (fl.y[nxt] - fl.y[seg]),
            fl.z[seg] + frac * (fl.z[nxt] - fl.z[seg]), seg)


@dataclass(frozen=True, eq=False)
class MapPolylines:
    """The selectable map features of one scenario (of a configured kind, with points, all
    finite), with their points copied out contiguously, ready for nearest-polyline queries.

    Attributes:
        features: (F,) int64 indices into the scenario's map features.
        kind: (F,) int8 FeatureKind codes.
        offsets: (F + 1,) int64: feature i's points are px/py[offsets[i]:offsets[i + 1]].
        px, py: (Q,) float64 point coordinates.
        attributes: (F, NUM_ATTRIBUTES) float32 per-feature channels (MAP_CHANNELS[4:]),
            with the signal states of the current step.
        pz: (Q,) float64 point heights (a non-finite z reads 0).
    """

    features: np.ndarray
    kind: np.ndarray
    offsets: np.ndarray
    px: np.ndarray
    py: np.ndarray
    attributes: np.ndarray
    pz: np.ndarray

    @classmethod
    def build(cls, mf: MapFeatures, signals: TrafficSignals, current_step: int,
              kinds: tuple[str, ...]) -> MapPolylines:
        codes = np.asarray([KIND_BY_NAME[k] for k in kinds], np.int8)
        npts = mf.num_points()
        features = np.flatnonzero(np.isin(mf.kind, codes) & (npts > 0)).astype(np.int64)
        src = _gather(mf.point_offsets, npts, features)
        px, py = mf.points[src, 0].astype(np.float64), mf.points[src, 1].astype(np.float64)
        # Corrupt points (NaN, inf, or finite but beyond any real coordinate) make their
        # feature unselectable: they would become inf in the float32 store, and a 1e9 m
        # segment would be cut into ~1e8 pieces. Only the selectable kinds' points are looked at.
        ok = (np.abs(px) <= MAX_ABS_COORDINATE) & (np.abs(py) <= MAX_ABS_COORDINATE)
        if not ok.all():  # False for NaN
            n = npts[features]
            bad = np.concatenate([[0], np.cumsum(~ok)])
            ends = np.concatenate([[0], np.cumsum(n)])
            keep = bad[ends[1:]] == bad[ends[:-1]]
            features = features[keep]
            src = _gather(mf.point_offsets, npts, features)
            px, py = mf.points[src, 0].astype(np.float64), mf.points[src, 1].astype(np.float64)
        pz = mf.points[src, 2].astype(np.float64)
        pz = np.where(np.abs(pz) <= MAX_ABS_COORDINATE, pz, 0.0)
        offsets = np.concatenate([[0], np.cumsum(npts[features])]).astype(np.int64)
        lanes, states = signal_states_at(signals, current_step)
        attributes = feature_attributes(mf, lanes, states)[features]
        return cls(features, mf.kind[features], offsets, px, py, attributes, pz)

    @property
    def num_features(self) -> int:
        return int(self.features.size)

    def _pieces(self, origin: np.ndarray, num: int, k: int, max_length_m: float) -> _Pieces:
        """The `num` (or fewer) pieces nearest to origin (2,); num >= 1, some feature."""
        ox, oy = float(origin[0]), float(origin[1])
        ex, ey = self.px - ox, self.py - oy
        d2_point = ex * ex + ey * ey  # squared distances rank like distances
        d2_feature = np.minimum.reduceat(d2_point, self.offsets[:-1])  # features have points
        sel = np.arange(self.num_features)
        # A piece is never nearer than its feature and every feature has a piece at its own
        # distance, so the nearest `num` pieces belong to features no farther than the
        # num-th nearest feature.
        if sel.size > num:
            d2_sel = d2_feature[sel]
            sel = sel[d2_sel <= np.partition(d2_sel, num - 1)[num - 1]]
        fl = _flatten(self.kind, self.offsets, self.px, self.py, self.pz, sel)

        length = fl.arc[fl.last] - fl.arc[fl.first]
        if max_length_m > 0:
            n_pieces = np.maximum(1, np.ceil(length / max_length_m - 1e-9)).astype(np.int64)
        else:
            n_pieces = np.ones(sel.size, np.int64)
        piece_len = length / n_pieces
        piece_feat = np.repeat(np.arange(sel.size), n_pieces)
        piece_first = np.concatenate([[0], np.cumsum(n_pieces)[:-1]])
        piece_j = np.arange(piece_feat.size) - piece_first[piece_feat]

        t = np.linspace(0.0, 1.0, k)
        g = (fl.arc[fl.first[piece_feat]][:, None]
             + (piece_j[:, None] + t[None, :]) * piece_len[piece_feat][:, None])
        qx, qy, _, seg = _at(fl, piece_feat, g)

        # Piece distance: its resampled points and the original vertices inside it.
        d2_piece = ((qx - ox) ** 2 + (qy - oy) ** 2).min(axis=1)
        pl = piece_len[fl.feature_of]
        s_local = fl.arc - fl.arc[fl.first][fl.feature_of]
        j = np.floor(s_local / np.where(pl > _EPS, pl, np.inf)).astype(np.int64)
        vpiece = piece_first[fl.feature_of] + np.minimum(j, n_pieces[fl.feature_of] - 1)
        vstart = np.flatnonzero(np.concatenate([[True], vpiece[1:] != vpiece[:-1]]))
        hit = vpiece[vstart]  # sorted, unique
        d2_piece[hit] = np.minimum(d2_piece[hit],
                                   np.minimum.reduceat(d2_point[fl.src], vstart))
        order = np.argsort(d2_piece, kind="stable")[:num]
        return _Pieces(fl, sel, piece_feat, piece_j, n_pieces, piece_len, order, qx, qy, seg)

    def nearest_pieces(self, origin: np.ndarray, num: int, points_per_piece: int,
                       max_length_m: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The `num` (or fewer) pieces nearest to `origin` (2,), resampled.

        Returns:
            points: (n, K, 2) float64 world positions.
            directions: (n, K, 2) float64 unit tangents (0 for a zero-length feature).
            attributes: (n, NUM_ATTRIBUTES) float32.
        """
        k = points_per_piece
        if num <= 0 or self.num_features == 0:
            return (np.zeros((0, k, 2)), np.zeros((0, k, 2)),
                    np.zeros((0, NUM_ATTRIBUTES), np.float32))
        pc = self._pieces(origin, num, k, max_length_m)
        fl, order = pc.fl, pc.order
        if fl.ux.size:
            sidx = np.minimum(pc.seg, fl.ux.size - 1)
            has_len = (fl.last > fl.first)[pc.feat][:, None]
            dx, dy = np.where(has_len, fl.ux[sidx], 0.0), np.where(has_len, fl.uy[sidx], 0.0)
        else:
            dx, dy = np.zeros_like(pc.qx), np.zeros_like(pc.qy)
        points = np.stack([pc.qx[order], pc.qy[order]], axis=-1)
        directions = np.stack([dx[order], dy[order]], axis=-1)
        return points, directions, self.attributes[pc.sel[pc.feat[order]]]

    def nearest_pieces_3d(self, origin: np.ndarray, num: int, points_per_piece: int,
                          max_length_m: float
                          ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The pieces of :meth:`nearest_pieces` with heights and ends (module docstring).

        Returns:
            points: (n, K, 3) float64 world x, y, z.
            ends: (n, 2, 3) float64 the point before the first and after the last (x, y, z;
                zeros where there is none).
            ends_valid: (n, 2) bool.
        """
        k = points_per_piece
        if num <= 0 or self.num_features == 0:
            return np.zeros((0, k, 3)), np.zeros((0, 2, 3)), np.zeros((0, 2), bool)
        pc = self._pieces(origin, num, k, max_length_m)
        fl, o = pc.fl, pc.order
        feat, j = pc.feat[o], pc.j[o]
        first, last = fl.first[feat], fl.last[feat]
        start = fl.arc[first]
        total = fl.arc[last] - start
        step = pc.length[feat] / (k - 1)
        closed = (np.hypot(fl.x[last] - fl.x[first], fl.y[last] - fl.y[first]) <= CLOSED_TOL_M) \
            & (last > first)
        piece = pc.length[feat][:, None]
        qx, qy, qz, _ = _at(fl, feat, start[:, None]
                            + (j[:, None] + np.linspace(0.0, 1.0, k)[None]) * piece)
        before = np.where(j > 0, j * pc.length[feat] - step, total - step)
        after = np.where(j < pc.count[feat] - 1, (j + 1) * pc.length[feat] + step, step)
        ex, ey, ez, _ = _at(fl, feat, start[:, None] + np.stack([before, after], -1))
        valid = np.stack([(j > 0) | closed, (j < pc.count[feat] - 1) | closed], -1) \
            & (step > _EPS)[:, None]
        ends = np.where(valid[..., None], np.stack([ex, ey, ez], -1), 0.0)
        return np.stack([qx, qy, qz], -1), ends, valid
