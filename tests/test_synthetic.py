"""The synthetic WOMD source: format, determinism, sharding, and that the content is what the
truth file says (kinematics, maneuvers, static / gap shares, map, traffic lights, agents)."""

from __future__ import annotations

import glob
import re
from concurrent.futures import ThreadPoolExecutor
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from womd_curation.proto import scenario_pb2 as pb
from womd_curation.synthetic import (
    MANEUVERS, TRUTH_FILE, SyntheticConfig, generate_scenario, generate_shard, generate_shards,
    make_scenario, read_truth, shard_name, shard_ranges,
)
from womd_curation.tfrecord import read_records

FIELDS = ("center_x", "center_y", "center_z", "length", "width", "height", "heading",
          "velocity_x", "velocity_y")
N_SAMPLE = 160  # small scenarios shared by the content tests


def track_array(track: pb.Track) -> tuple[np.ndarray, np.ndarray]:
    """(91, 9) values in FIELDS order and (91,) valid."""
    vals = np.array([[getattr(s, f) for f in FIELDS] for s in track.states])
    return vals, np.array([s.valid for s in track.states])


def wrap(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2 * np.pi) - np.pi


@pytest.fixture(scope="module")
def sample() -> list[tuple[pb.Scenario, object]]:
    """Small scenarios, decoded back from their serialised bytes, with their truth rows."""
    cfg = SyntheticConfig(num_scenarios=N_SAMPLE, num_shards=1, seed=7)
    out = []
    for i in range(N_SAMPLE):
        scenario, truth = generate_scenario(cfg, i)
        out.append((pb.Scenario.FromString(scenario.SerializeToString(deterministic=True)), truth))
    return out


def shard_bytes(paths: list[Path]) -> list[bytes]:
    return [p.read_bytes() for p in paths]


# ---------------------------------------------------------------- config, shards, determinism


def test_config_validation() -> None:
    for bad in (dict(num_shards=0), dict(num_scenarios=-1), dict(size="huge"), dict(seed=-3),
                dict(static_share=1.5), dict(gap_share=-0.1), dict(layout_weights=(1, 0, 0)),
                dict(prefix="a/b")):
        with pytest.raises(ValueError):
            SyntheticConfig(**bad)
    cfg = SyntheticConfig()
    with pytest.raises(Exception):
        cfg.seed = 3  # frozen


def test_shards_naming_split_and_truth(tmp_path: Path) -> None:
    cfg = SyntheticConfig(num_scenarios=10, num_shards=4, seed=3)
    paths = generate_shards(tmp_path, cfg)
    assert [p.name for p in paths] == [f"synthetic.tfrecord-{k:05d}-of-00004" for k in range(4)]
    assert [len(r) for r in shard_ranges(cfg)] == [2, 3, 2, 3]
    assert sorted(glob.glob(str(tmp_path / "*.tfrecord*"))) == sorted(str(p) for p in paths)
    truth = read_truth(tmp_path)
    assert (tmp_path / TRUTH_FILE).is_file() and TRUTH_FILE.startswith("_")
    assert [t.scenario_index for t in truth] == list(range(10))
    by_id = {t.scenario_id: t for t in truth}
    index = 0
    for k, path in enumerate(paths):
        for rec in read_records(path):
            s = pb.Scenario.FromString(rec.data)
            t = by_id[s.scenario_id]
            assert (t.shard, t.shard_index, t.record_index, t.scenario_index) == (path.name, k, rec.index, index)
            assert t.record_bytes == len(rec.data)
            assert t.sdc_track_index == s.sdc_track_index
            assert t.num_tracks == len(s.tracks) and t.num_map_features == len(s.map_features)
            assert t.sdc_maneuver in MANEUVERS
            index += 1
    assert index == 10


def test_deterministic_bytes_and_seed_dependence(tmp_path: Path) -> None:
    cfg = SyntheticConfig(num_scenarios=6, num_shards=2, seed=11)
    a = shard_bytes(generate_shards(tmp_path / "a", cfg))
    b = shard_bytes(generate_shards(tmp_path / "b", cfg))
    c = shard_bytes(generate_shards(tmp_path / "c", replace(cfg, seed=12)))
    assert a == b
    assert all(x != y for x, y in zip(a, c))
    assert (tmp_path / "a" / TRUTH_FILE).read_bytes() == (tmp_path / "b" / TRUTH_FILE).read_bytes()
    # a scenario depends on (seed, index) only, not on how the dataset is sharded
    other = SyntheticConfig(num_scenarios=50, num_shards=7, seed=11)
    for i in (0, 4):
        assert make_scenario(cfg, i).SerializeToString(deterministic=True) == \
            make_scenario(other, i).SerializeToString(deterministic=True)


def test_any_order_and_parallel_generation(tmp_path: Path) -> None:
    cfg = SyntheticConfig(num_scenarios=8, num_shards=4, seed=5)
    ref = shard_bytes(generate_shards(tmp_path / "ref", cfg))
    backwards = [generate_shard(tmp_path / "rev", cfg, k)[0] for k in reversed(range(4))]
    assert shard_bytes(backwards[::-1]) == ref
    with ThreadPoolExecutor(4) as ex:
        par = list(ex.map(lambda k: generate_shard(tmp_path / "par", cfg, k)[0], range(4)))
    assert shard_bytes(par) == ref


def test_gzip_shards(tmp_path: Path) -> None:
    cfg = SyntheticConfig(num_scenarios=2, num_shards=1, seed=1, compress=True)
    (path,) = generate_shards(tmp_path, cfg)
    assert path.name == shard_name(cfg, 0) and path.name.endswith(".gz")
    assert path.read_bytes()[:2] == b"\x1f\x8b"
    recs = list(read_records(path))
    assert [r.data for r in recs] == [make_scenario(cfg, i).SerializeToString(deterministic=True)
                                      for i in range(2)]


# ---------------------------------------------------------------- record format


def test_record_format(sample) -> None:
    sdc_last = []
    for s, t in sample:
        assert re.fullmatch(r"[0-9a-f]{16}", s.scenario_id)
        ts = np.array(s.timestamps_seconds)
        assert len(ts) == 91 and ts[0] == 0.0 and s.current_time_index == 10
        assert np.all(np.abs(np.diff(ts) - 0.1) < 2e-4) and not np.allclose(np.diff(ts), 0.1, atol=1e-7)
        assert all(len(tr.states) == 91 for tr in s.tracks)
        assert 0 <= s.sdc_track_index < len(s.tracks)
        sdc_last.append(s.sdc_track_index == len(s.tracks) - 1)
        assert len(s.dynamic_map_states) == 91
        assert 1 <= len(s.tracks_to_predict) <= 8
        idx = [r.track_index for r in s.tracks_to_predict]
        assert len(set(idx)) == len(idx)
        for r in s.tracks_to_predict:
            assert s.tracks[r.track_index].states[10].valid
            assert r.difficulty in (0, 1, 2)
        ids = {tr.id for tr in s.tracks}
        assert len(ids) == len(s.tracks) and set(s.objects_of_interest) <= ids
    assert 0.2 < np.mean(sdc_last) < 0.9  # the SDC is often, not always, the last track


def test_state_encoding_like_womd(sample) -> None:
    s = sample[0][0]
    n_invalid = 0
    headings = []
    for tr in s.tracks:
        for st in tr.states:
            if st.valid:
                assert st.ByteSize() == 59
                headings.append(st.heading)
            else:
                n_invalid += 1
                assert st.ByteSize() == 11 and st.center_z == -1.0
                assert not st.HasField("center_x") and not st.HasField("heading")
    assert n_invalid > 0
    xs = np.array([st.center_x for tr in s.tracks for st in tr.states if st.valid])
    assert np.abs(xs).min() > 100  # world coordinates, far from the origin
    allh = np.array([st.heading for sc, _ in sample[:40] for tr in sc.tracks for st in tr.states
                     if st.valid])
    assert 0.005 < np.mean(np.abs(allh) > np.pi) < 0.4  # some headings are not wrapped


# ---------------------------------------------------------------- the SDC


def test_sdc_kinematics(sample) -> None:
    for s, t in sample:
        vals, valid = track_array(s.tracks[s.sdc_track_index])
        ts = np.array(s.timestamps_seconds)
        length, width = vals[valid, 3], vals[valid, 4]
        assert np.all((length >= 4.5) & (length <= 5.3) & (width > 1.9) & (width < 2.4))
        k = np.flatnonzero(valid[:-1] & valid[1:])
        step = np.hypot(*(vals[k + 1, :2] - vals[k, :2]).T)
        speed = step / (ts[k + 1] - ts[k])
        v = np.hypot(vals[:, 7], vals[:, 8])
        assert np.all(step < 2.5), "no teleports"
        assert np.all(np.abs(speed - 0.5 * (v[k] + v[k + 1])) < 0.3), t.scenario_index
        assert v[valid].max() <= 20.5
        acc = (v[k + 1] - v[k]) / (ts[k + 1] - ts[k])
        assert np.abs(acc).max() < 7.0
        moving = k[speed > 2.0]
        if len(moving):  # heading is the direction of travel
            direction = np.arctan2(*(vals[moving + 1, :2] - vals[moving, :2]).T[::-1])
            assert np.abs(wrap(direction - vals[moving, 6])).max() < 0.15
            vdir = np.arctan2(vals[moving, 8], vals[moving, 7])
            assert np.abs(wrap(vdir - vals[moving, 6])).max() < 0.05


def _sdc_summary(s: pb.Scenario) -> dict:
    vals, valid = track_array(s.tracks[s.sdc_track_index])
    idx = np.flatnonzero(valid)
    v = np.hypot(vals[:, 7], vals[:, 8])
    h = np.unwrap(vals[idx, 6])
    cur = np.searchsorted(idx, 10)
    return dict(disp=float(np.hypot(*(vals[idx[-1], :2] - vals[idx[0], :2]))),
                v_first=v[idx[0]], v_last=v[idx[-1]],
                v_hist=v[:11][valid[:11]].max(), v_fut=v[11:][valid[11:]].max(),
                turn=float(np.degrees(h[-1] - h[min(cur, len(h) - 1)])),
                v_min=v[idx].min(), vals=vals, valid=valid)


def _road_direction(s: pb.Scenario, p: np.ndarray, heading: float) -> float:
    """Direction of the lane segment nearest to p that runs along `heading`."""
    best = (np.inf, heading)
    for f in s.map_features:
        if f.HasField("lane"):
            q = np.array([[a.x, a.y] for a in f.lane.polyline])
            d = np.diff(q, axis=0)
            ang = np.arctan2(d[:, 1], d[:, 0])
            dist = np.hypot(*(q[:-1] - p).T)
            ok = np.abs(wrap(ang - heading)) < 0.5
            if ok.any() and dist[ok].min() < best[0]:
                best = (dist[ok].min(), float(ang[ok][np.argmin(dist[ok])]))
    return best[1]


def test_maneuvers_match_kinematics(sample) -> None:
    seen = set()
    for s, t in sample:
        m = _sdc_summary(s)
        man = t.sdc_maneuver
        seen.add(man)
        assert (m["disp"] < 1.0) == (man == "static") == t.is_static, (t.scenario_index, man, m["disp"])
        if man == "brake_to_stop":
            assert m["v_first"] > 3.0 and m["v_last"] < 0.5
        elif man == "wait_at_red":
            assert m["v_hist"] < 0.3 and m["v_fut"] > 2.0 and t.has_traffic_lights
        elif man == "accelerate":
            assert m["v_fut"] - m["v_first"] > 3.0
        elif man == "cruise":
            assert m["v_min"] > 3.0
        elif man == "left_turn":
            assert 45 < m["turn"] < 135 and t.sdc_route == "left"
        elif man == "right_turn":
            assert -135 < m["turn"] < -45 and t.sdc_route == "right"
        elif man == "lane_change":
            assert t.layout in ("straight", "curve") and t.lane_change_to in ("left", "right")
            if t.layout == "straight":  # the SDC ends about one lane width aside
                vals, valid = m["vals"], m["valid"]
                idx = np.flatnonzero(valid)
                h0 = _road_direction(s, vals[idx[0], :2], vals[idx[0], 6])  # drivers wander
                d = vals[idx[-1], :2] - vals[idx[0], :2]
                lat = -d[0] * np.sin(h0) + d[1] * np.cos(h0)
                assert 2.5 < abs(lat) < 5.0 and np.sign(lat) == (1 if t.lane_change_to == "left" else -1)
    assert seen == set(MANEUVERS)


def test_junction_routes_share_history(sample) -> None:
    """At signalised junctions, approaches driving alike in the history go straight, left or
    right in the future: the goal matters."""
    routes = {}
    for s, t in sample:
        if t.control == "signal" and t.sdc_maneuver in ("cruise", "left_turn", "right_turn"):
            m = _sdc_summary(s)
            routes.setdefault(t.sdc_route, []).append(m["v_hist"])
    assert {"straight", "left", "right"} <= set(routes)
    assert all(np.median(v) > 2.0 for v in routes.values())  # all are driving at the current step


def test_static_and_gap_shares_match_truth() -> None:
    n = 200
    cfg = SyntheticConfig(num_scenarios=n, seed=21)
    truth = [generate_scenario(cfg, i)[1] for i in range(n)]
    static = np.mean([t.is_static for t in truth])
    gaps = np.mean([t.sdc_num_gaps > 0 for t in truth])
    assert 0.04 < static < 0.18 and 0.04 < gaps < 0.18
    cfg = SyntheticConfig(num_scenarios=60, seed=22, static_share=0.5, gap_share=0.6)
    lengths, at_current = [], []
    for i in range(60):
        s, t = generate_scenario(cfg, i)
        _, valid = track_array(s.tracks[s.sdc_track_index])
        idx = np.flatnonzero(valid)
        longest = int(np.diff(idx).max() - 1)
        assert longest == t.sdc_max_gap and bool(valid[10]) == t.sdc_valid_at_current
        assert valid[0] and valid[-1]  # gaps are interior
        assert (t.sdc_num_gaps > 0) == (longest > 0)
        if t.sdc_num_gaps:
            lengths.append(longest)
            at_current.append(not valid[10])
    lengths = np.array(lengths)
    assert (lengths <= 4).any() and (lengths > 4).any() and any(at_current) and not all(at_current)


def test_curation_filters_see_static_and_gaps() -> None:
    from womd_curation.curation import CurationConfig, curate_scenario
    from womd_curation.decode import decode_scenario

    cfg = SyntheticConfig(num_scenarios=30, seed=4, static_share=0.4, gap_share=0.4)
    for i in range(30):
        s, t = generate_scenario(cfg, i)
        (row,) = curate_scenario(decode_scenario(s.SerializeToString(deterministic=True)),
                                 CurationConfig())
        if not t.sdc_valid_at_current:
            assert row["reject_reason"] == "ego_invalid_at_current"
        elif t.sdc_max_gap > 4:
            assert row["reject_reason"] == "gap_too_long"
        elif t.is_static:
            assert row["reject_reason"] == "static"
        else:
            assert row["kept"], (i, row)


# ---------------------------------------------------------------- map and traffic lights


def test_map_features(sample) -> None:
    kinds = set()
    for s, t in sample[:60]:
        lanes = {f.id: f.lane for f in s.map_features if f.HasField("lane")}
        assert lanes
        for f in s.map_features:
            kinds.add(f.WhichOneof("feature_data"))
        for lane in lanes.values():
            p = np.array([[q.x, q.y] for q in lane.polyline])
            d = np.hypot(*np.diff(p, axis=0).T)
            assert 0.42 < d.mean() < 0.55 and d.max() < 0.6  # ~0.5 m, like WOMD
            assert set(lane.entry_lanes) <= set(lanes) and set(lane.exit_lanes) <= set(lanes)
            assert lane.type in (2, 3) and lane.speed_limit_mph > 0
            for e in lane.exit_lanes:  # connected lanes meet
                q = lanes[e].polyline[0]
                assert np.hypot(q.x - p[-1, 0], q.y - p[-1, 1]) < 0.05
        if t.layout.startswith("junction"):
            assert any(len(lane.exit_lanes) >= 2 for lane in lanes.values())  # choices at junctions
        zs = np.array([q.z for lane in lanes.values() for q in lane.polyline])
        assert np.ptp(zs) < 20 and np.abs(zs).max() < 400
    assert {"lane", "road_line", "road_edge", "crosswalk", "stop_sign"} <= kinds
    layouts = {t.layout for _, t in sample}
    assert layouts == {"straight", "curve", "junction3", "junction4"}


def test_traffic_lights_change(sample) -> None:
    changing = 0
    signalised = [(s, t) for s, t in sample if t.has_traffic_lights]
    assert len(signalised) >= 10
    for s, t in signalised:
        lanes = {f.id: f.lane for f in s.map_features if f.HasField("lane")}
        seq: dict[int, list[int]] = {}
        for d in s.dynamic_map_states:
            for ls in d.lane_states:
                seq.setdefault(ls.lane, []).append(ls.state)
                q = lanes[ls.lane].polyline[0]  # the stop point is where the junction lane starts
                assert abs(q.x - ls.stop_point.x) < 1e-6 and abs(q.y - ls.stop_point.y) < 1e-6
        assert all(len(v) == 91 for v in seq.values())
        states = {x for v in seq.values() for x in v}
        assert states <= {0, 1, 2, 3, 4, 5, 6} and {4, 6} & states
        changing += any(len(set(v)) > 1 for v in seq.values())
        for v in seq.values():  # a go light turns to caution before stop
            for a, b in zip(v[:-1], v[1:]):
                assert not (a == 6 and b == 4) and not (a == 3 and b == 1)
    assert changing >= 0.4 * len(signalised)


# ---------------------------------------------------------------- other agents


def test_other_agents(sample) -> None:
    types, parked, waiting, partial = set(), 0, 0, 0
    for s, t in sample[:60]:
        lane_pts = np.array([[q.x, q.y] for f in s.map_features if f.HasField("lane")
                             for q in f.lane.polyline])
        for k, tr in enumerate(s.tracks):
            types.add(tr.object_type)
            vals, valid = track_array(tr)
            partial += not valid.all()
            if k == s.sdc_track_index or tr.object_type != 1 or valid.sum() < 30:
                continue
            xy = vals[valid, :2]
            move = np.hypot(*(xy - xy[0]).T)
            off_lane = np.hypot(*(lane_pts - xy[0]).T).min()
            if move.max() < 0.5 and off_lane > 1.5:  # parked beside the lanes
                parked += 1
            v = np.hypot(vals[:, 7], vals[:, 8])
            if valid[:11].all() and v[:11].max() < 0.3 and v[11:][valid[11:]].max() > 2.0 and off_lane < 0.8:
                waiting += 1  # stood in a lane during the history, moves in the future
            if tr.object_type == 1:
                dims = vals[valid, 3:6].mean(axis=0)
                assert 3.5 < dims[0] < 13 and 1.6 < dims[1] < 2.8 and 1.2 < dims[2] < 3.8
    assert {1, 2, 3} <= types
    assert parked > 20 and waiting > 3 and partial > 100


def test_pedestrian_and_cyclist_sizes(sample) -> None:
    for s, _ in sample[:30]:
        for tr in s.tracks:
            if tr.object_type in (2, 3):
                vals, valid = track_array(tr)
                ln, wd, ht = vals[valid, 3:6].mean(axis=0)
                speed = np.hypot(vals[valid, 7], vals[valid, 8])
                assert speed.max() < (2.5 if tr.object_type == 2 else 9.0)
                assert (0.3 < ln < 1.3 and 0.3 < wd < 1.2 and 1.3 < ht < 2.1) if tr.object_type == 2 \
                    else (1.4 < ln < 2.1 and 0.5 < wd < 1.1)


# ---------------------------------------------------------------- real size


def test_real_size_preset() -> None:
    cfg = SyntheticConfig(num_scenarios=2, size="real", seed=0)
    for i in range(2):
        s = make_scenario(cfg, i)
        data = s.SerializeToString(deterministic=True)
        assert 0.4e6 <= len(data) <= 2.5e6
        assert 37 <= len(s.tracks) <= 257 and 200 <= len(s.map_features) <= 650
        lanes = [f.lane for f in s.map_features if f.HasField("lane")]
        assert len(lanes) > len(s.map_features) / 3
        npts = [len(lane.polyline) for lane in lanes]
        assert 15 <= np.median(npts) <= 60
        p = np.array([[q.x, q.y] for q in lanes[0].polyline])
        assert 0.45 < np.hypot(*np.diff(p, axis=0).T).mean() < 0.55


# ---------------------------------------------------------------- how the world moves (issue 30)


def test_moves_like_real_womd() -> None:
    """The realism statistics of REAL_WOMD_STATS.md on 80 small scenarios (noisy at this
    size: wide bounds around the 19 real scenarios' p50 / p90). The generator before issue 30
    wrote exact SDC states (jitter p50 0.001 m), put egos on the centreline (0.000 m), moved
    a quarter of the complete vehicles and turned them 0.16 rad at the median."""
    from womd_curation.decode import decode_scenario
    from womd_curation.realism import MotionStats, scenario_stats, summary

    cfg = SyntheticConfig(num_scenarios=80, seed=2)
    s = summary(MotionStats.concat([scenario_stats(decode_scenario(
        generate_scenario(cfg, i)[0].SerializeToString(deterministic=True))) for i in range(80)]))
    assert 0.32 < s["moving_share"][0] < 0.6  # real 0.42
    assert 0.006 < s["jitter_rms"][0] < 0.015 and 0.012 < s["jitter_rms"][1] < 0.03  # 0.010 / 0.019
    assert 0.015 < s["heading_change"][0] < 0.06  # real 0.032
    assert 3.5 < s["cv_ade"][0] < 9.0 and 9.0 < s["cv_fde"][0] < 26.0  # real 6.1, 16.0
    assert 0.12 < s["ego_distance"][0] < 0.45 and 0.6 < s["ego_distance"][1] < 2.5  # 0.28 / 1.31
