"""Decoding: conformance with the official schema on real data, and fast path == reference."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from womd_curation.decode import decode_scenario, scenario_from_proto
from womd_curation.decode_wire import decode_wire
from womd_curation.errors import DecodeError
from womd_curation.proto import scenario_pb2 as pb
from womd_curation.scenario import FeatureKind


def assert_same(a, b, name="scenario"):
    """Field-by-field equality of two decoded records (dtypes, shapes, values, NaN == NaN)."""
    if dataclasses.is_dataclass(a):
        for f in dataclasses.fields(a):
            assert_same(getattr(a, f.name), getattr(b, f.name), f"{name}.{f.name}")
    elif isinstance(a, np.ndarray):
        assert a.dtype == b.dtype, (name, a.dtype, b.dtype)
        assert a.shape == b.shape, (name, a.shape, b.shape)
        assert np.array_equal(a, b, equal_nan=True), name
    else:
        assert a == b, (name, a, b)


@pytest.fixture(scope="module")
def official(real_record_bytes):
    scenario_pb2 = pytest.importorskip(
        "waymo_open_dataset.protos.scenario_pb2",
        reason="official schema absent: pip install --no-deps waymo-open-dataset-tf-2-12-0")
    return scenario_pb2.Scenario.FromString(real_record_bytes)


def test_real_sample_matches_official_schema_value_for_value(real_record_bytes, official):
    ours = decode_wire(real_record_bytes)  # the fast path itself, no fallback
    assert ours.scenario_id == official.scenario_id == "637f20cafde22ff8"
    assert ours.current_time_index == official.current_time_index == 10
    assert ours.sdc_track_index == official.sdc_track_index == 82
    np.testing.assert_array_equal(ours.timestamps_seconds, list(official.timestamps_seconds))
    # every track state
    t = ours.tracks
    assert t.num_tracks == len(official.tracks) == 83
    for i, track in enumerate(official.tracks):
        assert t.object_id[i] == track.id and t.object_type[i] == track.object_type
        assert t.num_states[i] == len(track.states) == 91
        for name, field in (("x", "center_x"), ("y", "center_y"), ("z", "center_z"),
                            ("length", "length"), ("width", "width"), ("height", "height"),
                            ("heading", "heading"), ("velocity_x", "velocity_x"),
                            ("velocity_y", "velocity_y"), ("valid", "valid")):
            expected = np.array([getattr(s, field) for s in track.states],
                                dtype=getattr(t, name).dtype)
            np.testing.assert_array_equal(getattr(t, name)[i], expected, err_msg=f"{i}.{name}")
    # every map point, feature by feature
    m = ours.map_features
    assert m.num_features == len(official.map_features) == 301
    counts = {}
    for i, f in enumerate(official.map_features):
        which = f.WhichOneof("feature_data")
        counts[which] = counts.get(which, 0) + 1
        data = getattr(f, which)
        assert m.feature_id[i] == f.id
        assert FeatureKind(m.kind[i]).name.lower() == which
        if which == "stop_sign":
            pts = [(data.position.x, data.position.y, data.position.z)]
            assert list(m.stop_sign_lanes[m.stop_sign_lane_offsets[i]:m.stop_sign_lane_offsets[i + 1]]) == list(data.lane)
        else:
            seq = data.polyline if which in ("lane", "road_line", "road_edge") else data.polygon
            pts = [(p.x, p.y, p.z) for p in seq]
        np.testing.assert_array_equal(m.points_of(i), np.array(pts).reshape(-1, 3))
        if which == "lane":
            assert m.type_code[i] == data.type and m.speed_limit_mph[i] == data.speed_limit_mph
            assert m.interpolating[i] == data.interpolating
            assert list(m.entry_lanes[m.entry_offsets[i]:m.entry_offsets[i + 1]]) == list(data.entry_lanes)
            assert list(m.exit_lanes[m.exit_offsets[i]:m.exit_offsets[i + 1]]) == list(data.exit_lanes)
        elif which in ("road_line", "road_edge"):
            assert m.type_code[i] == data.type
    assert counts == {"lane": 199, "road_line": 59, "road_edge": 28, "stop_sign": 8,
                      "crosswalk": 4, "speed_bump": 3}
    assert len(m.points) == 19628 + 8  # polyline/polygon points + the 8 stop-sign positions
    # every dynamic state
    s = ours.signals
    assert s.num_steps == len(official.dynamic_map_states) == 91
    expected = [(t, ls.lane, ls.state, ls.stop_point.x, ls.stop_point.y, ls.stop_point.z)
                for t, d in enumerate(official.dynamic_map_states) for ls in d.lane_states]
    got = list(zip(s.step.tolist(), s.lane.tolist(), s.state.tolist(),
                   *s.stop_point.T.tolist()))
    assert got == expected
    assert ours.tracks_to_predict.tolist() == [r.track_index for r in official.tracks_to_predict] == [72, 43, 42]
    assert ours.tracks_to_predict_difficulty.tolist() == [r.difficulty for r in official.tracks_to_predict]
    assert ours.objects_of_interest.tolist() == list(official.objects_of_interest)
    # and the reference decoder reads the official message to the same record
    assert_same(scenario_from_proto(official), ours)


def test_real_sample_fast_equals_reference(real_record_bytes):
    fast = decode_scenario(real_record_bytes)
    assert_same(fast, scenario_from_proto(pb.Scenario.FromString(real_record_bytes)))
    # measured facts of this record (shared/womd_samples/README.md)
    t = fast.tracks
    sdc = fast.sdc_track_index
    xy = t.positions()[sdc][t.valid[sdc]]
    assert np.linalg.norm(xy[-1] - xy[0]) < 1e-3
    assert t.valid[42].all() and t.valid[43].sum() == 79
    assert (t.heading[t.valid] > np.pi).any()  # unwrapped headings, as stored
    w = t.wrapped_heading()
    assert (w >= -np.pi).all() and (w < np.pi).all()


def _odd_scenario() -> pb.Scenario:
    """A Scenario whose encoding departs from the fast path's layouts in many ways."""
    s = pb.Scenario(scenario_id="odd", current_time_index=3, sdc_track_index=-1)
    s.timestamps_seconds.extend([0.0, 0.1, 0.2, 0.3])
    a = s.tracks.add(id=-7, object_type=2)
    a.states.add(center_x=1.5, center_y=2.0, valid=True)        # fields missing
    a.states.add(center_z=-1.0, valid=False)                    # canonical invalid
    a.states.add(center_x=1.0, center_y=1.0, center_z=0.0, length=1.0, width=1.0, height=1.0,
                 heading=7.0, velocity_x=0.5, velocity_y=0.0, valid=True)  # canonical valid
    b = s.tracks.add(id=3, object_type=1)
    for k in range(6):  # more states than timestamps
        b.states.add(center_x=k, center_y=0.0, center_z=0.0, length=4.5, width=2.0, height=1.5,
                     heading=0.0, velocity_x=1.0, velocity_y=0.0, valid=k != 2)
    lane = s.map_features.add(id=1 << 40).lane
    lane.speed_limit_mph = 25.0
    lane.type = 2
    lane.polyline.add(x=0.0, y=0.0, z=0.0)
    lane.polyline.add(x=1.0, y=0.0)                               # z missing
    lane.entry_lanes.extend([5, 1 << 33])
    lane.exit_lanes.append(-2)
    s.map_features.add(id=2).road_edge.polyline.add(x=3.0, y=4.0, z=5.0)
    s.map_features.add(id=3)                                      # no feature_data
    s.map_features.add(id=4).stop_sign.lane.extend([1, 2])        # no position
    s.map_features.add(id=5).crosswalk.polygon.add(x=1.0, y=1.0, z=1.0)
    d = s.dynamic_map_states.add()
    d.lane_states.add(lane=1 << 30, state=6)                      # no stop point, big lane id
    s.dynamic_map_states.add()
    s.tracks_to_predict.add(track_index=1, difficulty=2)
    s.objects_of_interest.extend([3, -7])
    return s


def test_unusual_encodings_fall_back_to_the_reference_path():
    msg = _odd_scenario()
    data = msg.SerializeToString()
    got = decode_scenario(data)
    assert_same(got, scenario_from_proto(msg))
    assert got.sdc_track_index == -1
    assert got.tracks.x.shape == (2, 6)          # padded to the longest track
    assert got.tracks.num_states.tolist() == [3, 6]
    assert not got.tracks.valid[0, 3:].any()
    assert got.map_features.kind.tolist() == [FeatureKind.LANE, FeatureKind.ROAD_EDGE,
                                              FeatureKind.UNSET, FeatureKind.STOP_SIGN,
                                              FeatureKind.CROSSWALK]
    assert got.map_features.num_points().tolist() == [2, 1, 0, 0, 1]
    assert got.map_features.entry_lanes.tolist() == [5, 1 << 33]
    assert got.signals.lane.tolist() == [1 << 30] and got.signals.num_steps == 2


def test_packed_repeated_fields_decode_like_unpacked():
    # proto2 parsers must accept packed encodings of repeated scalars (writers may use them).
    s = pb.Scenario(scenario_id="p")
    s.timestamps_seconds.extend([0.0, 0.1])
    packed = s.SerializeToString()
    tail = b"\x0a\x10" + np.array([0.5, 0.6]).tobytes()  # field 1, wire type 2
    got = decode_scenario(packed + tail)
    np.testing.assert_array_equal(got.timestamps_seconds, [0.0, 0.1, 0.5, 0.6])


@pytest.mark.parametrize("data", [b"\xff" * 7, b"\x12\x50short", b"\x0a\x05ab"])
def test_not_a_scenario_is_a_decode_error(data):
    with pytest.raises(DecodeError, match=r"f\.tfrecord record 4 at byte 99: not a Scenario"):
        decode_scenario(data, path="f.tfrecord", offset=99, record_index=4)


def test_empty_record_is_not_a_scenario():
    # b"" parses as a protobuf with every field at its default, but no WOMD Scenario is
    # empty: a zero-length record is a writer failure and is reported as corrupt.
    with pytest.raises(DecodeError, match="empty record"):
        decode_scenario(b"", path="s.tfrecord", offset=16, record_index=1)


def test_a_message_without_scenario_id_is_not_a_scenario():
    data = pb.Scenario(current_time_index=10, sdc_track_index=0).SerializeToString()
    assert decode_scenario(pb.Scenario(scenario_id="x").SerializeToString()).scenario_id == "x"
    with pytest.raises(DecodeError, match="without a scenario_id"):
        decode_scenario(data)


def test_decoding_without_the_map_keeps_tracks_ids_and_kinds(real_record_bytes):
    full = decode_scenario(real_record_bytes)
    lite = decode_scenario(real_record_bytes, with_map=False)
    assert_same(lite.tracks, full.tracks)
    assert lite.num_map_features == full.num_map_features == 301
    np.testing.assert_array_equal(lite.map_features.feature_id, full.map_features.feature_id)
    np.testing.assert_array_equal(lite.map_features.kind, full.map_features.kind)
    assert len(lite.map_features.points) == 0 and len(lite.signals.lane) == 0
    assert lite.signals.num_steps == 91


def test_fast_path_handles_negative_and_large_varints():
    s = pb.Scenario(scenario_id="v", current_time_index=1, sdc_track_index=-3)
    s.timestamps_seconds.extend([0.0, 0.1])
    for tid in (-7, 5, 300, 2**31 - 1):
        t = s.tracks.add(id=tid, object_type=1)
        t.states.add(center_x=1.0, center_y=2.0, center_z=3.0, length=4.0, width=2.0,
                     height=1.5, heading=-0.5, velocity_x=0.25, velocity_y=-0.25, valid=True)
        t.states.add(center_z=-1.0, valid=False)
    lane = s.map_features.add(id=2**40).lane
    lane.polyline.add(x=1.0, y=2.0, z=3.0)
    lane.entry_lanes.extend([-1, 2**35])
    s.dynamic_map_states.add().lane_states.add(lane=2**20, state=4).stop_point.CopyFrom(
        pb.MapPoint(x=1.0, y=2.0, z=3.0))
    data = s.SerializeToString()
    fast = decode_wire(data)  # no fallback
    assert_same(fast, scenario_from_proto(s))
    assert fast.tracks.object_id.tolist() == [-7, 5, 300, 2**31 - 1]
    assert fast.sdc_track_index == -3 and fast.signals.lane.tolist() == [2**20]
