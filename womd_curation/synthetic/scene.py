"""One scenario's bytes: world placement, the map features, traffic-light states and the
tracks, in the field order of the Scenario schema; and `generate_scenario`, which draws a
scenario and its ground truth from (seed, index)."""

from __future__ import annotations

import struct
from dataclasses import dataclass

import numpy as np

from womd_curation.proto import scenario_pb2 as pb
from womd_curation.synthetic import fmath as fm
from womd_curation.synthetic.agents import Tracks, make_agents
from womd_curation.synthetic.config import (PRESETS, ScenarioTruth, SyntheticConfig, locate,
                                            scenario_id, shard_name)
from womd_curation.synthetic.map import LAYOUTS, RoadMap, make_map, split_lengths
from womd_curation.synthetic.sim import CURRENT_INDEX, NUM_STEPS
from womd_curation.synthetic.wire import POINT, len_field, points, track_states, varint


# ---------------------------------------------------------------- world placement


@dataclass(frozen=True)
class World:
    theta: float
    ox: float
    oy: float
    z0: float
    gx: float
    gy: float

    @staticmethod
    def draw(rng: np.random.Generator) -> World:
        sign = rng.choice([-1.0, 1.0], size=2)
        return World(float(rng.uniform(-np.pi, np.pi)), float(sign[0] * rng.uniform(300, 9000)),
                      float(sign[1] * rng.uniform(300, 9000)), float(rng.uniform(-200, 300)),
                      float(rng.normal(0, 0.012)), float(rng.normal(0, 0.012)))

    def ground(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Ground elevation at local coordinates."""
        return self.z0 + self.gx * x + self.gy * y + 0.4 * fm.sin(x / 47.0) * fm.cos(y / 61.0)

    def xyz(self, pts: np.ndarray) -> np.ndarray:
        """Local (n, 2) -> world (n, 3) on the ground."""
        s, c = fm.sincos(self.theta)
        x, y = pts[:, 0], pts[:, 1]
        return np.column_stack((c * x - s * y + self.ox, s * x + c * y + self.oy, self.ground(x, y)))


# ---------------------------------------------------------------- map


@dataclass
class MapOut:
    data: bytes  # all Scenario.map_features fields
    num_features: int
    lane_ids: dict[int, int]  # junction lane index -> feature id
    lane_start: dict[int, np.ndarray]  # junction lane index -> world (x, y, z) of its first point


def encode_map(rng: np.random.Generator, rmap: RoadMap, world: World, seg: tuple[int, int],
                min_features: int = 0) -> MapOut:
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
    blob = points(tags, world_pts)
    off = np.concatenate(([0], np.cumsum(counts))) * POINT.itemsize
    out, k = [], 0
    for s, (li, _) in enumerate(segs):
        ln = lanes[li]
        entry = [seg_id[last[p]] for p in ln.pred] if s == first[li] else [seg_id[s - 1]]
        exit_ = [seg_id[first[q]] for q in ln.succ] if s == last[li] else [seg_id[s + 1]]
        body = b"".join((b"\x09", struct.pack("<d", ln.speed_mph), b"\x10", varint(ln.lane_type),
                         blob[off[k]:off[k + 1]],
                         *(b"\x48" + varint(int(e)) for e in entry),
                         *(b"\x50" + varint(int(e)) for e in exit_)))
        out.append(len_field(0x42, b"\x08" + varint(int(ids[k])) + len_field(0x1A, body)))
        k += 1
    for typ, kind_tag in [(t, 0x22) for t, _ in lines] + [(t, 0x2A) for t, _ in rmap.road_edges]:
        body = b"\x08" + varint(typ) + blob[off[k]:off[k + 1]]
        out.append(len_field(0x42, b"\x08" + varint(int(ids[k])) + len_field(kind_tag, body)))
        k += 1
    id_of_lane = {li: int(seg_id[first[li]]) for li in range(len(lanes))}
    for pos, controlled in rmap.stop_signs:
        p = world.xyz(pos[None, :])[0]
        body = b"".join(b"\x08" + varint(id_of_lane[c]) for c in controlled) + len_field(
            0x12, b"\x09" + struct.pack("<d", p[0]) + b"\x11" + struct.pack("<d", p[1])
            + b"\x19" + struct.pack("<d", p[2]))
        out.append(len_field(0x42, b"\x08" + varint(int(ids[k])) + len_field(0x3A, body)))
        k += 1
    k_poly = len(segs) + len(lines) + len(rmap.road_edges)
    for j, (kind_tag, _) in enumerate(polys):
        g = k_poly + j  # point-group index; the id comes after the stop signs
        fid = int(ids[k_poly + len(rmap.stop_signs) + j])
        out.append(len_field(0x42, b"\x08" + varint(fid) + len_field(kind_tag, blob[off[g]:off[g + 1]])))
    junction = [ln.idx for ln in lanes if ln.kind == "junction"]
    first_pts = world.xyz(np.array([lanes[li].pts[0] for li in junction]).reshape(-1, 2))
    starts = dict(zip(junction, first_pts))
    return MapOut(b"".join(out), n_feat, {li: id_of_lane[li] for li in junction}, starts)


# ---------------------------------------------------------------- tracks and signals


def dynamic_states(signals: dict[int, np.ndarray], m: MapOut) -> bytes:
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
        head = b"\x08" + varint(m.lane_ids[li]) + b"\x10"
        body = head + b"\x00" + b"\x1a" + varint(len(pt)) + pt
        entry = b"\x0a" + varint(len(body)) + body
        pos.append(length + len(entry) - len(body) + len(head))
        parts.append(entry)
        length += len(entry)
    template = np.frombuffer(b"\x3a" + varint(length) + b"".join(parts), dtype=np.uint8)
    shift = len(template) - length
    rows = np.tile(template, (NUM_STEPS, 1))
    rows[:, np.array(pos) + shift] = np.stack([signals[li] for li in lanes], axis=1)
    return rows.tobytes()


def timestamps(rng: np.random.Generator) -> np.ndarray:
    t = np.round(np.arange(NUM_STEPS) * 0.1 + rng.uniform(-3e-5, 3e-5, NUM_STEPS), 5)
    t[0] = 0.0
    return t


def encode_scenario(rng: np.random.Generator, sid: str, tracks: Tracks, world: World, m: MapOut
            ) -> tuple[bytes, int, list[int]]:
    """The Scenario's bytes; returns them, the SDC's track index and the track order."""
    n = len(tracks.object_type)
    others = [int(i) for i in rng.permutation(np.arange(1, n))]
    sdc_pos = n - 1 if rng.random() < 0.5 else int(rng.integers(0, n))
    order = others[:sdc_pos] + [0] + others[sdc_pos:]
    where = np.empty(n, dtype=np.int64)
    where[order] = np.arange(n)
    o = np.array(order)
    s, c = fm.sincos(world.theta)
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
    states, offs = track_states(cols, valid)
    ids = int(rng.integers(0, 3000)) + np.cumsum(rng.integers(1, 6, n))
    types = tracks.object_type[o]
    parts = [len_field(0x2A, sid.encode()),
             np.column_stack((np.full(NUM_STEPS, 0x09, np.uint8),
                              timestamps(rng).astype("<f8").view(np.uint8).reshape(-1, 8))).tobytes(),
             b"\x50" + varint(CURRENT_INDEX)]
    for i in range(n):
        parts.append(len_field(0x12, b"\x08" + varint(int(ids[i])) + b"\x10" + varint(int(types[i]))
                            + states[offs[i]:offs[i + 1]]))
    parts.append(dynamic_states(tracks.lane_signals, m))
    parts.append(m.data)
    parts.append(b"\x30" + varint(int(where[0])))
    parts += [b"\x20" + varint(int(ids[where[i]])) for i in tracks.objects_of_interest]
    parts += [len_field(0x5A, b"\x08" + varint(int(where[i])) + b"\x10" + varint(d))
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
    world = World.draw(rng)
    m = encode_map(rng, rmap, world, preset.segment_points, preset.min_features)
    n_signal = sum(ln.kind == "junction" for ln in rmap.lanes) if rmap.control == "signal" else 0
    if preset.record_bytes is None:
        lo, hi = preset.tracks
        n_tracks = int(np.clip(round(fm.exp(float(rng.uniform(fm.log(lo), fm.log(hi))))), lo, hi))
    else:
        budget = float(rng.uniform(*preset.record_bytes)) - len(m.data) - n_signal * 44 * NUM_STEPS - 1000
        n_tracks = int(np.clip(round(budget / 4300.0), *preset.tracks))
    tracks = make_agents(rng, rmap, n_tracks, config.static_share, config.gap_share, preset.spacing)
    sid = scenario_id(config.seed, index)
    data, sdc_index, _ = encode_scenario(rng, sid, tracks, world, m)
    scenario = pb.Scenario.FromString(data)
    t = tracks.truth
    v0 = tracks.valid[0]
    xy = np.column_stack((tracks.x[0], tracks.y[0]))[v0]
    shard, record = locate(config, index)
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
        sdc_speed_at_current=fm.hypot(float(tracks.vx[0, CURRENT_INDEX]), float(tracks.vy[0, CURRENT_INDEX]))
        if v0[CURRENT_INDEX] else float("nan"),
        sdc_displacement_m=fm.hypot(*(xy[-1] - xy[0]).tolist()) if len(xy) else float("nan"))
    return scenario, truth

