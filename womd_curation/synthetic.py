"""Synthetic WOMD scenarios: TFRecord shards of `Scenario` protos, deterministic for a seed.

Scenario `index` of a dataset depends only on (seed, index) (`numpy.random.default_rng([seed,
index])`), so shards can be written in any order or in parallel and come out byte-identical.
What a scenario holds (layouts: `synthetic_map`; the SDC's maneuver: `synthetic_sdc`; other
agents and tracks: `synthetic_agents`; signals and the traffic simulation: `synthetic_sim`):

- 91 timestamps at 10 Hz with WOMD-like jitter, current_time_index 10, a 16-hex scenario_id;
- a road layout (straight road, curve, 3-way or 4-way junction; 1-3 lanes each way) with lane
  centerlines ~0.5 m apart and their entry/exit lanes, road lines, curbs, crosswalks, stop
  signs, speed bumps, driveways, placed at a random rotation and a world offset of thousands
  of metres, on a sloped ground;
- traffic lights: 91 dynamic map states whose lane states (junction lanes, stop point at the
  stop line) cycle GO -> CAUTION -> STOP;
- the SDC (track `sdc_track_index`, not always the last) driving one maneuver of
  `MANEUVERS`; at junctions the same approach leads straight, left or right, so the goal
  matters; a share never moves and a share has validity gaps (1-4 and >4 steps, sometimes
  over the current step);
- other vehicles on lanes (platoons, queues at red lights that leave on green), parked cars at
  the curb, pedestrians on sidewalks and crosswalks, cyclists, a few other objects; tracks
  appear and disappear; invalid states carry only center_z = -1 and valid = false; some
  headings lie outside [-pi, pi) as in WOMD;
- tracks_to_predict (1-8, mostly moving vehicles, sometimes the SDC) and objects_of_interest.

`generate_shards` also writes `_synthetic_truth.parquet` (one row per scenario, the columns of
`ScenarioTruth`): the ground truth later stages test against.

The records are built directly in protobuf wire format with numpy (points and track states
in bulk) and parsed once; `SerializeToString(deterministic=True)` of the result is what the
shards hold.
"""

from __future__ import annotations

import functools
import hashlib
import os
import struct
from dataclasses import dataclass, fields, replace
from pathlib import Path

import numpy as np

from womd_curation.proto import scenario_pb2 as pb
from womd_curation.synthetic_agents import Tracks, make_agents
from womd_curation.synthetic_map import LAYOUTS, RoadMap, make_map, split_lengths
from womd_curation.synthetic_sdc import MANEUVERS
from womd_curation.synthetic_sim import CURRENT_INDEX, NUM_STEPS
from womd_curation.tfrecord import write_records

__all__ = ["LAYOUTS", "MANEUVERS", "PRESETS", "TRUTH_FILE", "ScenarioTruth", "SyntheticConfig",
           "generate_scenario", "generate_shard", "generate_shards", "make_scenario", "read_truth",
           "shard_name", "shard_ranges", "write_truth"]

TRUTH_FILE = "_synthetic_truth.parquet"


@dataclass(frozen=True)
class Preset:
    """Scene size: track count range, target record size range (bytes), traffic spacing (m)."""

    tracks: tuple[int, int]
    record_bytes: tuple[int, int]
    spacing: float
    segment_points: tuple[int, int]
    min_features: int


PRESETS = {
    "small": Preset((20, 40), (60_000, 140_000), 25.0, (30, 100), 40),
    "real": Preset((80, 250), (950_000, 1_500_000), 14.0, (16, 61), 245),
}


@dataclass(frozen=True)
class SyntheticConfig:
    """A synthetic dataset.

    Attributes:
        num_scenarios: records in all.
        num_shards: files; scenarios are split contiguously across them.
        seed: dataset seed; scenario i depends only on (seed, i).
        size: "small" (fast test scenes, ~20-40 tracks, ~60-140 KB) or "real" (WOMD-sized:
            80-250 tracks, 200-600 map features, 0.9-1.6 MB records).
        static_share: share of scenarios whose SDC never moves (< 1 m over the track).
        gap_share: share of scenarios with validity gaps injected into the SDC track.
        layout_weights: relative weights of LAYOUTS (straight, curve, junction3, junction4).
        prefix: shard file name prefix (`<prefix>.tfrecord-00000-of-00004`).
        compress: GZIP shards (as TFRecordOptions(compression_type="GZIP")).
    """

    num_scenarios: int = 64
    num_shards: int = 4
    seed: int = 0
    size: str = "small"
    static_share: float = 0.1
    gap_share: float = 0.1
    layout_weights: tuple[float, float, float, float] = (0.2, 0.15, 0.25, 0.4)
    prefix: str = "synthetic"
    compress: bool = False

    def __post_init__(self) -> None:
        if self.num_scenarios < 0:
            raise ValueError(f"num_scenarios must be >= 0, not {self.num_scenarios}")
        if self.num_shards < 1:
            raise ValueError(f"num_shards must be >= 1, not {self.num_shards}")
        if self.seed < 0:
            raise ValueError(f"seed must be >= 0, not {self.seed}")
        if self.size not in PRESETS:
            raise ValueError(f"size must be one of {sorted(PRESETS)}, not {self.size!r}")
        for name in ("static_share", "gap_share"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name} must be within [0, 1], not {getattr(self, name)}")
        w = self.layout_weights
        if len(w) != len(LAYOUTS) or min(w) < 0 or sum(w) <= 0:
            raise ValueError(f"layout_weights must be {len(LAYOUTS)} non-negative weights, not {w}")
        if not self.prefix or "/" in self.prefix or "tfrecord" in self.prefix:
            raise ValueError(f"bad shard prefix {self.prefix!r}")


@dataclass(frozen=True)
class ScenarioTruth:
    """Ground truth of one synthetic scenario (a row of the truth file).

    Attributes:
        scenario_index, scenario_id: position in the dataset; the record's scenario_id.
        shard, shard_index, record_index: the shard file name, its number, the record's index
            in it ("" / -1 / -1 for an index outside config.num_scenarios).
        layout: one of LAYOUTS; control: "signal" | "all_stop" | "minor_stop" | "none";
        lanes_per_direction: "n_out+n_in" of the main road.
        sdc_track_index: as in the record. sdc_maneuver: one of MANEUVERS.
        sdc_route: the SDC's way through a junction ("straight" / "left" / "right"; "none" on
            a single road or when parked).
        is_static: the SDC never moves (< 1 m over the track); static_kind: "parked" (at the
            curb) or "queue" (standing in a lane), "" otherwise.
        sdc_max_gap: longest run of invalid SDC states between its first and last valid one
            (what a validity-gap filter measures; 0: none); sdc_num_gaps: gaps injected;
            sdc_valid_at_current: the SDC's state at current_time_index is valid.
        queue_ahead: vehicles standing ahead of the SDC in its lane (waiting / stopping behind).
        lane_change_to: "left" / "right" for lane changes, else "".
        has_traffic_lights: the record carries signal lane states of a signalised junction.
        num_tracks, num_map_features: counts in the record.
        sdc_speed_at_current (m/s, NaN when that state is invalid), sdc_displacement_m (first
            to last valid position).
        record_bytes: serialised size (set by generate_shard; 0 from generate_scenario).
    """

    scenario_index: int
    scenario_id: str
    shard: str
    shard_index: int
    record_index: int
    layout: str
    control: str
    lanes_per_direction: str
    sdc_track_index: int
    sdc_maneuver: str
    sdc_route: str
    is_static: bool
    static_kind: str
    sdc_max_gap: int
    sdc_num_gaps: int
    sdc_valid_at_current: bool
    queue_ahead: int
    lane_change_to: str
    has_traffic_lights: bool
    num_tracks: int
    num_map_features: int
    sdc_speed_at_current: float
    sdc_displacement_m: float
    record_bytes: int = 0


# ---------------------------------------------------------------- naming and splitting


def shard_name(config: SyntheticConfig, shard: int) -> str:
    suffix = ".gz" if config.compress else ""
    return f"{config.prefix}.tfrecord-{shard:05d}-of-{config.num_shards:05d}{suffix}"


def shard_ranges(config: SyntheticConfig) -> list[range]:
    """Scenario indices of each shard: contiguous, sizes differ by at most one."""
    n, s = config.num_scenarios, config.num_shards
    return [range(k * n // s, (k + 1) * n // s) for k in range(s)]


def _locate(config: SyntheticConfig, index: int) -> tuple[int, int]:
    for k, r in enumerate(shard_ranges(config)):
        if index in r:
            return k, index - r.start
    return -1, -1


def scenario_id(seed: int, index: int) -> str:
    return hashlib.blake2b(f"efficient-virtuoso/synthetic/{seed}/{index}".encode(),
                           digest_size=8).hexdigest()


# ---------------------------------------------------------------- wire format


@functools.lru_cache(maxsize=65536)
def _varint(n: int) -> bytes:
    out = bytearray()
    n &= (1 << 64) - 1
    while n >= 0x80:
        out.append((n & 0x7F) | 0x80)
        n >>= 7
    out.append(n)
    return bytes(out)


def _field(tag: int, payload: bytes) -> bytes:
    return bytes((tag,)) + _varint(len(payload)) + payload


_POINT = np.dtype([("tag", "u1"), ("len", "u1"), ("tx", "u1"), ("x", "<f8"), ("ty", "u1"),
                   ("y", "<f8"), ("tz", "u1"), ("z", "<f8")])
_STATE = np.dtype([("tag", "u1"), ("len", "u1"), ("t2", "u1"), ("cx", "<f8"), ("t3", "u1"),
                   ("cy", "<f8"), ("t4", "u1"), ("cz", "<f8"), ("t5", "u1"), ("ln", "<f4"),
                   ("t6", "u1"), ("wd", "<f4"), ("t7", "u1"), ("ht", "<f4"), ("t8", "u1"),
                   ("hd", "<f4"), ("t9", "u1"), ("vx", "<f4"), ("t10", "u1"), ("vy", "<f4"),
                   ("t11", "u1"), ("valid", "u1")])
_INVALID = np.frombuffer(b"\x1a\x0b\x21" + struct.pack("<d", -1.0) + b"\x58\x00", dtype=np.uint8)


def _points(tags: np.ndarray, xyz: np.ndarray) -> bytes:
    """Repeated MapPoint fields (29 bytes each): per-point field tag, then x, y, z."""
    a = np.empty(len(xyz), dtype=_POINT)
    a["tag"], a["len"], a["tx"], a["ty"], a["tz"] = tags, 27, 0x09, 0x11, 0x19
    a["x"], a["y"], a["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    return a.tobytes()


def _track_states(cols: dict[str, np.ndarray], valid: np.ndarray) -> tuple[bytes, np.ndarray]:
    """All tracks' repeated ObjectState fields, concatenated; and byte offsets per track (N+1)."""
    n = valid.size
    a = np.empty(n, dtype=_STATE)
    a["tag"], a["len"] = 0x1A, 59
    for t, name in zip(range(2, 12), ("cx", "cy", "cz", "ln", "wd", "ht", "hd", "vx", "vy", "valid")):
        a[f"t{t}"] = (t << 3) | (1 if t <= 4 else 5 if t <= 10 else 0)
        if name != "valid":
            a[name] = cols[name].reshape(-1)
    a["valid"] = 1
    flat_valid = valid.reshape(-1)
    buf = a.tobytes()
    edges = np.flatnonzero(np.diff(flat_valid.astype(np.int8))) + 1  # runs of equal validity
    bounds = np.concatenate(([0], edges, [n])).tolist()
    inv = _INVALID.tobytes()
    size = _STATE.itemsize
    parts = []
    for r0, r1, ok in zip(bounds[:-1], bounds[1:], flat_valid[bounds[:-1]].tolist()):
        parts.append(buf[r0 * size:r1 * size] if ok else inv * (r1 - r0))
    row_len = np.where(flat_valid, size, len(inv))
    per_track = row_len.reshape(valid.shape).sum(axis=1)
    return b"".join(parts), np.concatenate(([0], np.cumsum(per_track)))


# ---------------------------------------------------------------- world placement


@dataclass(frozen=True)
class _World:
    theta: float
    ox: float
    oy: float
    z0: float
    gx: float
    gy: float

    @staticmethod
    def draw(rng: np.random.Generator) -> _World:
        sign = rng.choice([-1.0, 1.0], size=2)
        return _World(float(rng.uniform(-np.pi, np.pi)), float(sign[0] * rng.uniform(300, 9000)),
                      float(sign[1] * rng.uniform(300, 9000)), float(rng.uniform(-200, 300)),
                      float(rng.normal(0, 0.012)), float(rng.normal(0, 0.012)))

    def ground(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Ground elevation at local coordinates."""
        return self.z0 + self.gx * x + self.gy * y + 0.4 * np.sin(x / 47.0) * np.cos(y / 61.0)

    def xyz(self, pts: np.ndarray) -> np.ndarray:
        """Local (n, 2) -> world (n, 3) on the ground."""
        c, s = np.cos(self.theta), np.sin(self.theta)
        x, y = pts[:, 0], pts[:, 1]
        return np.column_stack((c * x - s * y + self.ox, s * x + c * y + self.oy, self.ground(x, y)))


# ---------------------------------------------------------------- map


@dataclass
class _MapOut:
    data: bytes  # all Scenario.map_features fields
    num_features: int
    lane_ids: dict[int, int]  # junction lane index -> feature id
    lane_start: dict[int, np.ndarray]  # junction lane index -> world (x, y, z) of its first point


def _encode_map(rng: np.random.Generator, rmap: RoadMap, world: _World, seg: tuple[int, int],
                min_features: int = 0) -> _MapOut:
    """All map features: road lanes split into segments of `seg` = (min, max) points (road
    lines into twice as long pieces), as WOMD splits them; shorter where the map would have
    fewer than `min_features` features."""
    lanes = rmap.lanes
    lo, hi = seg
    if min_features:  # narrow roads: shorter segments, so the map has WOMD's feature count
        lane_pts = sum(len(ln.pts) for ln in lanes if ln.kind == "road")
        line_pts = sum(len(p) for _, p in rmap.road_lines)
        fixed = sum(ln.kind == "junction" for ln in lanes) + len(rmap.road_edges) + \
            len(rmap.crosswalks) + len(rmap.stop_signs) + len(rmap.driveways) + len(rmap.speed_bumps)
        expect = (lane_pts + line_pts / 2) / ((lo + hi) / 2) + fixed
        if expect < min_features:
            f = max(expect - fixed, 1.0) / max(min_features - fixed, 1.0)
            lo, hi = max(8, int(lo * f)), max(12, int(hi * f))
    segs: list[tuple[int, np.ndarray]] = []  # (lane idx, points)
    first, last = {}, {}
    for ln in lanes:
        cuts = [0, len(ln.pts) - 1] if ln.kind == "junction" else split_lengths(rng, len(ln.pts), lo, hi)
        first[ln.idx] = len(segs)
        for a, b in zip(cuts[:-1], cuts[1:]):
            segs.append((ln.idx, ln.pts[a:b + 1]))
        last[ln.idx] = len(segs) - 1
    lines = []
    for typ, pts in rmap.road_lines:
        cuts = split_lengths(rng, len(pts), 2 * lo, 2 * hi) if len(pts) > 4 * lo else [0, len(pts) - 1]
        lines += [(typ, pts[a:b + 1]) for a, b in zip(cuts[:-1], cuts[1:])]
    polys = [(0x42, p) for p in rmap.crosswalks] + [(0x4A, p) for p in rmap.speed_bumps] + \
            [(0x52, p) for p in rmap.driveways]
    n_feat = len(segs) + len(lines) + len(rmap.road_edges) + len(rmap.stop_signs) + len(polys)
    ids = int(rng.integers(1, 400)) + np.cumsum(rng.integers(1, 4, n_feat))
    seg_id = ids[: len(segs)]

    groups = [p for _, p in segs] + [p for _, p in lines] + [p for _, p in rmap.road_edges] + \
             [p for _, p in polys]
    tags = np.concatenate([np.full(len(p), t, np.uint8) for p, t in zip(
        groups, [0x42] * len(segs) + [0x12] * (len(lines) + len(rmap.road_edges)) + [0x0A] * len(polys))])
    counts = np.array([len(p) for p in groups])
    world_pts = world.xyz(np.concatenate(groups))
    world_pts[:, 2] += rng.normal(0.0, 0.01, len(world_pts))
    blob = _points(tags, world_pts)
    off = np.concatenate(([0], np.cumsum(counts))) * _POINT.itemsize
    out, k = [], 0
    for s, (li, _) in enumerate(segs):
        ln = lanes[li]
        entry = [seg_id[last[p]] for p in ln.pred] if s == first[li] else [seg_id[s - 1]]
        exit_ = [seg_id[first[q]] for q in ln.succ] if s == last[li] else [seg_id[s + 1]]
        body = b"".join((b"\x09", struct.pack("<d", ln.speed_mph), b"\x10", _varint(ln.lane_type),
                         blob[off[k]:off[k + 1]],
                         *(b"\x48" + _varint(int(e)) for e in entry),
                         *(b"\x50" + _varint(int(e)) for e in exit_)))
        out.append(_field(0x42, b"\x08" + _varint(int(ids[k])) + _field(0x1A, body)))
        k += 1
    for typ, kind_tag in [(t, 0x22) for t, _ in lines] + [(t, 0x2A) for t, _ in rmap.road_edges]:
        body = b"\x08" + _varint(typ) + blob[off[k]:off[k + 1]]
        out.append(_field(0x42, b"\x08" + _varint(int(ids[k])) + _field(kind_tag, body)))
        k += 1
    id_of_lane = {li: int(seg_id[first[li]]) for li in range(len(lanes))}
    for pos, controlled in rmap.stop_signs:
        p = world.xyz(pos[None, :])[0]
        body = b"".join(b"\x08" + _varint(id_of_lane[c]) for c in controlled) + _field(
            0x12, b"\x09" + struct.pack("<d", p[0]) + b"\x11" + struct.pack("<d", p[1])
            + b"\x19" + struct.pack("<d", p[2]))
        out.append(_field(0x42, b"\x08" + _varint(int(ids[k])) + _field(0x3A, body)))
        k += 1
    k_poly = len(segs) + len(lines) + len(rmap.road_edges)
    for j, (kind_tag, _) in enumerate(polys):
        g = k_poly + j  # point-group index; the id comes after the stop signs
        fid = int(ids[k_poly + len(rmap.stop_signs) + j])
        out.append(_field(0x42, b"\x08" + _varint(fid) + _field(kind_tag, blob[off[g]:off[g + 1]])))
    junction = [ln.idx for ln in lanes if ln.kind == "junction"]
    first_pts = world.xyz(np.array([lanes[li].pts[0] for li in junction]).reshape(-1, 2))
    starts = dict(zip(junction, first_pts))
    return _MapOut(b"".join(out), n_feat, {li: id_of_lane[li] for li in junction}, starts)


# ---------------------------------------------------------------- tracks and signals


def _dynamic_states(signals: dict[int, np.ndarray], m: _MapOut) -> bytes:
    """91 Scenario.dynamic_map_states fields; lane states in junction-lane order."""
    lanes = sorted(signals)
    if not lanes:
        return b"\x3a\x00" * NUM_STEPS
    parts, pos = [], []
    length = 0
    for li in lanes:
        p = m.lane_start[li]
        pt = b"\x09" + struct.pack("<d", p[0]) + b"\x11" + struct.pack("<d", p[1]) + \
            b"\x19" + struct.pack("<d", p[2])
        head = b"\x08" + _varint(m.lane_ids[li]) + b"\x10"
        body = head + b"\x00" + b"\x1a" + _varint(len(pt)) + pt
        entry = b"\x0a" + _varint(len(body)) + body
        pos.append(length + len(entry) - len(body) + len(head))
        parts.append(entry)
        length += len(entry)
    template = np.frombuffer(b"\x3a" + _varint(length) + b"".join(parts), dtype=np.uint8)
    shift = len(template) - length
    rows = np.tile(template, (NUM_STEPS, 1))
    rows[:, np.array(pos) + shift] = np.stack([signals[li] for li in lanes], axis=1)
    return rows.tobytes()


def _timestamps(rng: np.random.Generator) -> np.ndarray:
    t = np.round(np.arange(NUM_STEPS) * 0.1 + rng.uniform(-3e-5, 3e-5, NUM_STEPS), 5)
    t[0] = 0.0
    return t


def _encode(rng: np.random.Generator, sid: str, tracks: Tracks, world: _World, m: _MapOut
            ) -> tuple[bytes, int, list[int]]:
    """The Scenario's bytes; returns them, the SDC's track index and the track order."""
    n = len(tracks.object_type)
    others = [int(i) for i in rng.permutation(np.arange(1, n))]
    sdc_pos = n - 1 if rng.random() < 0.5 else int(rng.integers(0, n))
    order = others[:sdc_pos] + [0] + others[sdc_pos:]
    where = np.empty(n, dtype=np.int64)
    where[order] = np.arange(n)
    o = np.array(order)
    c, s = np.cos(world.theta), np.sin(world.theta)
    lx, ly = tracks.x[o], tracks.y[o]
    cols = {
        "cx": (c * lx - s * ly + world.ox).astype(np.float32).astype(np.float64),
        "cy": (s * lx + c * ly + world.oy).astype(np.float32).astype(np.float64),
        "cz": world.ground(lx, ly) + tracks.height[o] / 2 + 0.02 * rng.standard_normal(lx.shape),
        "ln": tracks.length[o], "wd": tracks.width[o], "ht": tracks.height[o],
        "vx": c * tracks.vx[o] - s * tracks.vy[o], "vy": s * tracks.vx[o] + c * tracks.vy[o],
    }
    hd = tracks.heading[o] + world.theta
    hd -= 2 * np.pi * np.round(hd[:, :1] / (2 * np.pi))  # starts in [-pi, pi], then continuous
    wrap = rng.random(n) < 0.12  # a share carries 2*pi offsets, as WOMD does
    cols["hd"] = hd + np.where(wrap, rng.choice([-2 * np.pi, 2 * np.pi], n), 0.0)[:, None]
    valid = tracks.valid[o]
    states, offs = _track_states(cols, valid)
    ids = int(rng.integers(0, 3000)) + np.cumsum(rng.integers(1, 6, n))
    types = tracks.object_type[o]
    parts = [_field(0x2A, sid.encode()),
             np.column_stack((np.full(NUM_STEPS, 0x09, np.uint8),
                              _timestamps(rng).astype("<f8").view(np.uint8).reshape(-1, 8))).tobytes(),
             b"\x50" + _varint(CURRENT_INDEX)]
    for i in range(n):
        parts.append(_field(0x12, b"\x08" + _varint(int(ids[i])) + b"\x10" + _varint(int(types[i]))
                            + states[offs[i]:offs[i + 1]]))
    parts.append(_dynamic_states(tracks.lane_signals, m))
    parts.append(m.data)
    parts.append(b"\x30" + _varint(int(where[0])))
    parts += [b"\x20" + _varint(int(ids[where[i]])) for i in tracks.objects_of_interest]
    parts += [_field(0x5A, b"\x08" + _varint(int(where[i])) + b"\x10" + _varint(d))
              for i, d in tracks.tracks_to_predict]
    return b"".join(parts), int(where[0]), order


# ---------------------------------------------------------------- scenarios


def generate_scenario(config: SyntheticConfig, index: int) -> tuple[pb.Scenario, ScenarioTruth]:
    """Scenario `index` of the dataset and its ground truth (depends on seed and index only;
    the truth's shard fields come from config's split)."""
    if index < 0:
        raise ValueError(f"scenario index must be >= 0, not {index}")
    rng = np.random.default_rng([config.seed, index])
    preset = PRESETS[config.size]
    weights = np.asarray(config.layout_weights, dtype=float)
    layout = str(rng.choice(LAYOUTS, p=weights / weights.sum()))
    rmap = make_map(rng, layout, small=config.size == "small")
    world = _World.draw(rng)
    m = _encode_map(rng, rmap, world, preset.segment_points, preset.min_features)
    n_signal = sum(ln.kind == "junction" for ln in rmap.lanes) if rmap.control == "signal" else 0
    budget = float(rng.uniform(*preset.record_bytes)) - len(m.data) - n_signal * 44 * NUM_STEPS - 1000
    n_tracks = int(np.clip(round(budget / 4300.0), *preset.tracks))
    tracks = make_agents(rng, rmap, n_tracks, config.static_share, config.gap_share, preset.spacing)
    sid = scenario_id(config.seed, index)
    data, sdc_index, _ = _encode(rng, sid, tracks, world, m)
    scenario = pb.Scenario.FromString(data)
    t = tracks.truth
    v0 = tracks.valid[0]
    xy = np.column_stack((tracks.x[0], tracks.y[0]))[v0]
    shard, record = _locate(config, index)
    truth = ScenarioTruth(
        scenario_index=index, scenario_id=sid,
        shard=shard_name(config, shard) if shard >= 0 else "", shard_index=shard,
        record_index=record, layout=rmap.layout, control=rmap.control,
        lanes_per_direction=f"{rmap.lanes_per_direction[0]}+{rmap.lanes_per_direction[1]}",
        sdc_track_index=sdc_index, sdc_maneuver=t["sdc_maneuver"], sdc_route=t["sdc_route"],
        is_static=t["is_static"], static_kind=t["static_kind"], sdc_max_gap=t["sdc_max_gap"],
        sdc_num_gaps=t["sdc_num_gaps"], sdc_valid_at_current=t["sdc_valid_at_current"],
        queue_ahead=t["queue_ahead"], lane_change_to=t.get("lane_change_to", ""),
        has_traffic_lights=t["has_traffic_lights"], num_tracks=len(tracks.object_type),
        num_map_features=m.num_features,
        sdc_speed_at_current=float(np.hypot(tracks.vx[0, CURRENT_INDEX], tracks.vy[0, CURRENT_INDEX]))
        if v0[CURRENT_INDEX] else float("nan"),
        sdc_displacement_m=float(np.hypot(*(xy[-1] - xy[0]))) if len(xy) else float("nan"))
    return scenario, truth


def make_scenario(config: SyntheticConfig, index: int) -> pb.Scenario:
    """Scenario `index` of the dataset described by `config`."""
    return generate_scenario(config, index)[0]


# ---------------------------------------------------------------- shards and truth


def generate_shard(out_dir: str | os.PathLike, config: SyntheticConfig, shard: int
                   ) -> tuple[Path, list[ScenarioTruth]]:
    """Write shard `shard` (atomically) and return its path and its scenarios' truth rows.

    Shards are independent: any order, any process, same bytes.
    """
    if not 0 <= shard < config.num_shards:
        raise ValueError(f"shard must be in [0, {config.num_shards}), not {shard}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rows: list[ScenarioTruth] = []

    def records():
        for index in shard_ranges(config)[shard]:
            scenario, truth = generate_scenario(config, index)
            data = scenario.SerializeToString(deterministic=True)
            rows.append(replace(truth, record_bytes=len(data)))
            yield data

    path = out / shard_name(config, shard)
    write_records(path, records(), gzip_compress=config.compress)
    return path, rows


def write_truth(out_dir: str | os.PathLike, rows: list[ScenarioTruth]) -> Path:
    """The truth sidecar (Parquet, one row per scenario, sorted by scenario_index)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    rows = sorted(rows, key=lambda r: r.scenario_index)
    cols = {f.name: [getattr(r, f.name) for r in rows] for f in fields(ScenarioTruth)}
    types = {f.name: {"int": pa.int64(), "str": pa.string(), "bool": pa.bool_(),
                      "float": pa.float64()}[f.type] for f in fields(ScenarioTruth)}
    table = pa.table({k: pa.array(v, type=types[k]) for k, v in cols.items()})
    path = Path(out_dir) / TRUTH_FILE
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    pq.write_table(table, tmp)
    os.replace(tmp, path)
    return path


def read_truth(path: str | os.PathLike) -> list[ScenarioTruth]:
    """Rows of a truth file (or of the one in directory `path`)."""
    import pyarrow.parquet as pq

    p = Path(path)
    if p.is_dir():
        p = p / TRUTH_FILE
    table = pq.read_table(p)
    names = [f.name for f in fields(ScenarioTruth)]
    return [ScenarioTruth(**{k: row[k] for k in names}) for row in table.to_pylist()]


def generate_shards(out_dir: str | os.PathLike, config: SyntheticConfig) -> list[Path]:
    """Write `config.num_shards` shards and the truth file into `out_dir`; the shard paths."""
    paths, rows = [], []
    for shard in range(config.num_shards):
        path, r = generate_shard(out_dir, config, shard)
        paths.append(path)
        rows += r
    write_truth(out_dir, rows)
    return paths
