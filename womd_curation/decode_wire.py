"""The fast decoder: Scenario wire bytes -> `womd_curation.scenario.Scenario`, compiled.

`decode_wire(data)` walks the protobuf wire format of a serialised Scenario in one
JIT-compiled pass (numba; no compiler is needed at install time) and writes every value
straight into preallocated arrays. It reads each field where its tag says it is, so the
layout is learned from every record rather than assumed: any field order, fields omitted
at their defaults, unknown fields (skipped, as protobuf skips them), repeated scalars packed
or not, several occurrences of an optional field (the last wins) or of a sub-message (they
merge) all decode at the same speed, and to the same values as the reference decoder
(`womd_curation.decode_reference`, the judge in tests/test_decode*.py).

The walk writes into per-thread buffers large enough for any record of its size and says
how much of each it used; that part is copied out. Doubles and floats are assembled from their
little-endian bytes as integers and reinterpreted as float64 / float32 by numpy at the end,
so the values are the stored bits.

It declines (raises `NotGatherable`) what protobuf does not treat as plain values: bytes that
do not parse (truncated, overrunning, group wire types, field number 0, varints over 10
bytes), enum values outside their closed proto2 enum, two different members of a MapFeature's
`feature_data` oneof, a scenario_id that is not UTF-8. `womd_curation.decode.decode_scenario`
then takes the reference path (and counts it).
"""

from __future__ import annotations

import threading

import numpy as np

from womd_curation.decode_reference import _empty_tracks, _offsets
from womd_curation.scenario import FeatureKind, MapFeatures, Scenario, Tracks, TrafficSignals
from womd_curation.wire_walk import (CURRENT, ID_END, ID_START, NDYN, NENTRY, NEXIT, NFEAT, NOOI,
                                     NPT, NSC, NSIG, NSTATE, NSTOPL, NTRACK, NTS, NTTP, SDC,
                                     STATUS, walk)


class NotGatherable(Exception):
    """The wire decoder declines this record; the reference path decodes it."""


def _buffers(n: int) -> tuple[np.ndarray, ...]:
    """Output arrays (the walk's argument order) large enough for any record of n bytes: a
    repeated message or packed varint takes at least 1-2 bytes."""
    half = n // 2 + 1
    return (np.empty(n // 8 + 1, np.int64), np.empty((half, 3), np.int64),
            np.empty((3, half), np.int64), np.empty((6, half), np.uint32),
            np.empty(half, np.uint8), np.empty((half, 2), np.int64),
            np.empty(n + 1, np.int64), np.empty((half, 9), np.int64),
            np.empty((half, 3), np.int64), np.empty(n + 1, np.int64),
            np.empty(n + 1, np.int64), np.empty(n + 1, np.int64),
            np.empty((half, 3), np.int64), np.empty((half, 3), np.int64))


_SCRATCH = threading.local()


def _scratch(n: int) -> tuple[np.ndarray, ...]:
    """This thread's output buffers, grown to fit n bytes. Reused from record to record: fresh
    ones would cost a page fault per 4 KiB written (~30% of a decode); what the walk wrote is
    copied out at exact size."""
    held = getattr(_SCRATCH, "buffers", None)
    if held is None or held[0] < n:
        held = (max(n, 2 * 2**20), _buffers(max(n, 2 * 2**20)))
        _SCRATCH.buffers = held
    return held[1]


def decode_wire(data: bytes, with_map: bool = True) -> Scenario:
    """Decode one serialised Scenario (see the module docstring; `with_map` as in
    `womd_curation.decode.decode_scenario`). Raises NotGatherable where it declines."""
    buf = np.frombuffer(data, np.uint8)
    sc = np.zeros(NSC, np.int64)
    out = _scratch(len(data))
    walk(buf, with_map, True, sc, *out)
    if sc[STATUS]:
        raise NotGatherable(int(sc[STATUS]))
    (stamps, tracks, st64, st32, st8, ttp, ooi, feats, pts, entry, exits, stopl, sigi,
     sigp) = out
    nst, npt, nsig = sc[NSTATE], sc[NPT], sc[NSIG]
    stamps, tracks, ttp, ooi = (stamps[:sc[NTS]].copy(), tracks[:sc[NTRACK]].copy(),
                                ttp[:sc[NTTP]].copy(), ooi[:sc[NOOI]].copy())
    st64, st32, st8 = st64[:, :nst].copy(), st32[:, :nst].copy(), st8[:nst].copy()
    feats, pts, sigi, sigp = (feats[:sc[NFEAT]].copy(), pts[:npt].copy(), sigi[:nsig].copy(),
                              sigp[:nsig].copy())
    entry, exits, stopl = (entry[:sc[NENTRY]].copy(), exits[:sc[NEXIT]].copy(),
                           stopl[:sc[NSTOPL]].copy())
    try:
        scenario_id = data[sc[ID_START]:sc[ID_END]].decode("utf-8")
    except UnicodeDecodeError:
        raise NotGatherable("scenario_id is not UTF-8") from None
    timestamps = stamps.view(np.float64)
    return Scenario(
        scenario_id=scenario_id,
        timestamps_seconds=timestamps,
        current_time_index=int(np.int32(sc[CURRENT])),
        sdc_track_index=int(np.int32(sc[SDC])),
        tracks=_tracks(tracks, st64, st32, st8, len(timestamps)),
        tracks_to_predict=ttp[:, 0].astype(np.int32),
        tracks_to_predict_difficulty=ttp[:, 1].astype(np.int8),
        objects_of_interest=ooi.astype(np.int32),
        map_features=_features(feats, pts, entry, exits, stopl, with_map),
        signals=TrafficSignals(step=sigi[:, 0].astype(np.int32), lane=sigi[:, 1].copy(),
                               state=sigi[:, 2].astype(np.int8),
                               stop_point=sigp.view(np.float64), num_steps=int(sc[NDYN])),
    )


_STATE_F64 = ("x", "y", "z")
_STATE_F32 = ("length", "width", "height", "heading", "velocity_x", "velocity_y")


def _tracks(tracks: np.ndarray, st64: np.ndarray, st32: np.ndarray, st8: np.ndarray,
            num_timestamps: int) -> Tracks:
    """(T, S) arrays from the states in record order (track-major, `tracks[:, 2]` each)."""
    num_states = tracks[:, 2].astype(np.int32)
    n = len(num_states)
    steps = max(int(num_states.max(initial=0)), num_timestamps)
    f64, f32 = st64.view(np.float64), st32.view(np.float32)
    if n and np.all(num_states == steps):  # every track has every step: no copy
        out = {name: f64[k].reshape(n, steps) for k, name in enumerate(_STATE_F64)}
        out |= {name: f32[k].reshape(n, steps) for k, name in enumerate(_STATE_F32)}
        out["valid"] = st8.view(bool).reshape(n, steps)
    else:
        out = _empty_tracks(n, steps)
        track_of = np.repeat(np.arange(n), num_states)
        step_of = np.arange(len(track_of)) - _offsets(num_states)[:-1][track_of]
        for k, name in enumerate(_STATE_F64):
            out[name][track_of, step_of] = f64[k]
        for k, name in enumerate(_STATE_F32):
            out[name][track_of, step_of] = f32[k]
        out["valid"][track_of, step_of] = st8.view(bool)
    return Tracks(object_id=tracks[:, 0].astype(np.int32),
                  object_type=tracks[:, 1].astype(np.int8), num_states=num_states, **out)


def _features(feats, pts, entry, exits, stopl, with_map: bool) -> MapFeatures:
    """MapFeatures from the walk's per-feature rows [id, kind, type, speed-limit bits,
    interpolating, points, entry lanes, exit lanes, stop-sign lanes]."""
    limits = feats[:, 3].view(np.float64).copy()
    limits[(feats[:, 1] != FeatureKind.LANE) | (not with_map)] = np.nan
    return MapFeatures(
        feature_id=feats[:, 0].copy(), kind=feats[:, 1].astype(np.int8),
        type_code=feats[:, 2].astype(np.int8), speed_limit_mph=limits,
        interpolating=feats[:, 4].astype(bool), point_offsets=_offsets(feats[:, 5]),
        points=pts.view(np.float64), entry_offsets=_offsets(feats[:, 6]), entry_lanes=entry,
        exit_offsets=_offsets(feats[:, 7]), exit_lanes=exits,
        stop_sign_lane_offsets=_offsets(feats[:, 8]), stop_sign_lanes=stopl)
