"""The reference decoder: a parsed Scenario message -> `womd_curation.scenario.Scenario`.

`scenario_from_proto(msg)` reads any parsed Scenario message (ours or the official
`waymo_open_dataset.protos.scenario_pb2.Scenario`) by attribute access. It is simple and
slow on real records (~15 ms: ten fields x 91 states x ~100 tracks and ~20k map points moved
out of message objects one value at a time); it is the judge the fast wire decoder
(`womd_curation.decode_wire`) is tested against, and the path `decode_scenario` takes for
the rare encodings the wire decoder declines.
"""

from __future__ import annotations

import numpy as np

from womd_curation.scenario import FeatureKind, MapFeatures, Scenario, Tracks, TrafficSignals

_ONEOF_KINDS = {
    "lane": FeatureKind.LANE,
    "road_line": FeatureKind.ROAD_LINE,
    "road_edge": FeatureKind.ROAD_EDGE,
    "stop_sign": FeatureKind.STOP_SIGN,
    "crosswalk": FeatureKind.CROSSWALK,
    "speed_bump": FeatureKind.SPEED_BUMP,
    "driveway": FeatureKind.DRIVEWAY,
}
_STATE_FIELDS = ("center_x", "center_y", "center_z", "length", "width", "height", "heading",
                 "velocity_x", "velocity_y", "valid")


def scenario_from_proto(msg) -> Scenario:
    """Decode a parsed Scenario message (our schema or the official one) by attribute access."""
    tracks = _tracks_from_proto(msg.tracks, len(msg.timestamps_seconds))
    features = _features_from_proto(msg.map_features)
    signals = _signals_from_proto(msg.dynamic_map_states)
    ttp = msg.tracks_to_predict
    return Scenario(
        scenario_id=msg.scenario_id,
        timestamps_seconds=np.array(msg.timestamps_seconds, dtype=np.float64),
        current_time_index=int(msg.current_time_index),
        sdc_track_index=int(msg.sdc_track_index),
        tracks=tracks,
        tracks_to_predict=np.array([r.track_index for r in ttp], dtype=np.int32),
        tracks_to_predict_difficulty=np.array([r.difficulty for r in ttp], dtype=np.int8),
        objects_of_interest=np.array(msg.objects_of_interest, dtype=np.int32),
        map_features=features,
        signals=signals,
    )


def _empty_tracks(num_tracks: int, num_steps: int) -> dict[str, np.ndarray]:
    shape = (num_tracks, num_steps)
    out = {f: np.zeros(shape, np.float64) for f in ("x", "y", "z")}
    out |= {f: np.zeros(shape, np.float32) for f in
            ("length", "width", "height", "heading", "velocity_x", "velocity_y")}
    out["valid"] = np.zeros(shape, bool)
    return out


def _tracks_from_proto(tracks, num_timestamps: int) -> Tracks:
    num_states = np.array([len(t.states) for t in tracks], dtype=np.int32)
    steps = max(int(num_states.max(initial=0)), num_timestamps)
    arrays = _empty_tracks(len(tracks), steps)
    names = ("x", "y", "z", "length", "width", "height", "heading", "velocity_x",
             "velocity_y", "valid")
    for i, t in enumerate(tracks):
        for j, s in enumerate(t.states):
            for name, field in zip(names, _STATE_FIELDS):
                arrays[name][i, j] = getattr(s, field)
    return Tracks(object_id=np.array([t.id for t in tracks], dtype=np.int32),
                  object_type=np.array([t.object_type for t in tracks], dtype=np.int8),
                  num_states=num_states, **arrays)


def _features_from_proto(features) -> MapFeatures:
    ids, kinds, types, limits, interp = [], [], [], [], []
    points, npoints, entry, exits, stop_lanes = [], [], [], [], []
    for f in features:
        which = f.WhichOneof("feature_data")
        kind = _ONEOF_KINDS.get(which, FeatureKind.UNSET)
        data = getattr(f, which) if which else None
        ids.append(f.id)
        kinds.append(kind)
        types.append(data.type if kind in (FeatureKind.LANE, FeatureKind.ROAD_LINE,
                                           FeatureKind.ROAD_EDGE) else 0)
        limits.append(data.speed_limit_mph if kind == FeatureKind.LANE else np.nan)
        interp.append(bool(data.interpolating) if kind == FeatureKind.LANE else False)
        if kind in (FeatureKind.LANE, FeatureKind.ROAD_LINE, FeatureKind.ROAD_EDGE):
            pts = [(p.x, p.y, p.z) for p in data.polyline]
        elif kind == FeatureKind.STOP_SIGN:
            pos = data.position
            pts = [(pos.x, pos.y, pos.z)] if data.HasField("position") else []
        elif kind != FeatureKind.UNSET:
            pts = [(p.x, p.y, p.z) for p in data.polygon]
        else:
            pts = []
        points.extend(pts)
        npoints.append(len(pts))
        entry.append(list(data.entry_lanes) if kind == FeatureKind.LANE else [])
        exits.append(list(data.exit_lanes) if kind == FeatureKind.LANE else [])
        stop_lanes.append(list(data.lane) if kind == FeatureKind.STOP_SIGN else [])
    return _make_features(ids, kinds, types, limits, interp,
                          np.array(points, np.float64).reshape(-1, 3), npoints,
                          entry, exits, stop_lanes)


def _signals_from_proto(dynamic_states) -> TrafficSignals:
    step, lane, state, stop = [], [], [], []
    for t, d in enumerate(dynamic_states):
        for ls in d.lane_states:
            step.append(t)
            lane.append(ls.lane)
            state.append(ls.state)
            stop.append((ls.stop_point.x, ls.stop_point.y, ls.stop_point.z))
    return TrafficSignals(step=np.array(step, np.int32), lane=np.array(lane, np.int64),
                          state=np.array(state, np.int8),
                          stop_point=np.array(stop, np.float64).reshape(-1, 3),
                          num_steps=len(dynamic_states))


def _offsets(counts) -> np.ndarray:
    out = np.zeros(len(counts) + 1, np.int64)
    np.cumsum(counts, out=out[1:])
    return out


def _ragged(lists) -> tuple[np.ndarray, np.ndarray]:
    flat = [v for sub in lists for v in sub]
    return _offsets([len(sub) for sub in lists]), np.array(flat, np.int64)


def _make_features(ids, kinds, types, limits, interp, points, npoints, entry, exits,
                   stop_lanes) -> MapFeatures:
    entry_off, entry_flat = _ragged(entry)
    exit_off, exit_flat = _ragged(exits)
    stop_off, stop_flat = _ragged(stop_lanes)
    return MapFeatures(
        feature_id=np.array(ids, np.int64), kind=np.array(kinds, np.int8),
        type_code=np.array(types, np.int8), speed_limit_mph=np.array(limits, np.float64),
        interpolating=np.array(interp, bool), point_offsets=_offsets(npoints), points=points,
        entry_offsets=entry_off, entry_lanes=entry_flat, exit_offsets=exit_off,
        exit_lanes=exit_flat, stop_sign_lane_offsets=stop_off, stop_sign_lanes=stop_flat)
