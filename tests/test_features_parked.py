"""The is_parked rules on hand-built scenes: curb vs light, causality, the full_track leak."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from features import FeatureConfig, extract_sample
from features.parked import LaneSegments, parked_flags
from test_features_util import (CURRENT, LANE, S, lane_points, make_scenario, moving_track,
                                track, with_future)
from womd_curation import ObjectType

CAUSAL = FeatureConfig()
FULL = FeatureConfig(parked_rule="full_track")
BIKE = 3

# A two-way road along x: eastbound lane at y = 0, westbound at y = 3.5, a bike lane at
# y = -2.0 (eastbound); the curb is at y ~ -3.
ROAD = [
    (LANE, 2, lane_points(-100, 0, 100, 0)),
    (LANE, 2, lane_points(100, 3.5, -100, 3.5)),
    (LANE, BIKE, lane_points(-100, -2.0, 100, -2.0)),
]
drive_after = lambda step, v=6.0: np.where(np.arange(S) >= step, v, 0.0)  # noqa: E731

AGENTS = {
    "ego": moving_track(-20, 0, 0.0, 8.0),
    "curb": track(10, -3.2, 0.02),                          # parked at the curb
    "light": track(20, 0.15, 0.01),                         # waiting on its lane
    "light_west": track(15, 3.4, np.pi - 0.05 + 2 * np.pi),  # unwrapped heading, on lane
    "curb_pulls_out": moving_track(30, -3.2, 0.0, drive_after(30)),
    "light_then_go": moving_track(40, 0.1, 0.0, drive_after(40)),
    "light_all_along": track(50, -0.1, 0.0),                # on lane, never moves
    "across_lane": track(60, 0.3, np.pi / 2),               # on the lane but at 90 deg
    "wrong_way_curb": track(70, -3.3, np.pi),               # curb, facing the other way
    "off_lane_moving": moving_track(5, -6.0, 0.0, 3.0),     # moving: never parked
    "pedestrian": track(8, -5.0, 0.0, otype=ObjectType.PEDESTRIAN),
    "cyclist": track(9, -2.0, 0.0, otype=ObjectType.CYCLIST),
    "on_bike_lane": track(25, -2.0, 0.0),                   # bike lanes are not travel lanes
    "creeping": track(35, -3.2, 0.0, vx=0.7),               # > 0.5 m/s: not stationary
    "short_history": track(45, -3.2, 0.0, valid=np.arange(S) >= CURRENT),
}
NAMES = list(AGENTS)
EXPECT_CAUSAL = {"curb", "curb_pulls_out", "across_lane", "wrong_way_curb", "on_bike_lane",
                 "short_history"}
EXPECT_FULL = {"curb", "light", "light_west", "light_all_along", "across_lane",
               "wrong_way_curb", "on_bike_lane", "short_history"}


@pytest.fixture(scope="module")
def scene():
    return make_scenario(list(AGENTS.values()), ROAD)


def flags(scn, config):
    idx = np.arange(1, len(NAMES))
    return dict(zip(NAMES[1:], parked_flags(scn.tracks, idx, CURRENT, config,
                                            map_features=scn.map_features)))


def test_causal_rule(scene):
    got = flags(scene, CAUSAL)
    assert {n for n, v in got.items() if v} == EXPECT_CAUSAL


def test_full_track_rule_leaks_the_future(scene):
    got = flags(scene, FULL)
    assert {n for n, v in got.items() if v} == EXPECT_FULL
    causal = flags(scene, CAUSAL)
    # A car that waits at the curb then drives off: parked now (causal), not under the
    # reference rule, which sees it leave.
    assert causal["curb_pulls_out"] and not got["curb_pulls_out"]
    # A car waiting at a light for the whole 9.1 s: the reference calls it parked.
    assert not causal["light_all_along"] and got["light_all_along"]


def test_future_does_not_change_causal_flags(scene):
    base = flags(scene, CAUSAL)
    for seed in range(5):
        noisy = replace(scene, tracks=with_future(scene.tracks, np.random.default_rng(seed)))
        assert flags(noisy, CAUSAL) == base


def test_flags_reach_the_sample(scene):
    smp = extract_sample(scene, 0, CAUSAL)
    n = int(smp["agents_valid"].sum())
    ag = smp["agents"][:n]
    # Map agents back to names through their ego-frame x (ego at x = -20, heading 0).
    xs = {round(float(AGENTS[k]["x"][CURRENT]) + 20, 3): k for k in NAMES[1:]}
    got = {xs[round(float(x), 3)] for x, p in zip(ag[:, 0], ag[:, 10]) if p}
    assert got == EXPECT_CAUSAL & {xs[round(float(x), 3)] for x in ag[:, 0]}
    # Vehicles / pedestrians / cyclists (0, 0).
    types = {xs[round(float(x), 3)]: (v, p) for x, v, p in zip(ag[:, 0], ag[:, 8], ag[:, 9])}
    assert types["pedestrian"] == (0, 1) and types["cyclist"] == (0, 0)
    assert types["curb"] == (1, 0)


def test_no_lanes_means_parked_if_stationary():
    scn = make_scenario([track(0, 0, 0.0), track(5, 5, 1.0), moving_track(9, 9, 0.0, 5.0)])
    got = parked_flags(scn.tracks, np.array([0, 1, 2]), CURRENT, CAUSAL,
                       map_features=scn.map_features)
    np.testing.assert_array_equal(got, [True, True, False])


def test_thresholds_are_parameters():
    scn = make_scenario([track(0, -1.2, 0.0), track(10, 0.0, 0.4)],
                        [(LANE, 2, lane_points(-50, 0, 50, 0))])
    idx = np.array([0, 1])
    got = lambda **kw: parked_flags(scn.tracks, idx, CURRENT, FeatureConfig(**kw),  # noqa: E731
                                    map_features=scn.map_features).tolist()
    assert got() == [False, False]                       # 1.2 m off, 23 deg: on the lane
    assert got(parked_lane_offset_m=1.0) == [True, False]
    assert got(parked_misalign_rad=0.3) == [False, True]
    assert got(parked_speed_mps=0.0) == [False, False]   # nothing is below 0 m/s


def test_long_lane_segments():
    """A lane given by its two end points only (one 200 m segment) is found along its length;
    a single-point lane and a bike lane are not lanes for the rule."""
    feats = [(LANE, 2, [(-100, 0), (100, 0)]), (LANE, 2, [(60, -3.0)]),
             (LANE, BIKE, [(-100, -6.0), (100, -6.0)])]
    scn = make_scenario([track(37.3, 0.4, 0.0), track(60, -3.0, 0.0), track(0, -6.0, 0.0)],
                        feats)
    lanes = LaneSegments.from_map(scn.map_features)
    assert lanes.num_lanes == 1 and lanes.segments(np.arange(lanes.x.size - 1))[2].sum() == 200.0
    got = parked_flags(scn.tracks, np.array([0, 1, 2]), CURRENT, CAUSAL, lanes=lanes)
    np.testing.assert_array_equal(got, [False, True, True])
