"""Builders of small decoded Scenario records for the features tests (no tests here)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from womd_curation.scenario import (FeatureKind, MapFeatures, ObjectType, Scenario, Tracks,
                                    TrafficSignals)

S = 91
CURRENT = 10


def track(x, y, heading, vx=0.0, vy=0.0, valid=None, otype=ObjectType.VEHICLE,
          length=4.5, width=1.9) -> dict:
    """One track: scalars broadcast to (S,)."""
    f = lambda v: np.broadcast_to(np.asarray(v, np.float64), (S,)).copy()  # noqa: E731
    return {"x": f(x), "y": f(y), "heading": f(heading), "vx": f(vx), "vy": f(vy),
            "valid": np.ones(S, bool) if valid is None else np.asarray(valid, bool),
            "type": int(otype), "length": length, "width": width}


def moving_track(x0, y0, heading, speed_profile, otype=ObjectType.VEHICLE, valid=None) -> dict:
    """A track driving straight along `heading` with speed_profile (S,) m/s (positions
    integrated at 10 Hz, position at step 10 = (x0, y0))."""
    v = np.broadcast_to(np.asarray(speed_profile, np.float64), (S,))
    s = np.concatenate([[0.0], np.cumsum(v[1:] * 0.1)])
    s -= s[CURRENT]
    c, sn = np.cos(heading), np.sin(heading)
    return track(x0 + c * s, y0 + sn * s, heading, v * c, v * sn, valid, otype)


def make_tracks(rows: list[dict]) -> Tracks:
    t = len(rows)
    st = lambda k: np.stack([r[k] for r in rows]) if rows else np.zeros((0, S))  # noqa: E731
    valid = st("valid").astype(bool) if rows else np.zeros((0, S), bool)
    return Tracks(
        object_id=np.arange(100, 100 + t, dtype=np.int32),
        object_type=np.array([r["type"] for r in rows], np.int8),
        x=st("x").astype(np.float64), y=st("y").astype(np.float64),
        z=np.zeros((t, S)),
        length=np.array([[r["length"]] * S for r in rows], np.float32).reshape(t, S),
        width=np.array([[r["width"]] * S for r in rows], np.float32).reshape(t, S),
        height=np.full((t, S), 1.5, np.float32),
        heading=st("heading").astype(np.float32),
        velocity_x=st("vx").astype(np.float32), velocity_y=st("vy").astype(np.float32),
        valid=valid, num_states=np.full(t, S, np.int32))


def make_map(features: list[tuple]) -> MapFeatures:
    """features: (kind, type_code, points (n, 2)) or (kind, type_code, points, feature_id)."""
    ids, kinds, types, pts, counts = [], [], [], [], []
    for i, f in enumerate(features):
        kind, code, p = f[:3]
        ids.append(f[3] if len(f) > 3 else 1000 + i)
        kinds.append(int(kind))
        types.append(code)
        p = np.asarray(p, np.float64).reshape(-1, 2)
        pts.append(np.column_stack([p, np.zeros(len(p))]))
        counts.append(len(p))
    f = len(features)
    offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    empty = np.zeros(f + 1, np.int64)
    return MapFeatures(
        feature_id=np.array(ids, np.int64), kind=np.array(kinds, np.int8),
        type_code=np.array(types, np.int8), speed_limit_mph=np.full(f, np.nan),
        interpolating=np.zeros(f, bool), point_offsets=offsets,
        points=np.concatenate(pts) if pts else np.zeros((0, 3)),
        entry_offsets=empty, entry_lanes=np.zeros(0, np.int64), exit_offsets=empty,
        exit_lanes=np.zeros(0, np.int64), stop_sign_lane_offsets=empty,
        stop_sign_lanes=np.zeros(0, np.int64))


def make_signals(entries: list[tuple[int, int, int]] = ()) -> TrafficSignals:
    """entries: (step, lane id, state)."""
    e = list(entries)
    return TrafficSignals(step=np.array([s for s, _, _ in e], np.int32),
                          lane=np.array([lane for _, lane, _ in e], np.int64),
                          state=np.array([st for _, _, st in e], np.int8),
                          stop_point=np.zeros((len(e), 3)), num_steps=S)


def make_scenario(rows: list[dict], features: list[tuple] = (), signals=None,
                  sdc: int = 0) -> Scenario:
    return Scenario(
        scenario_id="test", timestamps_seconds=np.arange(S) * 0.1, current_time_index=CURRENT,
        sdc_track_index=sdc, tracks=make_tracks(rows),
        tracks_to_predict=np.zeros(0, np.int32),
        tracks_to_predict_difficulty=np.zeros(0, np.int8),
        objects_of_interest=np.zeros(0, np.int32), map_features=make_map(list(features)),
        signals=signals if signals is not None else make_signals())


def lane_points(x0, y0, x1, y1, spacing=0.5) -> np.ndarray:
    n = max(2, int(round(np.hypot(x1 - x0, y1 - y0) / spacing)) + 1)
    return np.column_stack([np.linspace(x0, x1, n), np.linspace(y0, y1, n)])


def with_future(tracks: Tracks, rng: np.random.Generator, current: int = CURRENT) -> Tracks:
    """The same tracks with every state after `current` replaced by noise (validity too)."""
    fut = slice(current + 1, None)
    out = {}
    for name in ("x", "y", "heading", "velocity_x", "velocity_y", "length", "width"):
        a = getattr(tracks, name).copy()
        a[:, fut] = rng.normal(0, 30, a[:, fut].shape).astype(a.dtype)
        out[name] = a
    valid = tracks.valid.copy()
    valid[:, fut] = rng.random(valid[:, fut].shape) < 0.5
    return replace(tracks, valid=valid, **out)


def world_from_ego(sample_xy: np.ndarray, x0: float, y0: float, h0: float) -> np.ndarray:
    """Rotate / translate ego-frame points (..., 2) back to the world frame."""
    c, s = np.cos(h0), np.sin(h0)
    p = np.asarray(sample_xy, np.float64)
    return np.stack([x0 + c * p[..., 0] - s * p[..., 1], y0 + s * p[..., 0] + c * p[..., 1]],
                    axis=-1)


LANE = FeatureKind.LANE
