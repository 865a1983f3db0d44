"""Map features flattened for the nearest-pieces queries of :mod:`features.polylines`:
their vertices one after the other (polygons closed), with arc lengths and segment
directions (degenerate segments filled; see that module's docstring).

:func:`flatten` flattens some features from their points; :func:`flatten_from` takes the
same values out of the flattening of all of them (:class:`FlatBase`), which a scenario builds
once and its queries share. The loops are compiled (:mod:`features._pieces_jit`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from womd_curation.scenario import POLYGON_KINDS

EPS = 1e-9
IS_POLYGON = np.zeros(256, bool)  # FeatureKind code -> a polygon kind
IS_POLYGON[list(POLYGON_KINDS)] = True


@dataclass(frozen=True, eq=False)
class Flat:
    """Some features flattened, vertices feature after feature (polygons closed).

    x, y, z, src: (Q,) world coordinates and index into the map's points; feature_of: (Q,)
    position in the flattened feature list; first, last: (F,) first / last vertex of each;
    arc: (Q,) cumulative arc length, flat across features and constant across their
    boundaries (vertex q sits at arc[q]); ux, uy: (Q - 1,) unit direction of the segment
    q -> q + 1 (filled for degenerate segments, see the module docstring); seg_len: (Q - 1,)
    its length (0 across boundaries).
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
    seg_len: np.ndarray


def flatten(kind: np.ndarray, offsets: np.ndarray, px: np.ndarray, py: np.ndarray,
             pz: np.ndarray, features: np.ndarray) -> Flat:
    """Flatten `features` (indices into kind / offsets; points px, py, pz)."""
    from features import _pieces_jit

    features = np.ascontiguousarray(features, np.int64)
    closed = IS_POLYGON[kind[features].astype(np.uint8)] & (np.diff(offsets)[features] >= 3)
    x, y, z, src, feature_of, first, last, dx, dy = _pieces_jit.flatten_vertices(
        offsets, px, py, pz, features, closed)
    seg_len = np.hypot(dx, dy)  # numpy's hypot (the compiled loops do the rest)
    arc, ux, uy = _pieces_jit.flatten_segments(feature_of, first, last, dx, dy, seg_len, EPS)
    return Flat(x, y, z, src, feature_of, first, last, arc, ux, uy, seg_len)


@dataclass(frozen=True, eq=False)
class FlatBase:
    """The flattening of all features of a MapPolylines, with its per-segment arrays padded
    to one entry per vertex (0 after the last), for :func:`flatten_from`."""

    fl: Flat
    seg_len: np.ndarray
    ux: np.ndarray
    uy: np.ndarray

    @classmethod
    def of(cls, fl: Flat) -> FlatBase:
        def pad(a: np.ndarray) -> np.ndarray:
            return np.concatenate([a, np.zeros(1, a.dtype)])
        return cls(fl, pad(fl.seg_len), pad(fl.ux), pad(fl.uy))


def flatten_from(base: FlatBase, features: np.ndarray) -> Flat:
    """`flatten` of `features` (indices into the features `base` flattens), from `base`:
    the same values, without computing them again. A vertex's coordinates and source, and an
    in-feature segment's length and (filled) direction, depend on their own feature only;
    the arc lengths are summed again over the selected features (the same sums, in the same
    order). Where a selected feature ends, the segment to the next one is a boundary: length
    0 here as there; its direction (never read: a point lies on an in-feature segment, or its
    feature has a single vertex and no direction) is the base's."""
    from features import _pieces_jit

    b = base.fl
    return Flat(*_pieces_jit.flatten_from(b.x, b.y, b.z, b.src, b.first, b.last,
                                          base.seg_len, base.ux, base.uy,
                                          np.ascontiguousarray(features, np.int64)))
