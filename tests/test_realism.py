"""womd_curation.realism and benchmarks/realism.py: the motion statistics of REAL_WOMD_STATS.md
on a hand-made scenario whose values are known, on the real samples, and the command line."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from womd_curation.proto import scenario_pb2 as pb
from womd_curation.realism import WOMD19, compare, markdown, resolve, shard_stats, summary
from womd_curation.tfrecord import write_records

REPO = Path(__file__).resolve().parents[1]
SAMPLES = REPO.parent / "shared" / "womd_samples"
T = np.arange(91) * 0.1 - 1.0  # seconds from the current step (index 10)
E = 0.01  # jitter (m) of track 3: +E, +E, -E, -E, ...
JITTER = E * np.where(np.arange(91) % 4 < 2, 1.0, -1.0)


def _track(pb_s: pb.Scenario, tid: int, otype: int, x, y, heading, vx, vy, valid=None) -> None:
    tr = pb_s.tracks.add(id=tid, object_type=otype)
    valid = np.ones(91, bool) if valid is None else valid
    for k in range(91):
        if valid[k]:
            tr.states.add(center_x=float(x[k]), center_y=float(y[k]), center_z=0.0, length=4.5,
                          width=2.0, height=1.6, heading=float(heading[k]), velocity_x=float(vx[k]),
                          velocity_y=float(vy[k]), valid=True)
        else:
            tr.states.add(center_z=-1.0, valid=False)


def _lane(pb_s: pb.Scenario, fid: int, pts: np.ndarray, lane_type: int) -> None:
    f = pb_s.map_features.add(id=fid)
    f.lane.type = lane_type
    for p in pts:
        f.lane.polyline.add(x=float(p[0]), y=float(p[1]), z=0.0)


def hand_made() -> pb.Scenario:
    """Tracks (all vehicles unless said):
    0 SDC, 10 m/s along y = 0.5 (a bike lane lies exactly there, a car lane at y = 0);
    1 accelerating at 1 m/s^2 from 5 m/s along y = -3.5 (tracks_to_predict);
    2 on a circle of radius 40 m at 5 m/s, history invalid;
    3 8 m/s along y = 10 with JITTER across the path;
    4 parked; 5 moving, one invalid future step; 6 a walking pedestrian (tracks_to_predict);
    7 0.5 m/s (4 m in 8 s, not moving); tracks_to_predict also holds 4."""
    s = pb.Scenario(scenario_id="hand", current_time_index=10, sdc_track_index=0)
    s.timestamps_seconds.extend((T + 1.0).tolist())
    zero, one = np.zeros(91), np.ones(91)
    _track(s, 100, 1, 10 * T, 0.5 * one, zero, 10 * one, zero)
    tp = np.maximum(T, 0.0)  # accelerates from the current step on
    x1 = np.where(T < 0, 5 * T, 5 * tp + 0.5 * tp * tp)
    _track(s, 101, 1, x1, -3.5 * one, zero, 5 + tp, zero)
    w = 5.0 / 40.0
    valid2 = T >= 0
    _track(s, 102, 1, 40 * np.sin(w * T), 40 * (1 - np.cos(w * T)), w * T, 5 * np.cos(w * T),
           5 * np.sin(w * T), valid2)
    _track(s, 103, 1, 8 * T, 10 + JITTER, zero, 8 * one, zero)
    _track(s, 104, 1, 50 * one, -8 * one, zero, zero, zero)
    valid5 = np.ones(91, bool)
    valid5[40] = False
    _track(s, 105, 1, 10 * T, -20 * one, zero, 10 * one, zero, valid5)
    _track(s, 106, 2, 1.4 * T, 30 * one, zero, 1.4 * one, zero)
    _track(s, 107, 1, 0.5 * T, -30 * one, zero, 0.5 * one, zero)
    for i in (1, 4, 6):
        s.tracks_to_predict.add(track_index=i)
    xs = np.arange(-100.0, 300.0, 0.5)
    _lane(s, 1, np.column_stack((xs, 0 * xs)), 2)
    _lane(s, 2, np.column_stack((xs, 0 * xs + 0.5)), 3)  # bike lane: not a centreline here
    _lane(s, 3, np.array([[5000.0, 5000.0]]), 2)  # a one-point lane, far away
    return s


@pytest.fixture(scope="module")
def shard(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("realism") / "hand.tfrecord"
    write_records(path, [hand_made().SerializeToString()])
    return path


def _sg_reference(values: np.ndarray) -> tuple[float, float]:
    """Smoothed centre value and third derivative (per step^3) of a cubic least-squares fit
    over an 11-value window, by numpy's polyfit (independent of scipy's Savitzky-Golay)."""
    p = np.polyfit(np.arange(-5, 6), values, 3)
    return float(np.polyval(p, 0.0)), float(6 * p[0])


def test_known_values(shard: Path) -> None:
    st = shard_stats([shard])
    assert st.scenarios == 1 and st.complete == 6 and st.moving == 4  # tracks 0-3 of 0-4, 7
    tp = np.arange(1, 81) * 0.1
    np.testing.assert_allclose(st.speed_now, [10, 5, 5, 8], atol=1e-6)
    np.testing.assert_allclose(st.displacement[[0, 1, 3]], [80, 72, 64], atol=1e-4)
    lateral = np.abs(JITTER[11:] - JITTER[10])
    np.testing.assert_allclose(st.cv_ade[[0, 1, 3]], [0, np.mean(0.5 * tp * tp), lateral.mean()],
                               atol=1e-6)
    np.testing.assert_allclose(st.cv_fde[[0, 1, 3]], [0, 32, lateral[-1]], atol=1e-6)
    w = 5 / 40
    circle = np.column_stack((40 * np.sin(w * tp), 40 * (1 - np.cos(w * tp))))
    err = np.hypot(*(circle - np.column_stack((5 * tp, 0 * tp))).T)
    assert st.cv_ade[2] == pytest.approx(err.mean(), abs=1e-4)
    assert st.cv_fde[2] == pytest.approx(err[-1], abs=1e-4)
    np.testing.assert_allclose(st.heading_change, [0, 0, 1.0, 0], atol=1e-6)
    np.testing.assert_allclose(st.max_dv, [0, 1, 0, 0], atol=1e-5)
    # polynomials up to cubic fit exactly (the circle nearly); the jitter leaves a residual
    fits = [_sg_reference(JITTER[k - 5:k + 6]) for k in range(16, 86)]
    resid = JITTER[16:86] - np.array([f[0] for f in fits])
    np.testing.assert_allclose(st.jitter_rms, [0, 0, 0, np.sqrt(np.mean(resid ** 2))], atol=1e-5)
    assert st.jitter_rms[3] > 0.5 * E
    jerk = max(abs(f[1]) for f in fits) / 0.1 ** 3
    assert jerk > 0.5 and st.max_jerk[3] == pytest.approx(jerk, rel=1e-4)
    np.testing.assert_allclose(st.max_jerk[:3], [0, 0, 5 * w * w], atol=1e-4)  # circle: v w^2
    # egos: the SDC and track 1 (track 4 does not move, track 6 is a pedestrian)
    np.testing.assert_allclose(np.sort(st.ego_distance), [0.5] * 80 + [3.5] * 80, atol=1e-9)
    np.testing.assert_allclose(np.sort(st.ego_max_distance), [0.5, 3.5], atol=1e-9)


def test_summary_and_table(shard: Path) -> None:
    st = shard_stats(resolve(str(shard)))
    s = summary(st)
    assert s["moving_share"] == (pytest.approx(4 / 6),)
    assert s["off_centreline_share"] == (0.5,)
    assert s["egos"] == 2
    fde = np.sort(st.cv_fde)  # [0, lateral jitter, circle, 32]: p50 halfway, p90 by 0.7
    assert s["cv_fde"] == pytest.approx((fde[1:3].mean(), fde[2] + 0.7 * (fde[3] - fde[2])))
    rows = {r["key"]: r for r in compare(WOMD19, s)}
    assert rows["moving_share"]["ratio"][0] == pytest.approx((4 / 6) / 0.42)
    assert rows["moving_share"]["within"] is False and rows["moving_share"]["target"]
    same = compare(s, s)
    assert all(r["within"] for r in same if r["key"] not in ("heading_change", "cv_ade",
                                                             "cv_fde", "jitter_rms", "max_dv",
                                                             "max_jerk"))  # p50 zero: no ratio
    table = markdown(WOMD19, s, ("real", "hand"))
    assert "| moving share of complete vehicles | 0.420 | 0.667 | 1.59 | MISS (target) |" in table


def test_resolve_several(shard: Path, tmp_path: Path) -> None:
    other = tmp_path / "b.tfrecord"
    other.write_bytes(shard.read_bytes())
    assert resolve(f"{shard},{other}") == [shard, other]
    assert shard_stats(resolve(f"{shard},{other}")).complete == 12


@pytest.mark.skipif(not SAMPLES.is_dir(), reason=f"real WOMD samples not found at {SAMPLES}")
def test_real_samples_reproduce_the_stats_file() -> None:
    """The five shared real scenarios (the stats file measured 19, these among them)."""
    s = summary(shard_stats(resolve(str(SAMPLES))))
    assert (s["scenarios"], s["complete"], s["moving"], s["egos"]) == (5, 84, 49, 19)
    assert s["jitter_rms"][0] == pytest.approx(0.010, abs=0.001)
    assert s["max_jerk"][0] == pytest.approx(3.3, abs=0.1)
    assert s["ego_distance"][0] == pytest.approx(0.23, abs=0.01)


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(REPO / "benchmarks" / "realism.py"), *args],
                          capture_output=True, text=True, cwd=REPO, timeout=120)


def test_cli(shard: Path, tmp_path: Path) -> None:
    h = _cli("--help")
    assert h.returncode == 0 and "SHARDS_A" in h.stdout and "womd19" in h.stdout
    out = tmp_path / "rows.json"
    r = _cli("womd19", str(shard), "--labels", "real,hand", "--json", str(out))
    assert r.returncode == 0, r.stderr
    assert "| real p50 / p90 | hand p50 / p90 |" in r.stdout and out.is_file()
    bad = _cli(str(shard), str(tmp_path / "missing"))
    assert bad.returncode == 1 and "missing" in bad.stderr
    assert len(bad.stderr.strip().splitlines()) == 1 and "Traceback" not in bad.stderr
