"""A made-up scene that loads the compiled kernels of sample extraction (numba's on-disk cache
of :mod:`features._pieces_jit`) before a process's first real sample: a forked Dask worker
starts with them (see `pipelines.execution.start_local_workers`)."""

from __future__ import annotations

import numpy as np

from features.config import FeatureConfig
from features.extract import extract_sample, prepare_scene
from womd_curation.scenario import (FeatureKind, MapFeatures, ObjectType, Scenario, Tracks,
                                    TrafficSignals)

_STEPS, _CURRENT = 91, 10


def _tracks() -> Tracks:
    """The ego driving along +x at 5 m/s through (0, 0) at the current step, and a vehicle
    standing 4 m to its left (a parked-rule candidate)."""
    t = np.arange(_STEPS) * 0.1 - _CURRENT * 0.1
    x = np.stack([5.0 * t, np.full(_STEPS, 10.0)])
    y = np.stack([np.zeros(_STEPS), np.full(_STEPS, 4.0)])

    def f32(v: float) -> np.ndarray:
        return np.full((2, _STEPS), v, np.float32)

    vx = np.stack([np.full(_STEPS, 5.0, np.float32), np.zeros(_STEPS, np.float32)])
    return Tracks(object_id=np.array([1, 2], np.int32),
                  object_type=np.full(2, ObjectType.VEHICLE, np.int8), x=x, y=y,
                  z=np.zeros((2, _STEPS)), length=f32(4.5), width=f32(1.9), height=f32(1.5),
                  heading=f32(0.0), velocity_x=vx, velocity_y=f32(0.0),
                  valid=np.ones((2, _STEPS), bool), num_states=np.full(2, _STEPS, np.int32))


def _map(num_lanes: int) -> MapFeatures:
    """`num_lanes` 30 m lanes side by side (more than the model's map takes, so that its
    feature selection runs) and one road edge."""
    lanes = [np.array([[-10.0, 3.5 * i, 0.0], [20.0, 3.5 * i, 0.0]]) for i in range(num_lanes)]
    edge = np.array([[-10.0, -2.0, 0.0], [5.0, -2.0, 0.0], [20.0, -2.0, 0.0]])
    points = np.concatenate([*lanes, edge])
    counts = [2] * num_lanes + [3]
    n = num_lanes + 1
    empty = np.zeros(n + 1, np.int64)
    return MapFeatures(
        feature_id=np.arange(n, dtype=np.int64),
        kind=np.array([FeatureKind.LANE] * num_lanes + [FeatureKind.ROAD_EDGE], np.int8),
        type_code=np.array([2] * num_lanes + [1], np.int8),
        speed_limit_mph=np.full(n, np.nan), interpolating=np.zeros(n, bool),
        point_offsets=np.concatenate([[0], np.cumsum(counts)]).astype(np.int64), points=points,
        entry_offsets=empty, entry_lanes=np.zeros(0, np.int64), exit_offsets=empty,
        exit_lanes=np.zeros(0, np.int64), stop_sign_lane_offsets=empty,
        stop_sign_lanes=np.zeros(0, np.int64))


def warm_up() -> None:
    """Extract one sample, with its evaluation arrays, from the made-up scene."""
    config = FeatureConfig()
    scenario = Scenario(
        scenario_id="warm", timestamps_seconds=np.arange(_STEPS) * 0.1,
        current_time_index=_CURRENT, sdc_track_index=0, tracks=_tracks(),
        tracks_to_predict=np.zeros(0, np.int32),
        tracks_to_predict_difficulty=np.zeros(0, np.int8),
        objects_of_interest=np.zeros(0, np.int32), map_features=_map(config.num_map_polylines + 1),
        signals=TrafficSignals(step=np.zeros(0, np.int32), lane=np.zeros(0, np.int64),
                               state=np.zeros(0, np.int8), stop_point=np.zeros((0, 3)),
                               num_steps=_STEPS))
    extract_sample(scenario, 0, config, prepare_scene(scenario, config, eval_arrays=True))
