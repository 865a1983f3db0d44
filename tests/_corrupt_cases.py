"""The damaged shards of the corrupt-input matrix (tests/test_reliability_corrupt.py): every
framing fault and every hostile scenario, each with what its records must become."""

from __future__ import annotations

import gzip
import math
import zlib
from dataclasses import dataclass, field

import numpy as np

from womd_curation.curation import CurationConfig, curate_scenario
from womd_curation.decode import decode_scenario
from womd_curation.proto import scenario_pb2 as pb
from womd_curation.synthetic import SyntheticConfig, make_scenario
from womd_curation.tfrecord import frame_record


SYNTH = SyntheticConfig(num_scenarios=12, num_shards=1, seed=21)


@dataclass
class Case:
    """One damaged shard: its bytes, what each record should become, the expected error.

    rows: per record read, in order: "kept", "corrupt", or a rejection reason.
    ids: per record read, the scenario_id it must carry (None for a corrupt record).
    error: (record index, byte offset, cause) of the first corrupt record, or None.
    """

    data: bytes
    rows: list[str]
    ids: list[str | None]
    error: tuple[int, int, str] | None = None
    gz: bool = False
    notes: dict = field(default_factory=dict)

    @property
    def file_name(self) -> str:
        return "x.tfrecord.gz" if self.gz else "x.tfrecord"


def kept_scenarios() -> list[pb.Scenario]:
    out = []
    for i in range(SYNTH.num_scenarios):
        m = make_scenario(SYNTH, i)
        rows = curate_scenario(decode_scenario(m.SerializeToString()), CurationConfig())
        if rows[0]["kept"]:
            out.append(m)
    assert len(out) >= 4
    return out


def _mutated(base: pb.Scenario, fn) -> pb.Scenario:
    m = pb.Scenario()
    m.CopyFrom(base)
    fn(m)
    return m


def _agent(m: pb.Scenario) -> int:
    """A non-ego track valid at the current step (an agent of the sample)."""
    cur = m.current_time_index
    return next(i for i, t in enumerate(m.tracks)
                if i != m.sdc_track_index and len(t.states) > cur and t.states[cur].valid)


def scenario_cases(base: pb.Scenario) -> dict[str, tuple[pb.Scenario, str]]:
    """Valid records with hostile content, and the row each must give."""
    sdc = base.sdc_track_index
    nan, inf = float("nan"), float("inf")

    def ego_states(fn):
        def f(m):
            fn(m.tracks[m.sdc_track_index])
        return f

    def others(fn):
        def f(m):
            for i, t in enumerate(m.tracks):
                if i != m.sdc_track_index:
                    fn(t)
        return f

    def set_all(attr, value):
        def f(t):
            for s in t.states:
                setattr(s, attr, value)
        return f

    def more_states(t):
        for _ in range(4):
            t.states.add().CopyFrom(t.states[-1])

    def headings(m):  # WOMD v1.3.0 stores unwrapped headings (upstream #973)
        for t in m.tracks:
            for j, s in enumerate(t.states):
                s.heading = s.heading + 2 * math.pi * (1, -2, 3)[j % 3]

    def one_point_lanes(m):
        for f in m.map_features:
            if f.HasField("lane"):
                del f.lane.polyline[1:]

    def bad_map_points(m):
        lanes = [f for f in m.map_features if f.HasField("lane")]
        lanes[0].lane.polyline[0].x = nan
        lanes[1].lane.polyline[-1].y = inf
        lanes[2].lane.polyline[1].x = 1e39  # finite, but no coordinate
        for p in lanes[3].lane.polyline:
            p.x += 5e8

    def ego_glitch(value):
        def f(m):
            m.tracks[m.sdc_track_index].states[40].center_x = value
        return f

    def ego_bad_invalid_state(m):
        s = m.tracks[m.sdc_track_index].states[90]
        s.valid, s.center_x, s.center_y = False, nan, inf

    return {
        "no_tracks": (_mutated(base, lambda m: m.ClearField("tracks")), "ego_missing"),
        "sdc_index_out_of_range": (_mutated(base, lambda m: setattr(
            m, "sdc_track_index", len(m.tracks) + 5)), "ego_missing"),
        "sdc_index_negative": (_mutated(base, lambda m: setattr(m, "sdc_track_index", -1)),
                               "ego_missing"),
        "ego_fewer_than_91_states": (_mutated(base, ego_states(
            lambda t: t.states.__delitem__(slice(60, None)))), "malformed_track"),
        "ego_more_than_91_states": (_mutated(base, ego_states(more_states)), "malformed_track"),
        "others_fewer_than_91_states": (_mutated(base, others(
            lambda t: t.states.__delitem__(slice(30, None)))), "kept"),
        "others_more_than_91_states": (_mutated(base, others(more_states)), "kept"),
        "ego_nan_position": (_mutated(base, ego_glitch(nan)), "malformed_track"),
        "ego_inf_position": (_mutated(base, ego_glitch(-inf)), "malformed_track"),
        "ego_huge_finite_position": (_mutated(base, ego_glitch(1e39)), "malformed_track"),
        "ego_nan_heading": (_mutated(base, ego_states(set_all("heading", nan))),
                            "malformed_track"),
        "ego_nan_in_invalid_states_only": (_mutated(base, ego_bad_invalid_state), "kept"),
        "others_nan_inf_states": (_mutated(base, others(lambda t: [
            (setattr(s, "center_x", nan), setattr(s, "heading", inf),
             setattr(s, "velocity_y", nan)) for s in t.states])), "kept"),
        "headings_outside_pi": (_mutated(base, headings), "kept"),
        "duplicate_object_ids": (_mutated(base, lambda m: [setattr(t, "id", 7)
                                                           for t in m.tracks]), "kept"),
        "zero_map_features": (_mutated(base, lambda m: m.ClearField("map_features")), "kept"),
        "lanes_with_a_single_point": (_mutated(base, one_point_lanes), "kept"),
        "nan_inf_and_huge_map_points": (_mutated(base, bad_map_points), "kept"),
        "ego_not_valid_at_current": (_mutated(base, lambda m: setattr(
            m.tracks[sdc].states[m.current_time_index], "valid", False)),
            "ego_invalid_at_current"),
    }


def framing_cases(good: list[pb.Scenario]) -> dict[str, Case]:
    ids = [g.scenario_id for g in good[:3]]
    f = [frame_record(g.SerializeToString()) for g in good[:3]]
    o1, o2 = len(f[0]), len(f[0]) + len(f[1])
    rng = np.random.default_rng(7)

    def flip(frame: bytes, byte: int) -> bytes:
        b = bytearray(frame)
        b[byte] ^= 0x04
        return bytes(b)

    resync = f"bytes skipped to the next intact record at byte {o2}"
    k, c = "kept", "corrupt"
    cases = {
        "truncated_mid_length": Case(f[0] + f[1] + f[2][:5], [k, k, c], ids[:2] + [None],
                                     (2, o2, "truncated record header (5 of 12 bytes)")),
        "truncated_mid_data": Case(f[0] + f[1] + f[2][:12 + 700], [k, k, c], ids[:2] + [None],
                                   (2, o2, "truncated record: ")),
        "flipped_bit_in_length": Case(f[0] + flip(f[1], 2) + f[2], [k, c, k],
                                      [ids[0], None, ids[2]],
                                      (1, o1, "length CRC mismatch"), notes={"cause": resync}),
        "flipped_bit_in_length_crc": Case(f[0] + flip(f[1], 9) + f[2], [k, c, k],
                                          [ids[0], None, ids[2]], (1, o1, "length CRC mismatch"),
                                          notes={"cause": resync}),
        "flipped_bit_in_data": Case(f[0] + flip(f[1], 12 + 333) + f[2], [k, c, k],
                                    [ids[0], None, ids[2]], (1, o1, "data CRC mismatch")),
        "flipped_bit_in_data_crc": Case(f[0] + flip(f[1], len(f[1]) - 1) + f[2], [k, c, k],
                                        [ids[0], None, ids[2]], (1, o1, "data CRC mismatch")),
        "zero_filled_record": Case(f[0] + bytes(len(f[1])) + f[2], [k, c, k],
                                   [ids[0], None, ids[2]], (1, o1, "length CRC mismatch"),
                                   notes={"cause": resync}),
        "garbage_between_records": Case(f[0] + rng.bytes(1000) + f[1] + f[2], [k, c, k, k],
                                        [ids[0], None, ids[1], ids[2]],
                                        (1, o1, "length CRC mismatch"),
                                        notes={"cause": "bytes skipped to the next intact "
                                                        f"record at byte {o1 + 1000}"}),
        "garbage_file": Case(rng.bytes(3000), [c], [None], (0, 0, "length CRC mismatch")),
        "zero_length_record": Case(f[0] + frame_record(b"") + f[1], [k, c, k],
                                   [ids[0], None, ids[1]], (1, o1, "empty record")),
        "garbage_bytes_record": Case(f[0] + frame_record(rng.bytes(4000)) + f[1], [k, c, k],
                                     [ids[0], None, ids[1]], (1, o1, "not a Scenario")),
        "other_protobuf_record": Case(
            f[0] + frame_record(pb.MapFeature(id=3).SerializeToString()) + f[1], [k, c, k],
            [ids[0], None, ids[1]], (1, o1, "without a scenario_id")),
    }
    plain = b"".join(f)
    gz = gzip.compress(plain, mtime=0)
    cut = gz[: len(gz) * 2 // 3]
    available = len(zlib.decompressobj(wbits=31).decompress(cut))
    intact = sum(1 for end in np.cumsum([len(x) for x in f]) if end <= available)
    assert 1 <= intact < 3
    cases["gzip_truncated"] = Case(cut, [k] * intact + [c], ids[:intact] + [None],
                                   (intact, sum(len(x) for x in f[:intact]), "GZIP"), gz=True)
    return cases
