"""Scenario bytes -> `womd_curation.scenario.Scenario`, fast.

Two decoders give identical values:

- `scenario_from_proto(msg)`: the reference. Reads any parsed Scenario message (ours or the
  official `waymo_open_dataset.protos.scenario_pb2.Scenario`) by attribute access. Simple, and
  slow on real records (~15 ms: moving 10 fields x 91 states x ~100 tracks and ~20k map points
  out of message objects one value at a time).
- `decode_scenario(data)`: the hot path. Walks the wire format once in Python at the level of
  messages (tracks, map features, ...), and recognises the *runs* of fixed-layout records that
  make up almost all of a record's bytes (ObjectStates with all ten fields or with only
  center_z/valid, MapPoints with x/y/z) with a compiled regular expression; the doubles and
  floats of all runs are then gathered with a few numpy operations. A record whose encoding
  departs from those layouts (legal but unusual: a field missing from a valid state, fields
  out of order, ...) is decoded by the reference path, so the result never depends on how the
  writer laid the bytes out.
"""

from __future__ import annotations

import re
import struct

import numpy as np
from google.protobuf.message import DecodeError as _PbDecodeError

from womd_curation.errors import DecodeError
from womd_curation.proto import scenario_pb2 as pb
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
# MapFeature field number -> kind (the feature_data oneof).
_FIELD_KINDS = {3: FeatureKind.LANE, 4: FeatureKind.ROAD_LINE, 5: FeatureKind.ROAD_EDGE,
                7: FeatureKind.STOP_SIGN, 8: FeatureKind.CROSSWALK, 9: FeatureKind.SPEED_BUMP,
                10: FeatureKind.DRIVEWAY}
_STATE_FIELDS = ("center_x", "center_y", "center_z", "length", "width", "height", "heading",
                 "velocity_x", "velocity_y", "valid")


class _NonCanonical(Exception):
    """The fast path met an encoding it does not handle; use the reference path."""


# ---------------------------------------------------------------------------------------------
# Reference decoder (attribute access)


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


# ---------------------------------------------------------------------------------------------
# Fast decoder (wire walk + bulk gathers)

# Track.states entries (tag 0x1a) are ObjectStates with all ten fields in field order
# (59 bytes) or with only center_z and valid=false (11 bytes); map points (behind the tag of
# their repeated field) are MapPoints with x, y, z (27 bytes). The expressions below find the
# extent of a run of such records from their headers alone (tag and length byte: each header
# fixes where the next one is); the field tags inside are checked in bulk afterwards.
_STATE_RUN = re.compile(rb"(?:\x1a\x3b.{59})+|(?:\x1a\x0b.{11})+", re.DOTALL)
_VALID_STRIDE, _INVALID_STRIDE, _POINT_STRIDE = 61, 13, 29
_POINT_RUNS = {tag: re.compile(rb"(?:%s\x1b.{27})+" % re.escape(bytes([tag])), re.DOTALL)
               for tag in (0x42, 0x12, 0x0A)}
# (column, expected byte) inside each fixed-size record: the field tags and the bool's range.
_VALID_LAYOUT = ((2, 0x11), (11, 0x19), (20, 0x21), (29, 0x2D), (34, 0x35), (39, 0x3D),
                 (44, 0x45), (49, 0x4D), (54, 0x55), (59, 0x58))
_INVALID_LAYOUT = ((2, 0x21), (11, 0x58), (12, 0x00))
_POINT_LAYOUT = ((2, 0x09), (11, 0x11), (20, 0x19))
_F64 = struct.Struct("<d")
_TIMESTAMP_RUN = re.compile(rb"(?:\x09.{8})+", re.DOTALL)


def _varint(buf: bytes, pos: int) -> tuple[int, int]:
    b = buf[pos]
    if b < 0x80:
        return b, pos + 1
    result, shift = b & 0x7F, 7
    while True:
        pos += 1
        b = buf[pos]
        result |= (b & 0x7F) << shift
        if b < 0x80:
            return result, pos + 1
        shift += 7
        if shift > 63:
            raise _NonCanonical("varint too long")


def _signed(v: int) -> int:
    return v - (1 << 64) if v >= (1 << 63) else v


def _int32(v: int) -> int:
    """An int32 field's varint (negative ones are 10-byte two's complement) as a Python int."""
    return ((v + (1 << 31)) & 0xFFFFFFFF) - (1 << 31)


def _fields(buf: bytes, pos: int, end: int):
    """Yield (field_number, wire_type, value, start, stop) for each field of buf[pos:end].

    value: the integer for varints; start/stop: the payload bounds for the other types.
    """
    while pos < end:
        key, pos = _varint(buf, pos)
        number, wire = key >> 3, key & 7
        if wire == 0:
            value, pos = _varint(buf, pos)
            yield number, 0, value, pos, pos
        elif wire == 2:
            length, pos = _varint(buf, pos)
            yield number, 2, 0, pos, pos + length
            pos += length
        elif wire == 1:
            yield number, 1, 0, pos, pos + 8
            pos += 8
        elif wire == 5:
            yield number, 5, 0, pos, pos + 4
            pos += 4
        else:
            raise _NonCanonical(f"wire type {wire}")
    if pos != end:
        raise _NonCanonical("field overruns its message")


class _Runs:
    """Runs of fixed-size records found in the buffer, gathered in bulk at the end."""

    def __init__(self) -> None:
        self.starts: list[int] = []
        self.counts: list[int] = []

    def add(self, start: int, count: int) -> None:
        self.starts.append(start)
        self.counts.append(count)

    def gather(self, arr: np.ndarray, stride: int, layout) -> np.ndarray:
        """(n, stride) uint8: every record of every run, in order, its layout checked."""
        if not self.starts:
            return np.zeros((0, stride), np.uint8)
        # Each run is contiguous: one slice per run, no per-record index.
        blocks = np.concatenate([arr[p:p + n * stride] for p, n in
                                 zip(self.starts, self.counts)]).reshape(-1, stride)
        for col, byte in layout:
            if not np.all(blocks[:, col] == byte):
                raise _NonCanonical(f"record layout (byte {col})")
        return blocks


def _column(blocks: np.ndarray, start: int, dtype: str) -> np.ndarray:
    """(n,) values of `dtype` at byte `start` of each record: a strided view, no copy."""
    field = np.dtype({"names": ["v"], "formats": [dtype], "offsets": [start],
                      "itemsize": blocks.shape[1]})
    return blocks.view(field)["v"][:, 0]


class _FastDecoder:
    def __init__(self, data: bytes, with_map: bool = True) -> None:
        self.with_map = with_map
        self.buf = data
        self.arr = np.frombuffer(data, np.uint8)
        # Track state runs: (track, first step, count) per run; valid and invalid separately.
        self.valid_runs, self.invalid_runs = _Runs(), _Runs()
        self.valid_at: list[tuple[int, int, int]] = []
        self.invalid_at: list[tuple[int, int, int]] = []
        self.point_runs = _Runs()
        self.point_counts: list[int] = []

    # -- top level -----------------------------------------------------------------------
    def decode(self) -> Scenario:
        buf = self.buf
        scenario_id = ""
        stamps: list[np.ndarray] = []
        current = sdc = 0
        track_ids: list[int] = []
        track_types: list[int] = []
        track_states: list[int] = []
        ttp: list[tuple[int, int]] = []
        interest: list[int] = []
        dyn: list[tuple[int, int]] = []
        self.features: list[tuple] = []
        pos, end = 0, len(buf)
        while pos < end:
            if buf[pos] == 0x09:  # timestamps_seconds: a run of unpacked doubles
                m = _TIMESTAMP_RUN.match(buf, pos)
                stop = m.end() if m else pos + 9
                stamps.append(self.arr[pos:stop].reshape(-1, 9)[:, 1:].reshape(-1))
                pos = stop
                continue
            key, pos = _varint(buf, pos)
            number, wire = key >> 3, key & 7
            if wire == 2:
                length, pos = _varint(buf, pos)
                start, stop = pos, pos + length
                pos = stop
                if number == 2:
                    tid, ttype, n = self._track(len(track_ids), start, stop)
                    track_ids.append(tid)
                    track_types.append(ttype)
                    track_states.append(n)
                elif number == 8:
                    self._map_feature(start, stop)
                elif number == 7:
                    dyn.append((start, stop))
                elif number == 1:  # packed doubles
                    stamps.append(self.arr[start:stop])
                elif number == 5:
                    scenario_id = bytes(buf[start:stop]).decode("utf-8")
                elif number == 4:
                    interest.extend(self._packed_varints(start, stop))
                elif number == 11:
                    ttp.append(self._required_prediction(start, stop))
                elif number in (6, 10):
                    raise _NonCanonical(f"field {number} with wire type {wire}")
                # other fields (lidar, camera tokens): skipped, as protobuf does
            elif wire == 0:
                value, pos = _varint(buf, pos)
                if number == 10:
                    current = _signed(value)
                elif number == 6:
                    sdc = _signed(value)
                elif number == 4:
                    interest.append(_signed(value))
                elif number in (1, 2, 5, 7, 8, 11):
                    raise _NonCanonical(f"field {number} with wire type {wire}")
            elif wire in (1, 5) and number not in (1, 2, 4, 5, 6, 7, 8, 10, 11):
                pos += 8 if wire == 1 else 4
            else:
                raise _NonCanonical(f"field {number} with wire type {wire}")
        if pos != end:
            raise _NonCanonical("field overruns the record")
        timestamps = (np.concatenate(stamps).view("<f8").astype(np.float64)
                      if stamps else np.zeros(0, np.float64))
        return Scenario(
            scenario_id=scenario_id,
            timestamps_seconds=timestamps,
            current_time_index=int(np.int32(current)),
            sdc_track_index=int(np.int32(sdc)),
            tracks=self._tracks(track_ids, track_types, track_states, len(timestamps)),
            tracks_to_predict=np.array([t for t, _ in ttp], np.int32),
            tracks_to_predict_difficulty=np.array([d for _, d in ttp], np.int8),
            objects_of_interest=np.array(interest, np.int64).astype(np.int32),
            map_features=self._features(),
            signals=self._signals(dyn),
        )

    def _packed_varints(self, start: int, stop: int) -> list[int]:
        buf = self.buf
        out, pos = [], start
        while pos < stop:
            v = buf[pos]
            if v < 0x80:
                pos += 1
            else:
                v, pos = _varint(buf, pos)
                v = _signed(v)
            out.append(v)
        if pos != stop:
            raise _NonCanonical("packed field overruns")
        return out

    def _required_prediction(self, start: int, stop: int) -> tuple[int, int]:
        index = difficulty = 0
        for number, wire, value, _, _ in _fields(self.buf, start, stop):
            if wire != 0:
                raise _NonCanonical("RequiredPrediction")
            if number == 1:
                index = _signed(value)
            elif number == 2:
                difficulty = value
        return int(np.int32(index)), difficulty

    # -- tracks --------------------------------------------------------------------------
    def _track(self, track: int, start: int, stop: int) -> tuple[int, int, int]:
        buf = self.buf
        tid = ttype = 0
        step = 0
        pos = start
        while pos < stop:
            if buf[pos] == 0x1A:  # states
                m = _STATE_RUN.match(buf, pos, stop)
                if m is None:
                    raise _NonCanonical("ObjectState layout")
                end = m.end()
                if buf[pos + 1] == 0x3B:
                    n = (end - pos) // _VALID_STRIDE
                    self.valid_runs.add(pos, n)
                    self.valid_at.append((track, step, n))
                else:
                    n = (end - pos) // _INVALID_STRIDE
                    self.invalid_runs.add(pos, n)
                    self.invalid_at.append((track, step, n))
                step += n
                pos = end
                continue
            key = buf[pos]  # Track field numbers are < 16: one-byte keys
            if key == 0x08:
                v = buf[pos + 1]
                if v < 0x80:
                    tid, pos = v, pos + 2
                else:
                    v, pos = _varint(buf, pos + 1)
                    tid = _int32(v)
            elif key == 0x10:
                ttype, pos = _varint(buf, pos + 1)
            else:
                raise _NonCanonical(f"Track key {key}")
        if pos != stop:
            raise _NonCanonical("Track overrun")
        return tid, ttype, step

    def _tracks(self, ids, types, num_states, num_timestamps) -> Tracks:
        steps = max(max(num_states, default=0), num_timestamps)
        out = _empty_tracks(len(ids), steps)
        valid = self.valid_runs.gather(self.arr, _VALID_STRIDE, _VALID_LAYOUT)
        if len(valid):
            ti, si = _run_positions(self.valid_at)
            for name, col, dtype in (("x", 3, "<f8"), ("y", 12, "<f8"), ("z", 21, "<f8"),
                                     ("length", 30, "<f4"), ("width", 35, "<f4"),
                                     ("height", 40, "<f4"), ("heading", 45, "<f4"),
                                     ("velocity_x", 50, "<f4"), ("velocity_y", 55, "<f4")):
                out[name][ti, si] = _column(valid, col, dtype)
            flag = valid[:, 60]
            if np.any(flag > 1):
                raise _NonCanonical("ObjectState.valid")
            out["valid"][ti, si] = flag.astype(bool)
        invalid = self.invalid_runs.gather(self.arr, _INVALID_STRIDE, _INVALID_LAYOUT)
        if len(invalid):
            ti, si = _run_positions(self.invalid_at)
            out["z"][ti, si] = _column(invalid, 3, "<f8")
        return Tracks(object_id=np.array(ids, np.int32), object_type=np.array(types, np.int8),
                      num_states=np.array(num_states, np.int32), **out)

    # -- map -----------------------------------------------------------------------------
    def _map_feature(self, start: int, stop: int) -> None:
        fid = 0
        kind = FeatureKind.UNSET
        body = (start, start)
        buf, pos = self.buf, start
        while pos < stop:
            key = buf[pos]  # MapFeature field numbers are < 16: one-byte keys
            if key == 0x08:
                v, pos = _varint(buf, pos + 1)
                fid = _signed(v)
            elif key & 7 == 2 and (key >> 3) in _FIELD_KINDS:
                if kind != FeatureKind.UNSET:
                    raise _NonCanonical("two feature_data members")
                length, pos = _varint(buf, pos + 1)
                kind, body = _FIELD_KINDS[key >> 3], (pos, pos + length)
                pos += length
            else:
                raise _NonCanonical(f"MapFeature key {key}")
        if pos != stop:
            raise _NonCanonical("MapFeature overrun")
        type_code, limit, interp = 0, np.nan, False
        if not self.with_map:
            self.features.append((fid, kind, 0, limit, False, 0, [], [], []))
            return
        entry: list[int] = []
        exits: list[int] = []
        stop_lanes: list[int] = []
        npoints = 0
        s, e = body
        if kind == FeatureKind.LANE:
            type_code, limit, interp, npoints, entry, exits = self._lane(s, e)
        elif kind in (FeatureKind.ROAD_LINE, FeatureKind.ROAD_EDGE):
            type_code, npoints = self._typed_polyline(s, e)
        elif kind == FeatureKind.STOP_SIGN:
            npoints, stop_lanes = self._stop_sign(s, e)
        elif kind != FeatureKind.UNSET:
            npoints = self._polygon(s, e)
        self.features.append((fid, kind, type_code, limit, interp, npoints, entry, exits,
                              stop_lanes))

    def _points(self, pos: int, stop: int, tag: int) -> tuple[int, int]:
        """Consume a run of canonical MapPoints at pos; returns (count, new pos)."""
        m = _POINT_RUNS[tag].match(self.buf, pos, stop)
        if m is None:
            raise _NonCanonical("MapPoint layout")
        n = (m.end() - pos) // _POINT_STRIDE
        self.point_runs.add(pos, n)
        return n, m.end()

    def _lane(self, start: int, stop: int):
        buf = self.buf
        type_code, limit, interp, npoints = 0, 0.0, False, 0
        entry: list[int] = []
        exits: list[int] = []
        pos = start
        while pos < stop:
            if buf[pos] == 0x42:
                n, pos = self._points(pos, stop, 0x42)
                npoints += n
                continue
            key = buf[pos]  # every LaneCenter field number is < 16: one-byte keys
            pos += 1
            if key == 0x09:
                (limit,) = _F64.unpack_from(buf, pos)
                pos += 8
            elif key in (0x10, 0x18, 0x48, 0x50):
                v, pos = _varint(buf, pos)
                if key == 0x10:
                    type_code = v
                elif key == 0x18:
                    interp = bool(v)
                elif key == 0x48:
                    entry.append(_signed(v))
                else:
                    exits.append(_signed(v))
            elif key in (0x4A, 0x52):  # packed entry/exit lanes
                length, pos = _varint(buf, pos)
                (entry if key == 0x4A else exits).extend(self._packed_varints(pos, pos + length))
                pos += length
            elif key in (0x5A, 0x62, 0x6A, 0x72):  # neighbours, boundaries: not decoded
                length = buf[pos]
                if length < 0x80:
                    pos += 1 + length
                else:
                    length, pos = _varint(buf, pos)
                    pos += length
            else:
                raise _NonCanonical(f"LaneCenter key {key}")
        if pos != stop:
            raise _NonCanonical("LaneCenter overrun")
        return type_code, limit, interp, npoints, entry, exits

    def _typed_polyline(self, start: int, stop: int) -> tuple[int, int]:
        buf = self.buf
        type_code, npoints, pos = 0, 0, start
        while pos < stop:
            if buf[pos] == 0x12:
                n, pos = self._points(pos, stop, 0x12)
                npoints += n
            elif buf[pos] == 0x08:
                type_code, pos = _varint(buf, pos + 1)
            else:
                raise _NonCanonical("RoadLine/RoadEdge field")
        if pos != stop:
            raise _NonCanonical("RoadLine/RoadEdge overrun")
        return type_code, npoints

    def _polygon(self, start: int, stop: int) -> int:
        npoints, pos = 0, start
        while pos < stop:
            if self.buf[pos] != 0x0A:
                raise _NonCanonical("polygon field")
            n, pos = self._points(pos, stop, 0x0A)
            npoints += n
        return npoints

    def _stop_sign(self, start: int, stop: int) -> tuple[int, list[int]]:
        buf = self.buf
        lanes: list[int] = []
        npoints, pos = 0, start
        while pos < stop:
            if buf[pos] == 0x12:  # position: one MapPoint, laid out like a polyline point
                if npoints:
                    raise _NonCanonical("two stop-sign positions")
                npoints, pos = self._points(pos, stop, 0x12)
                if npoints != 1:
                    raise _NonCanonical("two stop-sign positions")
            elif buf[pos] == 0x08:
                v, pos = _varint(buf, pos + 1)
                lanes.append(_signed(v))
            elif buf[pos] == 0x0A:  # packed lanes
                length, pos = _varint(buf, pos + 1)
                lanes.extend(self._packed_varints(pos, pos + length))
                pos += length
            else:
                raise _NonCanonical("StopSign field")
        if pos != stop:
            raise _NonCanonical("StopSign overrun")
        return npoints, lanes

    def _features(self) -> MapFeatures:
        cols = list(zip(*self.features)) if self.features else [[] for _ in range(9)]
        ids, kinds, types, limits, interp, npoints, entry, exits, stop_lanes = cols
        blocks = self.point_runs.gather(self.arr, _POINT_STRIDE, _POINT_LAYOUT)
        points = np.stack([_column(blocks, 3, "<f8"), _column(blocks, 12, "<f8"),
                           _column(blocks, 21, "<f8")], axis=1) if len(blocks) else \
            np.zeros((0, 3), np.float64)
        return _make_features(ids, kinds, types, limits, interp, points, npoints, entry,
                              exits, stop_lanes)

    # -- traffic signals -----------------------------------------------------------------
    def _signals(self, spans: list[tuple[int, int]]) -> TrafficSignals:
        """Lane states, found as runs of equal-size records (lane ids of equal varint size).

        A canonical TrafficSignalLaneState is `08 <lane varint, v bytes> 10 <state> 1a 1b
        <MapPoint>`: 32 + v bytes behind `0a <length>`.
        """
        if not self.with_map:
            spans, num_steps = [], len(spans)
        else:
            num_steps = len(spans)
        runs = {v: _Runs() for v in _SIGNAL_VARINT_SIZES}
        where: list[tuple[int, int, int]] = []  # (varint size, step, count) per run, in order
        for t, (s, e) in enumerate(spans):
            pos = s
            while pos < e:
                m = _SIGNAL_RUN.match(self.buf, pos, e)
                if m is None:
                    raise _NonCanonical("TrafficSignalLaneState layout")
                v = self.buf[pos + 1] - 32
                n = (m.end() - pos) // (34 + v)
                runs[v].add(pos, n)
                where.append((v, t, n))
                pos = m.end()
        parts = {v: self._signal_columns(runs[v], v) for v in _SIGNAL_VARINT_SIZES}
        taken = dict.fromkeys(_SIGNAL_VARINT_SIZES, 0)
        step, lane, state, stop = [], [], [], []
        for v, t, n in where:  # back to record order
            k = taken[v]
            lanes, states, points = parts[v]
            step.append(np.full(n, t, np.int32))
            lane.append(lanes[k:k + n])
            state.append(states[k:k + n])
            stop.append(points[k:k + n])
            taken[v] = k + n
        if not where:
            return TrafficSignals(step=np.zeros(0, np.int32), lane=np.zeros(0, np.int64),
                                  state=np.zeros(0, np.int8),
                                  stop_point=np.zeros((0, 3), np.float64),
                                  num_steps=num_steps)
        return TrafficSignals(step=np.concatenate(step), lane=np.concatenate(lane),
                              state=np.concatenate(state), stop_point=np.concatenate(stop),
                              num_steps=num_steps)

    def _signal_columns(self, runs: _Runs, v: int):
        layout = ((2, 0x08), (3 + v, 0x10), (5 + v, 0x1A), (6 + v, 0x1B), (7 + v, 0x09),
                  (16 + v, 0x11), (25 + v, 0x19))
        blocks = runs.gather(self.arr, 34 + v, layout)
        lane = np.zeros(len(blocks), np.int64)
        for k in range(v):  # little-endian base-128 varint of v bytes
            byte = blocks[:, 3 + k].astype(np.int64)
            if np.any((byte >= 0x80) != (k < v - 1)):
                raise _NonCanonical("lane id varint")
            lane |= (byte & 0x7F) << (7 * k)
        state = blocks[:, 4 + v]
        if np.any(state >= 0x80):
            raise _NonCanonical("signal state")
        points = np.stack([_column(blocks, 8 + v, "<f8"), _column(blocks, 17 + v, "<f8"),
                           _column(blocks, 26 + v, "<f8")], axis=1)
        return lane, state.astype(np.int8), points


# Lane ids below 2**21 (WOMD's are a few thousand): 1-3 byte varints.
_SIGNAL_VARINT_SIZES = (1, 2, 3)
_SIGNAL_RUN = re.compile(b"|".join(rb"(?:\x0a%s.{%d})+" % (re.escape(bytes([32 + v])), 32 + v)
                                   for v in _SIGNAL_VARINT_SIZES), re.DOTALL)


def _run_positions(runs: list[tuple[int, int, int]]) -> tuple[np.ndarray, np.ndarray]:
    """(track index, step index) of every record of runs given as (track, first step, count)."""
    r = np.asarray(runs, np.int64).reshape(-1, 3)
    counts = r[:, 2]
    run_of = np.repeat(np.arange(len(r)), counts)
    k = np.arange(int(counts.sum())) - _offsets(counts)[:-1][run_of]
    return r[run_of, 0], r[run_of, 1] + k


def decode_scenario(data: bytes, *, path: str = "<bytes>", offset: int | None = None,
                    record_index: int | None = None, with_map: bool = True) -> Scenario:
    """Decode one serialised Scenario.

    Args:
        with_map: False skips what curation does not need (map points, lane attributes and
            signal states are not read; benchmarks/bench_stages.py measures curate with it):
            map features then carry only their ids and kinds, with no points, and there are
            no signal states. Tracks and everything else are decoded in full.
    Raises:
        DecodeError: the bytes are not a Scenario (naming path, record and offset): they do
            not parse, or they are empty or parse to a message without a scenario_id (every
            WOMD Scenario has one; other protobufs, e.g. WOMD's tf.Example shards, and
            garbage that happens to parse have none).
    """
    if not data:
        raise DecodeError(path, "empty record (0 bytes): not a Scenario", offset, record_index)
    try:
        scenario = _FastDecoder(data, with_map).decode()
    except (_NonCanonical, IndexError, struct.error, UnicodeDecodeError, ValueError):
        try:
            msg = pb.Scenario.FromString(data)
        except _PbDecodeError as e:
            raise DecodeError(path, f"not a Scenario protobuf ({e})", offset,
                              record_index) from None
        scenario = scenario_from_proto(msg)
    if not scenario.scenario_id:
        raise DecodeError(path, f"not a Scenario: {len(data)} bytes that parse to a message "
                          f"without a scenario_id", offset, record_index)
    return scenario
