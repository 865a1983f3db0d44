"""The agents' ``is_parked`` flag.

Causal rule (``parked_rule = "causal"``, the default): uses only steps 0..current.

    is_parked = is a vehicle
                AND valid at the current step
                AND stationary: speed = |(velocity_x, velocity_y)| < parked_speed_mps at every
                    valid step 0..current (a non-finite speed counts as moving)
                AND NOT on a lane: no lane-centerline segment lies within
                    parked_lane_offset_m (default 1.5 m) of the vehicle's centre at the
                    current step with a direction within parked_misalign_rad (default 30 deg)
                    of the vehicle's heading at the current step.

Lanes are the map's lane centerlines of every lane type except bike lanes (whatever
``map_feature_types`` selects for the map channels); the point-to-segment distance is exact
for any segment length and the lane direction is that of the segment (lanes are found first
by their bounding boxes, so the cost stays small on big maps). Overlapping lanes
(intersections) are handled by asking for *any* close, aligned segment, not the nearest one.
A scene without lanes makes every stationary vehicle parked.

What it separates, and what it cannot (1.1 s of history is all it may see):

- a car at the curb or in a parking lane/lot (typically 2.5-4 m from the nearest travel-lane
  centerline, or across it): parked;
- a car waiting at a red light, queued in traffic or stopped to turn, on its lane: not
  parked;
- a car double-parked *on* a travel lane is not parked by this rule (it looks like a car in a
  queue), and a car waiting in a driveway or a lot exit to pull out is parked (it looks like a
  parked car); a car stopped at an angle on its lane (> 30 deg) is parked.

Pedestrians, cyclists and other tracks are never parked (the flag is about vehicles).

Reference rule (``parked_rule = "full_track"``): a vehicle is parked when its speed is below
parked_speed_mps at every valid step of the whole track, 0..90, future included. It leaks the
future into the context features (a parked car that pulls out in the next 8 s is not parked,
a car that waits at a light for the whole 9.1 s is) and is kept only to reproduce the
reference implementation's numbers; the vehicle-only restriction applies to it as well.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from features.config import FeatureConfig
from womd_curation.scenario import FeatureKind, MapFeatures, ObjectType, Tracks

BIKE_LANE = 3  # LaneCenter.LaneType.TYPE_BIKE_LANE


@dataclass(frozen=True, eq=False)
class LaneSegments:
    """Lane centerlines of one scenario (bike lanes and lanes of < 2 points excluded), as
    segments grouped by lane, with each lane's bounding box for a coarse search.

    Attributes:
        x, y: (Q,) float64 lane vertices, lane after lane; segment i runs from vertex i to
            i + 1 (only i in [seg_start[l], seg_start[l] + seg_count[l]) are lane segments).
        seg_start, seg_count: (L,) int64 first segment and number of segments per lane.
        xmin, xmax, ymin, ymax: (L,) float64 bounding box of each lane.

    A segment's direction and length (:meth:`segments`) are computed for the segments a
    query reaches only: most of a map's lanes are far from every stationary vehicle.
    """

    x: np.ndarray
    y: np.ndarray
    seg_start: np.ndarray
    seg_count: np.ndarray
    xmin: np.ndarray
    xmax: np.ndarray
    ymin: np.ndarray
    ymax: np.ndarray

    @classmethod
    def from_map(cls, mf: MapFeatures) -> LaneSegments:
        n_all = np.diff(mf.point_offsets)
        lanes = np.flatnonzero((mf.kind == FeatureKind.LANE) & (mf.type_code != BIKE_LANE)
                               & (n_all >= 2))
        n = n_all[lanes]
        first = np.concatenate([[0], np.cumsum(n)[:-1]]).astype(np.int64)
        owner = np.repeat(np.arange(lanes.size), n)
        src = mf.point_offsets[lanes][owner] + np.arange(owner.size) - first[owner]
        x = mf.points[src, 0].astype(np.float64)
        y = mf.points[src, 1].astype(np.float64)
        if x.size:
            box = [np.minimum.reduceat(x, first), np.maximum.reduceat(x, first),
                   np.minimum.reduceat(y, first), np.maximum.reduceat(y, first)]
        else:
            box = [np.zeros(0)] * 4
        return cls(x, y, first, (n - 1).astype(np.int64), *box)

    @property
    def num_lanes(self) -> int:
        return int(self.seg_start.size)

    def segments(self, gi: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(ux, uy, length) (n,) float64 of segments gi (n,): unit direction and length, 0
        for a degenerate segment (never "aligned"). Elementwise, so a segment's values do not
        depend on which others are asked for."""
        dx, dy = self.x[gi + 1] - self.x[gi], self.y[gi + 1] - self.y[gi]
        length = np.hypot(dx, dy)
        good = np.isfinite(length) & (length > 1e-9)
        inv = np.where(good, 1.0 / np.where(good, length, 1.0), 0.0)
        return dx * inv, dy * inv, np.where(good, length, 0.0)

    def on_lane(self, xy: np.ndarray, heading: np.ndarray, max_offset_m: float,
                max_misalign_rad: float) -> np.ndarray:
        """(n,) bool: a lane segment lies within max_offset_m of xy[i] (n, 2) with a
        direction within max_misalign_rad of heading[i] (n,)."""
        out = np.zeros(xy.shape[0], bool)
        if xy.shape[0] == 0 or self.num_lanes == 0:
            return out
        px, py = xy[:, 0:1], xy[:, 1:2]
        r = max_offset_m
        near = ((px >= self.xmin - r) & (px <= self.xmax + r)
                & (py >= self.ymin - r) & (py <= self.ymax + r))  # (n, L) lane boxes
        ci, li = np.nonzero(near)
        cnt = self.seg_count[li]
        pair = np.repeat(np.arange(ci.size), cnt)
        gi = self.seg_start[li][pair] + np.arange(pair.size) - np.repeat(np.cumsum(cnt) - cnt, cnt)
        ci = ci[pair]
        wx, wy = xy[ci, 0] - self.x[gi], xy[ci, 1] - self.y[gi]
        ux, uy, length = self.segments(gi)
        t = np.clip(wx * ux + wy * uy, 0.0, length)
        close = np.hypot(wx - t * ux, wy - t * uy) <= max_offset_m
        # |angle(heading, segment)| <= max  <=>  cos of it >= cos(max); degenerate: never
        aligned = ((np.cos(heading[ci]) * ux + np.sin(heading[ci]) * uy
                    >= np.cos(max_misalign_rad) - 1e-12) & (length > 0))
        out[ci[close & aligned]] = True
        return out


def stationary(tracks: Tracks, track_indices: np.ndarray, steps: slice,
               speed_mps: float) -> np.ndarray:
    """(n,) bool: valid at some step of `steps` and speed < speed_mps at every valid one."""
    idx = np.asarray(track_indices, np.int64)
    valid = tracks.valid[idx, steps]
    speed = np.hypot(tracks.velocity_x[idx, steps].astype(np.float64),
                     tracks.velocity_y[idx, steps].astype(np.float64))
    return valid.any(axis=1) & ~(valid & ~(speed < speed_mps)).any(axis=1)


def parked_flags(tracks: Tracks, track_indices: np.ndarray, current_step: int,
                 config: FeatureConfig,
                 lanes: LaneSegments | Callable[[], LaneSegments] | None = None,
                 map_features: MapFeatures | None = None) -> np.ndarray:
    """(n,) bool is_parked of the given tracks under ``config.parked_rule``.

    The causal rule needs the lane segments: pass `lanes` (reusable across egos of one
    scenario; or a function giving them, called only when some track is a stationary
    candidate) or `map_features` to build them.
    """
    idx = np.asarray(track_indices, np.int64)
    if idx.size == 0:
        return np.zeros(0, bool)
    vehicle = tracks.object_type[idx] == ObjectType.VEHICLE
    if config.parked_rule == "full_track":
        return vehicle & stationary(tracks, idx, slice(None), config.parked_speed_mps)
    current = tracks.valid[idx, current_step]
    cand = vehicle & current & stationary(tracks, idx, slice(0, current_step + 1),
                                          config.parked_speed_mps)
    out = np.zeros(idx.size, bool)
    if not cand.any():
        return out
    if callable(lanes):
        lanes = lanes()
    if lanes is None:
        if map_features is None:
            raise ValueError("parked_flags: the causal rule needs lanes or map_features")
        lanes = LaneSegments.from_map(map_features)
    ci = idx[cand]
    xy = np.stack([tracks.x[ci, current_step], tracks.y[ci, current_step]], axis=1)
    heading = tracks.heading[ci, current_step].astype(np.float64)  # cos/sin: no wrap needed
    out[cand] = ~lanes.on_lane(xy.astype(np.float64), heading, config.parked_lane_offset_m,
                               config.parked_misalign_rad)
    return out
