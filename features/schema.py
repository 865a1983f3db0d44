"""The public per-sample array schema: names, channel layouts, shapes and dtypes.

One sample is a dict of fixed-shape arrays (features float32, masks bool). The sample store
holds one Zarr array per name with a leading sample axis N: e.g. ``agents`` is (N, A, 11).
Everything is in the ego frame at the current step: origin at the ego centre, x along the ego
heading, y to its left; metres, m/s, radians. Padding (invalid entries) is all zeros.

Channel layouts (last axis):

- ``ego_history`` (11, 6), steps current-10 .. current: EGO_CHANNELS.
- ``agents`` (A, 11): AGENT_CHANNELS. vx, vy are the agent's own velocity rotated into the
  ego frame (not relative to the ego's); yaw is its heading relative to the ego's.
  Types: vehicle (1, 0), pedestrian (0, 1); cyclists and "other"/unset tracks are (0, 0).
  is_parked is 0 or 1 (vehicles only; see features.parked).
- ``map`` (P, K, 17) with K = points_per_polyline: MAP_CHANNELS per point. Per-polyline values
  (kind one-hot, type code, signal) are repeated on its K points. dir_cos / dir_sin are the
  unit direction of the original polyline segment the point lies on (0, 0 only for a
  polyline of zero length). type_code is LaneType for lanes, RoadLineType for road lines,
  RoadEdgeType for road edges, 0 otherwise. The signal channels are those of lanes with a
  traffic-signal lane state at the current step: has_signal 1, then one of signal_stop
  (ARROW_STOP, STOP, FLASHING_STOP), signal_caution (ARROW_CAUTION, CAUTION,
  FLASHING_CAUTION), signal_go (ARROW_GO, GO) or none of them (UNKNOWN), and signal_state the
  raw TrafficSignalLaneState.State code (0..8); all 0 for features without a state.
- ``goal_route`` (G, 2), ``goal_endpoint`` (2,): x, y.
- ``future`` (80, 2), steps current+1 .. current+80: x, y. ``future_heading`` (80,): heading
  relative to the ego's current heading, wrapped to [-pi, pi).

Evaluation-only arrays (EVAL_ONLY_ARRAYS, names ``eval_*``; schema version 2): ground truth
for the safety metrics (models.safety). They hold the future, so they are **never a model or
guidance input** (models.inputs.SCENE_ARRAYS excludes them; tested):

- ``eval_agents_future`` (A, 80, 2), ``eval_agents_future_heading`` (A, 80),
  ``eval_agents_future_valid`` (A, 80): the logged future of the agent in each slot of
  ``agents`` (same slots), steps current+1 .. current+80, ego frame; heading relative to the
  ego's current heading, wrapped to [-pi, pi); invalid steps are zeros (no interpolation).
  Agent box sizes are ``agents``' length / width (current step).
- ``eval_ego_size`` (2,): the ego's length, width at the current step.
- ``eval_lanes`` (EVAL_LANES, K, 2), ``eval_lanes_valid``: the nearest drivable lane
  centreline pieces (lanes that are not bike lanes, split like ``map``), x, y; more of them
  than ``map`` holds, to cover the whole horizon. ``eval_road_edges`` (EVAL_ROAD_EDGES, K, 2),
  ``eval_road_edges_valid``: the nearest road-edge pieces, each in its polyline's direction
  (WOMD draws road edges with the road on their left).
- ``eval_road_edges_z`` (EVAL_ROAD_EDGES, K): each road-edge point's height above the ego's
  ground at the current step (its box centre z minus half its height), m; it tells an
  overpass from the ego's own road.
- ``eval_road_edges_ends`` (EVAL_ROAD_EDGES, 2, 3), ``eval_road_edges_ends_valid``
  (EVAL_ROAD_EDGES, 2): x, y and height (as ``eval_road_edges_z``) of the point one resampling
  step before each piece's first point and after its last, on its polyline (wrapping around
  a closed one; none before an open polyline's first piece or after its last): the
  neighbouring segments the signed distance needs at a piece's end vertices.
- ``eval_map_radius`` (2,): (lanes, road edges) every piece of that kind nearer to the ego
  than this is stored (EVAL_ALL_M when every piece of the scenario is), so a point farther
  than it may lie near a piece that is not stored.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from features.config import FUTURE_STEPS, HISTORY_STEPS, FeatureConfig

SCHEMA_VERSION = 3
"""1: the model inputs and the ego's future; 2: + the evaluation-only arrays; 3: + the
road edges' heights and piece ends (the signed distance to road edges)."""

EGO_CHANNELS = ("x", "y", "cos_heading", "sin_heading", "vx", "vy")
AGENT_CHANNELS = ("x", "y", "vx", "vy", "cos_yaw", "sin_yaw", "length", "width",
                  "is_vehicle", "is_pedestrian", "is_parked")
MAP_KIND_CHANNELS = ("is_lane", "is_road_line", "is_road_edge", "is_stop_sign",
                     "is_crosswalk", "is_speed_bump", "is_driveway")
MAP_CHANNELS = ("x", "y", "dir_cos", "dir_sin", *MAP_KIND_CHANNELS, "type_code",
                "has_signal", "signal_stop", "signal_caution", "signal_go", "signal_state")

AGENT_IS_PARKED = AGENT_CHANNELS.index("is_parked")
AGENT_LENGTH = AGENT_CHANNELS.index("length")
AGENT_WIDTH = AGENT_CHANNELS.index("width")

EVAL_LANES = 256
"""Drivable lane pieces stored for scoring (``map`` holds the model's P nearest)."""
EVAL_ROAD_EDGES = 128
"""Road-edge pieces stored for scoring."""
EVAL_ALL_M = 1.0e6
"""``eval_map_radius`` when every piece of the scenario is stored (finite: the store holds
no inf)."""


class ArraySpec(NamedTuple):
    """One array of a sample: its name, per-sample shape and dtype."""

    name: str
    shape: tuple[int, ...]
    dtype: np.dtype


def sample_arrays(config: FeatureConfig | None = None) -> tuple[ArraySpec, ...]:
    """The canonical arrays of one sample, in store order, for a config (default: defaults).

    The store array for a spec has shape (N, *spec.shape) and dtype spec.dtype.
    """
    c = config or FeatureConfig()
    f32, b = np.dtype(np.float32), np.dtype(np.bool_)
    a, p, k = c.num_agents, c.num_map_polylines, c.points_per_polyline
    g = len(c.goal_route_offsets_s)
    return (
        ArraySpec("ego_history", (HISTORY_STEPS, len(EGO_CHANNELS)), f32),
        ArraySpec("ego_history_valid", (HISTORY_STEPS,), b),
        ArraySpec("agents", (a, len(AGENT_CHANNELS)), f32),
        ArraySpec("agents_valid", (a,), b),
        ArraySpec("map", (p, k, len(MAP_CHANNELS)), f32),
        ArraySpec("map_valid", (p,), b),
        ArraySpec("goal_route", (g, 2), f32),
        ArraySpec("goal_route_valid", (g,), b),
        ArraySpec("goal_endpoint", (2,), f32),
        ArraySpec("goal_endpoint_valid", (), b),
        ArraySpec("future", (FUTURE_STEPS, 2), f32),
        ArraySpec("future_heading", (FUTURE_STEPS,), f32),
        ArraySpec("future_valid", (FUTURE_STEPS,), b),
        *eval_arrays(c),
    )


def eval_arrays(config: FeatureConfig | None = None) -> tuple[ArraySpec, ...]:
    """The evaluation-only arrays of one sample (never model inputs), in store order."""
    c = config or FeatureConfig()
    f32, b = np.dtype(np.float32), np.dtype(np.bool_)
    a, k = c.num_agents, c.points_per_polyline
    return (
        ArraySpec("eval_agents_future", (a, FUTURE_STEPS, 2), f32),
        ArraySpec("eval_agents_future_heading", (a, FUTURE_STEPS), f32),
        ArraySpec("eval_agents_future_valid", (a, FUTURE_STEPS), b),
        ArraySpec("eval_ego_size", (2,), f32),
        ArraySpec("eval_lanes", (EVAL_LANES, k, 2), f32),
        ArraySpec("eval_lanes_valid", (EVAL_LANES,), b),
        ArraySpec("eval_road_edges", (EVAL_ROAD_EDGES, k, 2), f32),
        ArraySpec("eval_road_edges_valid", (EVAL_ROAD_EDGES,), b),
        ArraySpec("eval_road_edges_z", (EVAL_ROAD_EDGES, k), f32),
        ArraySpec("eval_road_edges_ends", (EVAL_ROAD_EDGES, 2, 3), f32),
        ArraySpec("eval_road_edges_ends_valid", (EVAL_ROAD_EDGES, 2), b),
        ArraySpec("eval_map_radius", (2,), f32),
    )


SAMPLE_ARRAYS: tuple[ArraySpec, ...] = sample_arrays()
"""The arrays for the default config (use sample_arrays(config) for any other)."""

SAMPLE_ARRAY_NAMES: tuple[str, ...] = tuple(s.name for s in SAMPLE_ARRAYS)

EVAL_ONLY_ARRAYS: tuple[str, ...] = tuple(s.name for s in eval_arrays())
"""Arrays for scoring only: they hold the future and are never a model input."""
