"""The decoded, in-memory form of a WOMD Scenario: typed records of numpy arrays.

Shapes use T = number of tracks, S = number of steps (91 in WOMD), F = number of map
features, P = total number of map points, L = total number of traffic-signal lane states.
Ragged data (map points, lane connectivity, lane states) is stored flat with offsets, so a
whole scenario is a handful of contiguous arrays.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

import numpy as np


class ObjectType(IntEnum):
    """Track.ObjectType."""

    UNSET = 0
    VEHICLE = 1
    PEDESTRIAN = 2
    CYCLIST = 3
    OTHER = 4


class FeatureKind(IntEnum):
    """Which member of MapFeature.feature_data is set (0 when none is)."""

    UNSET = 0
    LANE = 1
    ROAD_LINE = 2
    ROAD_EDGE = 3
    STOP_SIGN = 4
    CROSSWALK = 5
    SPEED_BUMP = 6
    DRIVEWAY = 7


POLYGON_KINDS = (FeatureKind.CROSSWALK, FeatureKind.SPEED_BUMP, FeatureKind.DRIVEWAY)


class SignalState(IntEnum):
    """TrafficSignalLaneState.State."""

    UNKNOWN = 0
    ARROW_STOP = 1
    ARROW_CAUTION = 2
    ARROW_GO = 3
    STOP = 4
    CAUTION = 5
    GO = 6
    FLASHING_STOP = 7
    FLASHING_CAUTION = 8


@dataclass(frozen=True, eq=False)
class Tracks:
    """Per-track state over time, as in Track / ObjectState.

    Attributes:
        object_id: (T,) int32 track ids.
        object_type: (T,) int8, ObjectType codes.
        x, y, z: (T, S) float64 box centre in metres (world frame).
        length, width, height: (T, S) float32 box size in metres.
        heading: (T, S) float32 yaw in radians, as stored (NOT wrapped: real data holds
            values outside [-pi, pi); see `wrapped_heading`).
        velocity_x, velocity_y: (T, S) float32 in m/s.
        valid: (T, S) bool.
        num_states: (T,) int32 states the track carries; S is the largest of these and the
            number of timestamps, shorter tracks are padded with invalid states.
    Fields absent from a state (invalid states usually carry only center_z and valid)
    decode to the protobuf defaults, 0 / False.
    """

    object_id: np.ndarray
    object_type: np.ndarray
    x: np.ndarray
    y: np.ndarray
    z: np.ndarray
    length: np.ndarray
    width: np.ndarray
    height: np.ndarray
    heading: np.ndarray
    velocity_x: np.ndarray
    velocity_y: np.ndarray
    valid: np.ndarray
    num_states: np.ndarray

    @property
    def num_tracks(self) -> int:
        return int(self.object_id.shape[0])

    @property
    def num_steps(self) -> int:
        return int(self.valid.shape[1]) if self.valid.ndim == 2 else 0

    def wrapped_heading(self) -> np.ndarray:
        """(T, S) float64 heading wrapped to [-pi, pi)."""
        h = self.heading.astype(np.float64)
        with np.errstate(invalid="ignore"):  # NaN / inf in corrupt data stay NaN, silently
            return (h + np.pi) % (2.0 * np.pi) - np.pi

    def positions(self) -> np.ndarray:
        """(T, S, 2) float64 x, y."""
        return np.stack([self.x, self.y], axis=-1)


@dataclass(frozen=True, eq=False)
class MapFeatures:
    """Every map feature in record order, with its points flattened.

    Lanes, road lines and road edges are polylines; crosswalks, speed bumps and driveways are
    polygons; a stop sign's single point is its position (absent position: no point).

    Attributes:
        feature_id: (F,) int64.
        kind: (F,) int8, FeatureKind codes.
        type_code: (F,) int8: LaneType for lanes, RoadLineType for road lines, RoadEdgeType
            for road edges, 0 otherwise.
        speed_limit_mph: (F,) float64, NaN where not a lane.
        interpolating: (F,) bool (lanes; False otherwise).
        point_offsets: (F + 1,) int64: feature i's points are points[point_offsets[i]:point_offsets[i+1]].
        points: (P, 3) float64 x, y, z in metres.
        entry_offsets, entry_lanes: (F + 1,) int64 offsets into (E,) int64 entry-lane ids.
        exit_offsets, exit_lanes: (F + 1,) int64 offsets into (X,) int64 exit-lane ids.
        stop_sign_lane_offsets, stop_sign_lanes: (F + 1,) int64 offsets into the lanes a stop
            sign controls.
    Lane neighbours and boundary segments stay in the proto; they are not decoded here.
    """

    feature_id: np.ndarray
    kind: np.ndarray
    type_code: np.ndarray
    speed_limit_mph: np.ndarray
    interpolating: np.ndarray
    point_offsets: np.ndarray
    points: np.ndarray
    entry_offsets: np.ndarray
    entry_lanes: np.ndarray
    exit_offsets: np.ndarray
    exit_lanes: np.ndarray
    stop_sign_lane_offsets: np.ndarray
    stop_sign_lanes: np.ndarray

    @property
    def num_features(self) -> int:
        return int(self.feature_id.shape[0])

    def points_of(self, i: int) -> np.ndarray:
        """(n, 3) points of feature i."""
        return self.points[self.point_offsets[i]:self.point_offsets[i + 1]]

    def num_points(self) -> np.ndarray:
        """(F,) int64 number of points per feature."""
        return np.diff(self.point_offsets)

    def indices_of(self, *kinds: FeatureKind) -> np.ndarray:
        """Indices of the features of the given kinds, in record order."""
        return np.flatnonzero(np.isin(self.kind, np.asarray(kinds, dtype=np.int8)))


@dataclass(frozen=True, eq=False)
class TrafficSignals:
    """DynamicMapState per step, flattened: lane state j belongs to step `step[j]`.

    Attributes:
        step: (L,) int32 step index (position in dynamic_map_states).
        lane: (L,) int64 controlled lane id.
        state: (L,) int8 SignalState codes.
        stop_point: (L, 3) float64.
        num_steps: number of DynamicMapState entries (steps), including empty ones.
    """

    step: np.ndarray
    lane: np.ndarray
    state: np.ndarray
    stop_point: np.ndarray
    num_steps: int

    def at_step(self, t: int) -> np.ndarray:
        """Indices of the lane states at step t."""
        return np.flatnonzero(self.step == t)


@dataclass(frozen=True, eq=False)
class Scenario:
    """One decoded WOMD scenario.

    Attributes:
        scenario_id: the scenario's id string.
        timestamps_seconds: (S,) float64.
        current_time_index: the "now" step (10 in WOMD; the proto default 0 when absent).
        sdc_track_index: index of the self-driving car in `tracks` (may be out of range in
            corrupt data; check before use).
        tracks: Tracks.
        tracks_to_predict: (K,) int32 track indices.
        tracks_to_predict_difficulty: (K,) int8 RequiredPrediction.DifficultyLevel codes.
        objects_of_interest: (M,) int32 object ids.
        map_features: MapFeatures.
        signals: TrafficSignals.
    """

    scenario_id: str
    timestamps_seconds: np.ndarray
    current_time_index: int
    sdc_track_index: int
    tracks: Tracks
    tracks_to_predict: np.ndarray
    tracks_to_predict_difficulty: np.ndarray
    objects_of_interest: np.ndarray
    map_features: MapFeatures
    signals: TrafficSignals

    @property
    def num_tracks(self) -> int:
        return self.tracks.num_tracks

    @property
    def num_map_features(self) -> int:
        return self.map_features.num_features
