"""Map polylines on hand-built maps: resampling, splitting, degenerate input, selection,
kinds and signals; the evaluation-only road edges' heights and piece ends."""

from __future__ import annotations

import numpy as np
import pytest

from features import MAP_CHANNELS, FeatureConfig, extract_sample
from test_features_util import LANE, lane_points, make_scenario, make_signals, moving_track
from womd_curation import FeatureKind, SignalState

C = {n: i for i, n in enumerate(MAP_CHANNELS)}
EGO = moving_track(0, 0, 0.0, 5.0)  # at the origin heading +x: ego frame = world frame


def sample(features, signals=None, **cfg):
    config = FeatureConfig(**cfg)
    return extract_sample(make_scenario([EGO], features, signals), 0, config)


def valid_map(smp):
    return smp["map"][smp["map_valid"]]


def test_l_shaped_lane_even_arc_length():
    # (0,0) -> (10,0) -> (10,10): 20 m, given by 3 vertices only.
    smp = sample([(LANE, 2, [(0, 0), (10, 0), (10, 10)])], num_map_polylines=4)
    m = valid_map(smp)
    assert m.shape[0] == 1
    s = np.linspace(0, 20, 10)
    expect = np.where(s[:, None] <= 10, np.stack([s, 0 * s], 1),
                      np.stack([10 + 0 * s, s - 10], 1))
    np.testing.assert_allclose(m[0, :, :2], expect, atol=1e-5)
    # Direction of the segment each point lies on (the corner point, s = 10 exactly, is not
    # a sample: 20 / 9 steps).
    np.testing.assert_allclose(m[0, :, 2:4], np.where(s[:, None] < 10, [1, 0], [0, 1]), atol=1e-6)


def test_long_polyline_split_into_equal_pieces():
    smp = sample([(LANE, 2, lane_points(-25, 0, 25, 0))], map_polyline_max_length_m=20.0)
    m = valid_map(smp)
    assert m.shape[0] == 3  # ceil(50 / 20) pieces of 16.67 m
    starts = np.sort(m[:, 0, 0])
    np.testing.assert_allclose(starts, [-25, -25 + 50 / 3, -25 + 100 / 3], atol=1e-4)
    np.testing.assert_allclose(np.diff(m[:, :, 0], axis=1), 50 / 3 / 9, atol=1e-4)
    # Nearest first: the middle piece holds the ego.
    np.testing.assert_allclose(m[0, 0, 0], -25 + 50 / 3, atol=1e-4)
    whole = valid_map(sample([(LANE, 2, lane_points(-25, 0, 25, 0))],
                             map_polyline_max_length_m=0.0))
    assert whole.shape[0] == 1
    np.testing.assert_allclose(whole[0, :, 0], np.linspace(-25, 25, 10), atol=1e-4)


def test_degenerate_polylines_are_finite():
    feats = [
        (LANE, 2, [(0, 1), (0, 1), (5, 1), (5, 1), (5, 1), (10, 1), (10, 1)]),  # duplicates
        (LANE, 2, [(3, 3)]),                 # a single point
        (LANE, 2, [(4, 4), (4, 4), (4, 4)]),  # zero length
        (FeatureKind.STOP_SIGN, 0, [(6, -2)]),
        (FeatureKind.STOP_SIGN, 0, np.zeros((0, 2))),  # no position: skipped
        (FeatureKind.CROSSWALK, 0, [(20, -2), (24, -2), (24, 2), (20, 2)]),
    ]
    smp = sample(feats, map_feature_types=("lane", "stop_sign", "crosswalk"))
    m = smp["map"]
    assert np.isfinite(m).all()
    assert int(smp["map_valid"].sum()) == 5
    by_first = {tuple(np.round(p[0, :2], 3)): p for p in valid_map(smp)}
    dup = by_first[(0.0, 1.0)]
    np.testing.assert_allclose(dup[:, 0], np.linspace(0, 10, 10), atol=1e-5)
    np.testing.assert_allclose(dup[:, 2:4], np.broadcast_to([1, 0], (10, 2)), atol=1e-6)
    for key in ((3.0, 3.0), (4.0, 4.0), (6.0, -2.0)):
        p = by_first[key]
        np.testing.assert_allclose(p[:, :2], np.broadcast_to(key, (10, 2)))
        assert not p[:, 2:4].any()
    stop = by_first[(6.0, -2.0)]
    assert stop[0, C["is_stop_sign"]] == 1 and stop[0, C["is_lane"]] == 0
    cw = by_first[(20.0, -2.0)]
    assert cw[0, C["is_crosswalk"]] == 1
    # The ring is closed: 16 m perimeter, first point = last point, 16/9 m apart.
    np.testing.assert_allclose(cw[-1, :2], cw[0, :2], atol=1e-5)
    np.testing.assert_allclose(np.abs(np.diff(cw[:, :2], axis=0)).sum(1), 16 / 9, atol=1e-5)


def test_nearest_selection_matches_brute_force():
    rng = np.random.default_rng(3)
    feats, mins = [], []
    for _ in range(40):
        c = rng.uniform(-60, 60, 2)
        a = rng.uniform(0, 2 * np.pi)
        pts = lane_points(*c, *(c + rng.uniform(2, 15) * np.array([np.cos(a), np.sin(a)])))
        feats.append((LANE, 2, pts))
        mins.append(np.hypot(pts[:, 0], pts[:, 1]).min())
    smp = sample(feats, num_map_polylines=12)
    m = valid_map(smp)
    assert m.shape[0] == 12
    order = np.argsort(mins, kind="stable")[:12]
    expect_first = np.array([feats[i][2][0] for i in order])
    np.testing.assert_allclose(m[:, 0, :2], expect_first, atol=1e-5)


def test_padding_and_empty_map():
    smp = sample([(LANE, 2, lane_points(0, 0, 10, 0))], num_map_polylines=5)
    np.testing.assert_array_equal(smp["map_valid"], [True, False, False, False, False])
    assert not smp["map"][1:].any()
    none = sample([])
    assert not none["map_valid"].any() and not none["map"].any()


def test_kinds_selection_and_type_code():
    feats = [(LANE, 1, lane_points(0, 0, 10, 0)),
             (FeatureKind.ROAD_LINE, 7, lane_points(0, 2, 10, 2)),
             (FeatureKind.ROAD_EDGE, 1, lane_points(0, -4, 10, -4))]
    lanes_only = valid_map(sample(feats, map_feature_types=("lane",)))     # the paper's map
    assert lanes_only.shape[0] == 1 and (lanes_only[..., C["type_code"]] == 1).all()
    default = valid_map(sample(feats))                                       # lanes, road edges
    np.testing.assert_array_equal(default[:, 0, C["is_road_edge"]], [0, 1])
    allk = valid_map(sample(feats, map_feature_types=("lane", "road_line", "road_edge")))
    assert allk.shape[0] == 3
    kinds = allk[:, 0, C["is_lane"]:C["is_driveway"] + 1]
    np.testing.assert_array_equal(kinds.sum(1), 1)
    np.testing.assert_array_equal(allk[:, 0, C["type_code"]], [1, 7, 1])  # by distance


@pytest.mark.parametrize("state, group", [(SignalState.STOP, "signal_stop"),
                                          (SignalState.ARROW_CAUTION, "signal_caution"),
                                          (SignalState.GO, "signal_go"),
                                          (SignalState.UNKNOWN, None)])
def test_signal_state_of_the_current_step(state, group):
    feats = [(LANE, 2, lane_points(0, 0, 10, 0), 7), (LANE, 2, lane_points(0, 3, 10, 3), 8)]
    sig = make_signals([(9, 7, SignalState.GO), (10, 7, int(state)), (11, 7, SignalState.GO),
                        (10, 99, SignalState.STOP)])
    m = valid_map(sample(feats, sig))
    lane7, lane8 = m[0], m[1]
    assert (lane7[:, C["has_signal"]] == 1).all()
    assert (lane7[:, C["signal_state"]] == int(state)).all()
    for g in ("signal_stop", "signal_caution", "signal_go"):
        assert (lane7[:, C[g]] == (g == group)).all()
    assert not lane8[:, C["has_signal"]:].any()


def test_non_finite_points_and_states_are_skipped():
    from test_features_util import track
    feats = [(LANE, 2, [(0, 1), (np.nan, 1), (10, 1)]), (LANE, 2, lane_points(0, 3, 10, 3))]
    bad_agent = track(5, 0, np.nan)
    scn = make_scenario([EGO, bad_agent, track(8, 0, 0.0)], feats)
    smp = extract_sample(scn, 0, FeatureConfig())
    for arr in smp.values():
        assert not arr.dtype.kind == "f" or np.isfinite(arr).all()
    assert int(smp["map_valid"].sum()) == 1 and smp["map"][0, 0, 1] == 3.0
    assert int(smp["agents_valid"].sum()) == 1 and smp["agents"][0, 0] == 8.0


def test_road_edge_heights_and_piece_ends():
    """A 50 m road edge along y = -3 rising 0.1 m per m, cut into 3 pieces of 16.7 m, and a
    closed 12 m x 4 m island (2 pieces of 16 m): each stored point carries its height above
    the ego's ground (the ego's centre z 0 minus half its 1.5 m height), each piece's ends
    the points one resampling step beyond it on its polyline (the neighbouring piece's
    second / second-to-last point), none past an open edge's ends, wrapping on the island."""
    edge = lane_points(-25, -3, 25, -3)
    island = [(5, 5), (5, 9), (17, 9), (17, 5), (5, 5)]
    sc = make_scenario([EGO], [(FeatureKind.ROAD_EDGE, 1, edge),
                               (FeatureKind.ROAD_EDGE, 2, island)])
    sc.map_features.points[:len(edge), 2] = (edge[:, 0] + 25) / 10
    smp = extract_sample(sc, 0, FeatureConfig())
    v = smp["eval_road_edges_valid"]
    pts, z = smp["eval_road_edges"][v], smp["eval_road_edges_z"][v]
    ends, ends_valid = smp["eval_road_edges_ends"][v], smp["eval_road_edges_ends_valid"][v]
    assert len(pts) == 5
    on_edge = np.abs(pts[:, 0, 1] + 3) < 1e-4
    np.testing.assert_allclose(z[on_edge], (pts[on_edge, :, 0] + 25) / 10 + 0.75, atol=1e-4)
    np.testing.assert_allclose(z[~on_edge], 0.75, atol=1e-6)
    for group, closed in ((np.flatnonzero(on_edge), False), (np.flatnonzero(~on_edge), True)):
        order = group[np.argsort(pts[group, 0, 0] if not closed else pts[group, 0, 1])]
        n = len(order)
        for i, j in enumerate(order):
            prev, nxt = order[(i - 1) % n], order[(i + 1) % n]
            has_prev, has_next = closed or i > 0, closed or i < n - 1
            assert ends_valid[j].tolist() == [has_prev, has_next]
            if has_prev:
                np.testing.assert_allclose(ends[j, 0, :2], pts[prev, -2], atol=1e-4)
                np.testing.assert_allclose(ends[j, 0, 2], z[prev, -2], atol=1e-4)
            if has_next:
                np.testing.assert_allclose(ends[j, 1, :2], pts[nxt, 1], atol=1e-4)
                np.testing.assert_allclose(ends[j, 1, 2], z[nxt, 1], atol=1e-4)
            if not has_prev:
                assert (ends[j, 0] == 0).all()
