"""The real sample re-encoded as other writers lay it out decodes on the fast path to the
official decoding's values; a tf.Example record is named as such."""

from __future__ import annotations

import struct

import pytest

from _reencode import parse, reencode, tf_example
from test_decode import assert_same
from womd_curation.decode import DecodeTally, decode_scenario, scenario_from_proto
from womd_curation.decode_wire import decode_wire
from womd_curation.errors import DecodeError
from womd_curation.proto import scenario_pb2 as pb

ENCODINGS = {
    "reversed field order": dict(reverse=True),
    "defaults dropped": dict(drop_defaults=True),
    "unknown fields": dict(unknown=True),
    "repeated scalars packed": dict(packed=True),
    "repeated scalars unpacked": dict(packed=False),
    "all at once": dict(reverse=True, drop_defaults=True, unknown=True, packed=True),
}


@pytest.fixture(scope="module")
def schema():
    """The official Scenario class where installed (the judge), else ours."""
    try:
        from waymo_open_dataset.protos import scenario_pb2
    except ImportError:
        return pb.Scenario
    return scenario_pb2.Scenario


@pytest.mark.parametrize("name", ENCODINGS)
def test_reencoded_real_sample_decodes_on_the_fast_path_to_the_official_values(
        name, real_record_bytes, schema):
    data = reencode(real_record_bytes, pb.Scenario.DESCRIPTOR, **ENCODINGS[name])
    assert data != real_record_bytes
    official = schema.FromString(data)
    expected = scenario_from_proto(official)
    # the same values as the canonical encoding (presence and unknown fields aside)
    assert_same(expected, scenario_from_proto(schema.FromString(real_record_bytes)))
    assert_same(decode_wire(data), expected)  # no fallback
    tally = DecodeTally()
    assert_same(decode_scenario(data, tally=tally), expected)
    assert tally == DecodeTally(fast=1, reference=0)
    lite = decode_wire(data, with_map=False)
    assert_same(lite.tracks, expected.tracks)


def test_the_encodings_differ_as_named(real_record_bytes):
    d = pb.Scenario.DESCRIPTOR
    first = [n for n, _, _ in parse(real_record_bytes)]
    rev = [n for n, _, _ in parse(reencode(real_record_bytes, d, reverse=True))]
    assert rev == sorted(first, reverse=True) != first
    assert len(reencode(real_record_bytes, d, drop_defaults=True)) < len(real_record_bytes)
    packed = parse(reencode(real_record_bytes, d, packed=True))
    assert [w for n, w, _ in packed if n == 1] == [2]  # 91 timestamps in one packed field
    unpacked = parse(reencode(real_record_bytes, d, packed=False))
    assert [w for n, w, _ in unpacked if n == 1] == [1] * 91


def test_unknown_enum_value_and_two_oneof_members_take_the_reference_path():
    s = pb.Scenario(scenario_id="e")
    s.tracks.add(id=1, object_type=1).states.add(center_x=1.0, valid=True)
    data = s.SerializeToString()
    tally = DecodeTally()
    # object_type 9 is not a Track.ObjectType: protobuf keeps it as an unknown field
    odd = data.replace(b"\x10\x01", b"\x10\x09")
    got = decode_scenario(odd, tally=tally)
    assert_same(got, scenario_from_proto(pb.Scenario.FromString(odd)))
    f = pb.Scenario(scenario_id="f")
    f.map_features.add(id=1).lane.polyline.add(x=1.0)
    road_edge = pb.MapFeature(road_edge=pb.RoadEdge(type=1)).SerializeToString()
    feature = f.map_features[0].SerializeToString() + road_edge  # a second oneof member
    two = pb.Scenario(scenario_id="f").SerializeToString() + b"\x42" + bytes([len(feature)]) \
        + feature
    assert_same(decode_scenario(two, tally=tally),
                scenario_from_proto(pb.Scenario.FromString(two)))
    assert tally == DecodeTally(fast=0, reference=2)


def test_fields_repeated_or_merged_follow_protobuf(real_record_bytes):
    # an optional scalar given twice: the last wins; a sub-message given twice: they merge
    s = pb.Scenario(scenario_id="m", current_time_index=3)
    stop = s.map_features.add(id=4).stop_sign
    stop.position.x = 1.0
    data = s.SerializeToString() + b"\x50\x07"  # current_time_index = 7 again, later
    feature = pb.MapFeature(stop_sign=pb.StopSign(position=pb.MapPoint(y=2.0), lane=[5]))
    body = feature.SerializeToString()
    data += b"\x42" + bytes([len(body)]) + body
    merged = pb.Scenario.FromString(data)
    assert merged.current_time_index == 7
    got = decode_wire(data)
    assert_same(got, scenario_from_proto(merged))


def test_a_womd_tf_example_record_is_named_with_the_format_to_use():
    record = tf_example({"scenario/id": ["637f20cafde22ff8"], "state/x": [1.0, 2.0],
                         "roadgraph_samples/xyz": [0.5, 1.5, 2.5], "state/id": [7, 8]})
    with pytest.raises(DecodeError) as e:
        decode_scenario(record, path="x.tfrecord", offset=0, record_index=0)
    msg = str(e.value)
    assert "\n" not in msg and msg.startswith("x.tfrecord record 0 at byte 0: ")
    assert "tf.Example" in msg and "scenario shards" in msg and "'scenario/id'" in msg
    with pytest.raises(Exception):
        pb.Scenario.FromString(record)  # what the user saw before: "Wire format was corrupt"
    other = tf_example({"image/encoded": ["abc"]})
    with pytest.raises(DecodeError, match=r"a tf\.Example record .*'image/encoded'"):
        decode_scenario(other)


def _ld(key: int, body: bytes) -> bytes:
    return bytes([key, len(body)]) + body


def test_learned_layouts_check_value_lengths_not_only_key_bytes():
    """Two object states of one length with key bytes at the same offsets but other fields:
    the second must not be read by the first one's layout (multi-byte varints, unknown fields)."""
    x = struct.pack("<d", 12.5)
    a = b"\x58\x81\x00" + b"\x60\x00" + b"\x11" + x  # valid=1 as a 2-byte varint, unknown 12
    b = b"\x58\x81\x80\x60" + b"\x08\x11" + b"\x68\x00" * 4  # same keys at 0, 3, 5; 14 bytes
    c = b"\xf8\x06\x96\x01" + b"\x11" + x + b"\x58\x01"  # a 2-byte key, unknown field 111
    assert len(a) == len(b) == 14
    track = _ld(0x1A, a) + _ld(0x1A, b) + _ld(0x1A, a) + _ld(0x1A, b) + _ld(0x1A, c) * 3
    data = _ld(0x2A, b"id") + _ld(0x12, b"\x08\x07" + track)
    expected = scenario_from_proto(pb.Scenario.FromString(data))
    assert list(expected.tracks.x[0]) == [12.5, 0.0, 12.5, 0.0, 12.5, 12.5, 12.5]
    assert_same(decode_wire(data), expected)


def test_a_run_of_states_switching_between_layouts_of_one_length():
    """States of one length whose layouts differ after the first field: the run's plan reads
    the first field, declines the rest, and the state is read again, to the reference values."""
    a = b"\x11" + struct.pack("<d", 1.0) + b"\x19" + struct.pack("<d", 2.0)  # x, y
    b = b"\x11" + struct.pack("<d", 3.0) + b"\x21" + struct.pack("<d", 4.0)  # x, z
    track = b"".join(_ld(0x1A, s) for s in (a, a, b, b, a, b))  # 122 bytes
    data = _ld(0x2A, b"id") + _ld(0x12, b"\x08\x07" + track)
    expected = scenario_from_proto(pb.Scenario.FromString(data))
    assert list(expected.tracks.y[0]) == [2.0, 2.0, 0.0, 0.0, 2.0, 0.0]
    assert_same(decode_wire(data), expected)


def _shuffled_state(rng, values, orders) -> bytes:
    """One ObjectState with its fields in one of `orders` (permutations of the ten, some
    left out), the values drawn from `values`."""
    order = orders[rng.integers(len(orders))]
    out = b""
    for k in order:
        if k < 3:
            out += bytes([0x11 + 8 * k]) + struct.pack("<d", values[k])
        elif k < 9:
            out += bytes([0x2D + 8 * (k - 3)]) + struct.pack("<f", values[k])
        else:
            out += b"\x58" + bytes([int(values[k]) & 1])
    return out


def test_runs_of_states_and_points_in_many_field_orders_read_the_reference_values():
    """States and map points in runs whose field order changes from message to message (more
    orders than the walk keeps layouts of, some of one length, fields left out): every value
    as the reference decoder reads it."""
    import numpy as np

    rng = np.random.default_rng(7)
    orders = [list(rng.permutation(10)) for _ in range(5)] + [list(range(9, -1, -1))]
    orders += [[k for k in o if k != 2] for o in orders[:2]]  # no z: a shorter layout
    # the floats swapped among their places: every other key where it was
    floats = iter([k for k in orders[0] if 3 <= k < 9][::-1])
    orders.append([next(floats) if 3 <= k < 9 else k for k in orders[0]])
    tracks = b""
    for track_id in range(3):
        states = b"".join(_ld(0x1A, _shuffled_state(rng, rng.normal(size=10) * 50, orders))
                          for _ in range(40))
        tracks += _ld(0x12, b"\x08" + bytes([track_id + 1]) + states) if len(states) < 128 \
            else b"\x12" + _varint_bytes(len(states) + 2) + b"\x08" + bytes([track_id + 1]) + states
    point_orders = [(0, 1, 2), (2, 1, 0), (1, 0, 2), (2, 0, 1), (0, 2, 1), (1, 2, 0), (0, 1)]
    points = b""
    for _ in range(60):
        order = point_orders[rng.integers(len(point_orders))]
        xyz = rng.normal(size=3) * 100
        points += _ld(0x42, b"".join(bytes([0x09 + 8 * k]) + struct.pack("<d", xyz[k])
                                     for k in order))
    feature = b"\x08\x05" + b"\x1a" + _varint_bytes(len(points)) + points  # a lane
    data = (_ld(0x2A, b"id") + tracks + b"\x42" + _varint_bytes(len(feature)) + feature)
    expected = scenario_from_proto(pb.Scenario.FromString(data))
    assert expected.tracks.x.shape == (3, 40) and len(expected.map_features.points) == 60
    assert_same(decode_wire(data), expected)


def _varint_bytes(n: int) -> bytes:
    out = bytearray()
    while n >= 0x80:
        out.append(n & 0x7F | 0x80)
        n >>= 7
    return bytes(out + bytes([n]))
