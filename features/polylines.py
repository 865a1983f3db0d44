"""Map polylines: selection of the nearest ones and resampling evenly by arc length.

:class:`MapPolylines` is built once per scenario (cheap: per-feature attributes, contiguous
coordinates); for one ego, :meth:`MapPolylines.nearest_pieces` gives the P nearest polyline
pieces, each resampled to K points, in the world frame.

Work shared between queries (the same values as computing it per query): a MapPolylines
keeps the flattening of all its features (:mod:`features.flatten`) once a query needs it,
and its subsets (:meth:`MapPolylines.subset`) use their root's; a query that selects every
feature (as the evaluation-only lanes and road edges do: they ask for more pieces than most
scenarios have features) lays the pieces out once and then only ranks them. The loops are
compiled (:mod:`features._pieces_jit`), bit for bit the numpy expressions they replace.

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

from dataclasses import dataclass, field

import numpy as np

from features.flatten import EPS, Flat, FlatBase, flatten, flatten_from
from features.schema import MAP_CHANNELS, MAP_KIND_CHANNELS
from womd_curation.curation import MAX_ABS_COORDINATE
from womd_curation.scenario import FeatureKind, MapFeatures, SignalState, TrafficSignals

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
CLOSED_TOL_M = 0.01
"""A polyline whose first and last vertex are this close (x, y) is closed (a cycle)."""


def _f64(a: np.ndarray) -> np.ndarray:
    """`a` (a fresh array, from fancy indexing) as float64, without a second copy."""
    return a.astype(np.float64, copy=False)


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


def _gather(point_offsets: np.ndarray, npts: np.ndarray, features: np.ndarray) -> np.ndarray:
    """Indices into the map's points of the points of `features`, feature after feature."""
    n = npts[features]
    offsets = np.concatenate([[0], np.cumsum(n)]).astype(np.int64)
    owner = np.repeat(np.arange(features.size), n)
    return point_offsets[features][owner] + np.arange(owner.size) - offsets[owner]


@dataclass(frozen=True, eq=False)
class _Layout:
    """The candidate pieces of some features (see MapPolylines.nearest_pieces), all that a
    query computes before it ranks them by distance.

    fl: the flattened features; sel: (F',) their indices in the MapPolylines; feat, j: (n,)
    each piece's position in `fl` and its index along its feature; count, length: (F',)
    pieces per feature and their arc length; qx, qy, qz, seg: (n, K) resampled points and
    the flat segment each lies on; vstart, hit: the flat vertices in runs by the piece they
    fall in (first vertex of each run, its piece; sorted, unique).
    """

    fl: Flat
    sel: np.ndarray
    feat: np.ndarray
    j: np.ndarray
    count: np.ndarray
    length: np.ndarray
    qx: np.ndarray
    qy: np.ndarray
    qz: np.ndarray
    seg: np.ndarray
    vstart: np.ndarray
    hit: np.ndarray

    def directions(self) -> tuple[np.ndarray, np.ndarray]:
        """(n, K) unit tangents (x, y) of the resampled points (kept after the first call)."""
        if "_dirs" not in self.__dict__:
            fl = self.fl
            if fl.ux.size:
                sidx = np.minimum(self.seg, fl.ux.size - 1)
                has_len = (fl.last > fl.first)[self.feat][:, None]
                dirs = (np.where(has_len, fl.ux[sidx], 0.0),
                        np.where(has_len, fl.uy[sidx], 0.0))
            else:
                dirs = (np.zeros_like(self.qx), np.zeros_like(self.qy))
            self.__dict__["_dirs"] = dirs
        return self.__dict__["_dirs"]

    def pieces_3d(self, o: np.ndarray | None
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(points (n, K, 3), ends (n, 2, 3), ends valid (n, 2)) of the pieces `o` (in that
        order; None: all of them, kept after the first call), see nearest_pieces_3d."""
        if o is None:
            if "_3d" not in self.__dict__:
                self.__dict__["_3d"] = self._pieces_3d(np.arange(self.feat.size))
            return self.__dict__["_3d"]
        return self._pieces_3d(o)

    def _pieces_3d(self, o: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        fl = self.fl
        k = self.qx.shape[1]
        feat, j = self.feat[o], self.j[o]
        first, last = fl.first[feat], fl.last[feat]
        start = fl.arc[first]
        total = fl.arc[last] - start
        step = self.length[feat] / (k - 1)
        closed = (np.hypot(fl.x[last] - fl.x[first], fl.y[last] - fl.y[first]) <= CLOSED_TOL_M) \
            & (last > first)
        qx, qy, qz = self.qx[o], self.qy[o], self.qz[o]
        before = np.where(j > 0, j * self.length[feat] - step, total - step)
        after = np.where(j < self.count[feat] - 1, (j + 1) * self.length[feat] + step, step)
        ex, ey, ez, _ = _at(fl, feat, start[:, None] + np.stack([before, after], -1))
        valid = np.stack([(j > 0) | closed, (j < self.count[feat] - 1) | closed], -1) \
            & (step > EPS)[:, None]
        ends = np.where(valid[..., None], np.stack([ex, ey, ez], -1), 0.0)
        return np.stack([qx, qy, qz], -1), ends, valid


def _at(fl: Flat, feat: np.ndarray, g: np.ndarray
        ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(x, y, z, segment) of the points at flat arc positions g (n, m) on features feat (n,):
    the segment holding g (np.searchsorted(arc, g, "right") - 1, kept inside the feature)
    and the point interpolated on it (the fraction along it clipped to [0, 1])."""
    from features import _pieces_jit

    return _pieces_jit.at(fl.arc, fl.x, fl.y, fl.z, fl.first, fl.last,
                          np.ascontiguousarray(feat, np.int64),
                          np.ascontiguousarray(g, np.float64))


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
        parent: (a MapPolylines, (F,) indices of these features in it) when these are some
            of its features with the same points (:meth:`subset`): queries then reuse its
            flattening (same values); None for a built one.
        kinds: the kinds it was built for (names of KIND_BY_NAME; () for a subset).
    """

    features: np.ndarray
    kind: np.ndarray
    offsets: np.ndarray
    px: np.ndarray
    py: np.ndarray
    attributes: np.ndarray
    pz: np.ndarray
    parent: tuple[MapPolylines, np.ndarray] | None = field(default=None, repr=False)
    kinds: tuple[str, ...] = ()

    @classmethod
    def build(cls, mf: MapFeatures, signals: TrafficSignals, current_step: int,
              kinds: tuple[str, ...]) -> MapPolylines:
        wanted = np.zeros(256, bool)  # FeatureKind code -> one of `kinds`
        wanted[[KIND_BY_NAME[k] for k in kinds]] = True
        npts = mf.num_points()
        features = np.flatnonzero(wanted[mf.kind.astype(np.uint8)] & (npts > 0)).astype(np.int64)
        src = _gather(mf.point_offsets, npts, features)
        px, py = _f64(mf.points[src, 0]), _f64(mf.points[src, 1])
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
            px, py = _f64(mf.points[src, 0]), _f64(mf.points[src, 1])
        pz = _f64(mf.points[src, 2])
        pz = np.where(np.abs(pz) <= MAX_ABS_COORDINATE, pz, 0.0)
        offsets = np.concatenate([[0], np.cumsum(npts[features])]).astype(np.int64)
        lanes, states = signal_states_at(signals, current_step)
        attributes = feature_attributes(mf, lanes, states)[features]
        return cls(features, mf.kind[features], offsets, px, py, attributes, pz,
                   kinds=tuple(kinds))

    @property
    def num_features(self) -> int:
        return int(self.features.size)

    def subset(self, keep: np.ndarray) -> MapPolylines:
        """The features where `keep` (F,) is true (same points, attributes), linked to
        their root MapPolylines (`parent`) so that they share its flattening. The features
        of some kinds are those that :meth:`build` gives for these kinds: whether a
        feature is selectable depends on its own points only."""
        idx = np.flatnonzero(keep)
        starts, ends = self.offsets[idx], self.offsets[idx + 1]
        offsets = np.concatenate([[0], np.cumsum(ends - starts)]).astype(np.int64)
        src = np.repeat(starts - offsets[:-1], ends - starts) + np.arange(offsets[-1])
        root, ridx = self.parent if self.parent is not None else (self, None)
        return MapPolylines(self.features[idx], self.kind[idx], offsets, self.px[src],
                            self.py[src], self.attributes[idx], self.pz[src],
                            (root, idx if ridx is None else ridx[idx]))

    def _base(self) -> FlatBase:
        """The flattening of all features (of the root, for a subset), built on first use."""
        if self.parent is not None:
            return self.parent[0]._base()
        if "_base_flat" not in self.__dict__:
            self.__dict__["_base_flat"] = FlatBase.of(flatten(
                self.kind, self.offsets, self.px, self.py, self.pz,
                np.arange(self.num_features)))
        return self.__dict__["_base_flat"]

    def _flat(self, sel: np.ndarray, whole: bool = False) -> Flat:
        """`flatten` of the features `sel`: from the (root's) flattening of all features
        when there is one, or `whole` (sel is all features: it is then built, and kept)."""
        if self.parent is not None:
            return flatten_from(self._base(), self.parent[1][sel])
        if whole:
            return self._base().fl
        if "_base_flat" in self.__dict__:
            return flatten_from(self.__dict__["_base_flat"], sel)
        return flatten(self.kind, self.offsets, self.px, self.py, self.pz, sel)

    def _select(self, ox: float, oy: float, num: int) -> np.ndarray | None:
        """The features that can hold the `num` pieces nearest to (ox, oy): None when that
        is all of them."""
        # A piece is never nearer than its feature and every feature has a piece at its own
        # distance, so the nearest `num` pieces belong to features no farther than the
        # num-th nearest feature.
        if self.num_features <= num:
            return None
        from features import _pieces_jit

        sel = _pieces_jit.select(self.px, self.py, self.offsets, ox, oy, num)
        return None if sel.size == self.num_features else sel

    def _layout(self, sel: np.ndarray, k: int, max_length_m: float, whole: bool = False
                ) -> _Layout:
        """The pieces of the features `sel` (`whole`: all of them), resampled (independent
        of the query point)."""
        fl = self._flat(sel, whole)
        from features import _pieces_jit

        (piece_feat, piece_j, n_pieces, piece_len, qx, qy, qz, seg, vstart,
         hit) = _pieces_jit.layout(fl.arc, fl.x, fl.y, fl.z, fl.first, fl.last, fl.feature_of,
                                   np.linspace(0.0, 1.0, k), float(max_length_m))
        return _Layout(fl, sel, piece_feat, piece_j, n_pieces, piece_len, qx, qy, qz, seg,
                       vstart, hit)

    def _all_layout(self, k: int, max_length_m: float) -> _Layout:
        """`_layout` of every feature, built once per (k, max_length_m) and kept: a query
        that selects all features (few features, or many pieces asked for, as the
        evaluation-only lanes and road edges are) then only ranks the pieces."""
        cache = self.__dict__.setdefault("_all_layouts", {})
        key = (int(k), float(max_length_m))
        if key not in cache:
            cache[key] = self._layout(np.arange(self.num_features), k, max_length_m, True)
        return cache[key]

    def _pieces(self, origin: np.ndarray, num: int, k: int, max_length_m: float
                ) -> tuple[_Layout, np.ndarray]:
        """(the candidate pieces, the `num` (or fewer) of them nearest to origin (2,), nearest
        first); num >= 1, some feature."""
        ox, oy = float(origin[0]), float(origin[1])
        sel = self._select(ox, oy, num)
        lay = self._all_layout(k, max_length_m) if sel is None else \
            self._layout(sel, k, max_length_m)
        # Piece distance: its resampled points and the original vertices inside it.
        from features import _pieces_jit

        return lay, _pieces_jit.rank(lay.qx, lay.qy, lay.fl.x, lay.fl.y, lay.vstart, lay.hit,
                                     ox, oy, num)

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
        lay, order = self._pieces(origin, num, k, max_length_m)
        dx, dy = lay.directions()
        points = np.stack([lay.qx[order], lay.qy[order]], axis=-1)
        directions = np.stack([dx[order], dy[order]], axis=-1)
        return points, directions, self.attributes[lay.sel[lay.feat[order]]]

    def nearest_points(self, origin: np.ndarray, num: int, points_per_piece: int,
                       max_length_m: float) -> np.ndarray:
        """The points (n, K, 2) of :meth:`nearest_pieces` only."""
        if num <= 0 or self.num_features == 0:
            return np.zeros((0, points_per_piece, 2))
        lay, order = self._pieces(origin, num, points_per_piece, max_length_m)
        return np.stack([lay.qx[order], lay.qy[order]], axis=-1)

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
        lay, order = self._pieces(origin, num, k, max_length_m)
        if lay.sel.size == self.num_features:  # the kept layout: its 3-d pieces are kept too
            pts, ends, valid = lay.pieces_3d(None)
            return pts[order], ends[order], valid[order]
        return lay.pieces_3d(order)
