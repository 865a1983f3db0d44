"""Feature extraction on the real WOMD sample: tracks_to_predict vehicles 42 and 43 as egos."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from features import (AGENT_CHANNELS, FeatureConfig, extract_sample, prepare_scene,
                      sample_arrays, sample_summary)
from features.parked import parked_flags
from test_features_util import with_future, world_from_ego
from womd_curation import FeatureKind, iter_scenarios

EGOS = (42, 43)
CFG = FeatureConfig()
A = {n: i for i, n in enumerate(AGENT_CHANNELS)}


@pytest.fixture(scope="module")
def scenario(real_sample_path):
    (rec,) = list(iter_scenarios(real_sample_path))
    return rec.scenario


@pytest.fixture(scope="module")
def samples(scenario):
    return {e: extract_sample(scenario, e, CFG) for e in EGOS}


def ego_pose(scenario, e):
    t, c = scenario.tracks, scenario.current_time_index
    return float(t.x[e, c]), float(t.y[e, c]), float(t.wrapped_heading()[e, c])


def segments_world(scenario, kind=FeatureKind.LANE):
    mf = scenario.map_features
    a, b = [], []
    for f in mf.indices_of(kind):
        p = mf.points_of(f)[:, :2]
        a.append(p[:-1])
        b.append(p[1:])
    return np.concatenate(a), np.concatenate(b)


def dist_to_segments(p, a, b):
    """(n,) distance of points p (n, 2) to the nearest of segments a -> b (m, 2)."""
    d = b - a
    ll = np.maximum((d * d).sum(1), 1e-12)
    w = p[:, None, :] - a[None]
    t = np.clip((w * d[None]).sum(-1) / ll, 0, 1)
    return np.linalg.norm(w - t[..., None] * d[None], axis=-1).min(1)


def test_schema_and_finite(samples):
    for smp in samples.values():
        assert [s.name for s in sample_arrays(CFG)] == list(smp)
        for spec in sample_arrays(CFG):
            arr = smp[spec.name]
            assert arr.shape == spec.shape and arr.dtype == spec.dtype, spec.name
            if arr.dtype.kind == "f":
                assert np.isfinite(arr).all(), spec.name


@pytest.mark.parametrize("e", EGOS)
def test_positions_rotate_back_to_world(scenario, samples, e):
    t, cur = scenario.tracks, scenario.current_time_index
    smp = samples[e]
    x0, y0, h0 = ego_pose(scenario, e)
    # Ego history and future (valid steps) give the proto's world coordinates.
    hv = smp["ego_history_valid"]
    steps = np.arange(cur - 10, cur + 1)
    np.testing.assert_array_equal(hv, t.valid[e, steps])
    back = world_from_ego(smp["ego_history"][hv, :2], x0, y0, h0)
    np.testing.assert_allclose(back[:, 0], t.x[e, steps][hv], atol=1e-4, rtol=0)
    np.testing.assert_allclose(back[:, 1], t.y[e, steps][hv], atol=1e-4, rtol=0)
    fv = smp["future_valid"]
    fsteps = np.arange(cur + 1, cur + 81)
    np.testing.assert_array_equal(fv, t.valid[e, fsteps])
    back = world_from_ego(smp["future"][fv], x0, y0, h0)
    np.testing.assert_allclose(back[:, 0], t.x[e, fsteps][fv], atol=1e-4, rtol=0)
    np.testing.assert_allclose(back[:, 1], t.y[e, fsteps][fv], atol=1e-4, rtol=0)
    # Current step: origin, heading (1, 0), velocity rotated.
    np.testing.assert_allclose(smp["ego_history"][-1, :4], [0, 0, 1, 0], atol=1e-6)
    speed = np.hypot(t.velocity_x[e, cur], t.velocity_y[e, cur])
    np.testing.assert_allclose(np.hypot(*smp["ego_history"][-1, 4:6]), speed, rtol=1e-5)
    # Headings relative to the current one.
    h = t.wrapped_heading()[e, steps][hv] - h0
    np.testing.assert_allclose(smp["ego_history"][hv, 2], np.cos(h), atol=1e-6)
    np.testing.assert_allclose(smp["ego_history"][hv, 3], np.sin(h), atol=1e-6)
    fh = smp["future_heading"][fv]
    dh = (t.wrapped_heading()[e, fsteps][fv] - h0 - fh + np.pi) % (2 * np.pi) - np.pi
    np.testing.assert_allclose(dh, 0, atol=1e-5)

    # Agents: each is a distinct other track valid now, at its world position and velocity.
    av = smp["agents_valid"]
    ag = smp["agents"][av]
    back = world_from_ego(ag[:, :2], x0, y0, h0)
    vback = world_from_ego(ag[:, 2:4], 0.0, 0.0, h0)
    d = np.hypot(back[:, None, 0] - t.x[None, :, cur], back[:, None, 1] - t.y[None, :, cur])
    match = d.argmin(1)
    assert d.min(1).max() < 1e-4
    assert len(set(match.tolist())) == len(match) and e not in match
    assert t.valid[match, cur].all()
    np.testing.assert_allclose(vback[:, 0], t.velocity_x[match, cur], atol=1e-4)
    np.testing.assert_allclose(vback[:, 1], t.velocity_y[match, cur], atol=1e-4)
    yaw = t.wrapped_heading()[match, cur] - h0
    np.testing.assert_allclose(ag[:, A["cos_yaw"]], np.cos(yaw), atol=1e-6)
    np.testing.assert_allclose(ag[:, A["sin_yaw"]], np.sin(yaw), atol=1e-6)
    np.testing.assert_allclose(ag[:, A["length"]], t.length[match, cur])
    np.testing.assert_array_equal(ag[:, A["is_vehicle"]], t.object_type[match] == 1)
    np.testing.assert_array_equal(ag[:, A["is_pedestrian"]], t.object_type[match] == 2)
    np.testing.assert_array_equal(
        ag[:, A["is_parked"]], parked_flags(t, match, cur, CFG, map_features=scenario.map_features))

    # Map points lie on the world's lane centerlines or road edges, as their kind says.
    mv = smp["map_valid"]
    for kind, channel in ((FeatureKind.LANE, 4), (FeatureKind.ROAD_EDGE, 6)):
        of_kind = mv & (smp["map"][:, 0, channel] == 1)
        assert of_kind.any()
        pts = world_from_ego(smp["map"][of_kind, :, :2], x0, y0, h0).reshape(-1, 2)
        a, b = segments_world(scenario, kind)
        assert dist_to_segments(pts, a, b).max() < 1e-4


@pytest.mark.parametrize("e", EGOS)
def test_agents_nearest_inside_box(scenario, samples, e):
    t, cur = scenario.tracks, scenario.current_time_index
    smp = samples[e]
    av = smp["agents_valid"]
    n = int(av.sum())
    assert av[:n].all() and not av[n:].any()
    assert not smp["agents"][n:].any()
    x, y = smp["agents"][:n, 0], smp["agents"][:n, 1]
    assert ((x >= -CFG.agent_box_behind_m) & (x <= CFG.agent_box_ahead_m)).all()
    assert (np.abs(y) <= CFG.agent_box_side_m).all()
    dist = np.hypot(x, y)
    assert (np.diff(dist) >= -1e-5).all()
    # Brute force over all other tracks valid now: the same number and the same distances.
    x0, y0, h0 = ego_pose(scenario, e)
    dx, dy = t.x[:, cur] - x0, t.y[:, cur] - y0
    ex, ey = np.cos(h0) * dx + np.sin(h0) * dy, -np.sin(h0) * dx + np.cos(h0) * dy
    inside = (t.valid[:, cur] & (ex >= -15) & (ex <= 80) & (np.abs(ey) <= 30)
              & (np.arange(t.num_tracks) != e))
    expect = np.sort(np.hypot(ex, ey)[inside])[:CFG.num_agents]
    np.testing.assert_allclose(dist, expect, atol=1e-4)
    assert n == min(CFG.num_agents, int(inside.sum()))


@pytest.mark.parametrize("e", EGOS)
def test_map_polylines_even_sorted(samples, e):
    smp = samples[e]
    mv = smp["map_valid"]
    assert mv.all()  # 199 lanes: more than 64 pieces
    m = smp["map"]
    # Evenly resampled: equal spacing along each lane (lanes are ~0.5 m-sampled, so chords
    # match arc steps closely), at most max_length / (K - 1) on every polyline.
    # Road edges are drawn coarser, with corners, where chords are shorter than the arc.
    step = np.linalg.norm(np.diff(m[:, :, :2], axis=1), axis=-1)
    lanes = m[:, 0, 4] == 1
    mean = step[lanes].mean(1, keepdims=True)
    assert (np.abs(step[lanes] - mean) <= 0.02 * mean + 2e-3).all()
    assert step.max() <= CFG.map_polyline_max_length_m / (CFG.points_per_polyline - 1) + 1e-3
    # Directions are unit vectors along the polyline.
    np.testing.assert_allclose(np.hypot(m[..., 2], m[..., 3]), 1.0, atol=1e-5)
    chord = np.diff(m[:, :, :2], axis=1)
    cosang = (chord * m[:, :-1, 2:4]).sum(-1) / np.maximum(step, 1e-9)
    assert np.median(cosang) > 0.999
    # Sorted by distance: resampled minima are within half a spacing of the true order.
    r = np.hypot(m[..., 0], m[..., 1]).min(1)
    half = CFG.map_polyline_max_length_m / (CFG.points_per_polyline - 1) / 2
    suffix_min = np.minimum.accumulate(r[::-1])[::-1]
    assert (r <= suffix_min + half + 1e-4).all()
    # Lanes and road edges (the default map), each with its kind channel set.
    kinds = m[:, 0, 4:11]
    np.testing.assert_array_equal(kinds.sum(1), 1)
    assert kinds[:, 0].any() and kinds[:, 2].any() and not kinds[:, [1, 3, 4, 5, 6]].any()


def test_signal_channel_matches_current_step(scenario):
    """The SDC (82) sits at the light: its sample carries the states of step 10."""
    smp = extract_sample(scenario, 82, CFG)
    m = smp["map"][smp["map_valid"]][:, 0]
    has = m[:, 12] == 1
    assert has.any()
    sig = scenario.signals
    states_now = set(sig.state[sig.at_step(scenario.current_time_index)].tolist())
    assert set(m[has, 16].astype(int).tolist()) <= states_now
    np.testing.assert_array_equal(m[has, 13], np.isin(m[has, 16], [1, 4, 7]))
    np.testing.assert_array_equal(m[has, 15], np.isin(m[has, 16], [3, 6]))
    assert (m[~has, 12:17] == 0).all()


def test_future_gaps_interpolated_mask_keeps_truth(scenario, samples):
    """Track 43 is invalid at future steps 16-18, 30, 76-77 (interior) and 86-90 (trailing)."""
    smp = samples[43]
    cur = scenario.current_time_index
    fv = smp["future_valid"]
    np.testing.assert_array_equal(np.flatnonzero(~fv) + cur + 1, [16, 17, 18, 30, 76, 77,
                                                                   86, 87, 88, 89, 90])
    f = smp["future"].astype(np.float64)
    i = lambda step: step - cur - 1  # noqa: E731
    for k, step in enumerate((16, 17, 18), start=1):
        np.testing.assert_allclose(f[i(step)], f[i(15)] + (f[i(19)] - f[i(15)]) * k / 4,
                                   atol=1e-4)
    np.testing.assert_allclose(f[i(30)], (f[i(29)] + f[i(31)]) / 2, atol=1e-4)
    np.testing.assert_allclose(f[i(76)], f[i(75)] + (f[i(78)] - f[i(75)]) / 3, atol=1e-4)
    # Trailing steps hold the last valid position.
    np.testing.assert_array_equal(f[i(86):], np.broadcast_to(f[i(85)], (5, 2)))
    # Goals: 1..5 s are valid (2 s = step 30 falls in a filled gap); 8 s is after the last
    # valid step: invalid and zero.
    np.testing.assert_array_equal(smp["goal_route_valid"], [True] * 5)
    np.testing.assert_allclose(smp["goal_route"], f[[i(s) for s in (20, 30, 40, 50, 60)]])
    assert not smp["goal_endpoint_valid"] and not smp["goal_endpoint"].any()
    s42 = samples[42]
    assert s42["future_valid"].all() and s42["goal_endpoint_valid"]
    np.testing.assert_array_equal(s42["goal_endpoint"], s42["future"][-1])


def test_summary_values(scenario, samples):
    t, cur = scenario.tracks, scenario.current_time_index
    s = sample_summary(samples[42])
    assert s["ego_speed_mps"] == pytest.approx(np.hypot(t.velocity_x[42, cur],
                                                        t.velocity_y[42, cur]), rel=1e-5)
    xy = np.stack([t.x[42, cur:], t.y[42, cur:]], 1)
    assert s["future_path_length_m"] == pytest.approx(
        np.linalg.norm(np.diff(xy, axis=0), axis=1).sum(), abs=1e-3)
    assert s["num_agents"] == int(samples[42]["agents_valid"].sum())
    assert s["num_map_polylines"] == 64
    s43 = sample_summary(samples[43])
    assert s43["maneuver"] == "straight" and s43["num_future_valid"] == 69
    assert s43["future_path_length_m"] > 100


def test_context_is_causal(scenario, samples):
    """Replacing every track's future (states and validity) changes no context array."""
    rng = np.random.default_rng(0)
    noisy = replace(scenario, tracks=with_future(scenario.tracks, rng))
    for e in EGOS:
        smp = extract_sample(noisy, e, CFG)
        for name in ("ego_history", "ego_history_valid", "agents", "agents_valid", "map",
                     "map_valid"):
            np.testing.assert_array_equal(smp[name], samples[e][name], err_msg=name)
        assert not np.array_equal(smp["future"], samples[e]["future"])
    # full_track reads the future: some flags change.
    t, cur = scenario.tracks, scenario.current_time_index
    idx = np.flatnonzero(t.valid[:, cur])
    ft = FeatureConfig(parked_rule="full_track")
    assert (parked_flags(t, idx, cur, ft) != parked_flags(noisy.tracks, idx, cur, ft)).any()


def test_causal_and_full_track_differ_on_queued_cars(scenario):
    """Cars queued at the light on their lanes stay still for 9.1 s: full_track calls them
    parked, the causal rule does not; cars in the lot are parked under both."""
    t, cur = scenario.tracks, scenario.current_time_index
    idx = np.flatnonzero(t.valid[:, cur] & (t.object_type == 1))
    causal = parked_flags(t, idx, cur, CFG, map_features=scenario.map_features)
    full = parked_flags(t, idx, cur, FeatureConfig(parked_rule="full_track"))
    assert (causal <= full).all()  # here no parked car pulls out
    assert causal.sum() >= 5 and full.sum() >= causal.sum() + 5


def test_deterministic(scenario, samples):
    scene = prepare_scene(scenario, CFG)
    for e in EGOS:
        again = extract_sample(scenario, e, CFG, scene=scene)
        for name, arr in samples[e].items():
            assert arr.tobytes() == again[name].tobytes(), name


def test_ego_not_valid_raises(scenario):
    with pytest.raises(ValueError, match="out of range"):
        extract_sample(scenario, 1000, CFG)
    t = scenario.tracks
    valid = t.valid.copy()
    valid[43, scenario.current_time_index] = False
    bad = replace(scenario, tracks=replace(t, valid=valid))
    with pytest.raises(ValueError, match="not valid at the current step"):
        extract_sample(bad, 43, CFG)
