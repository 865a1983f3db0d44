"""FeatureConfig validation, the schema, the sample summary and maneuver classes."""

from __future__ import annotations

import tomllib
from pathlib import Path

import numpy as np
import pytest

from features import (FeatureConfig, extract_sample, sample_arrays, sample_summary)
from features.summary import classify_maneuver
from test_features_util import S, make_scenario, moving_track, track

TOML = Path(__file__).resolve().parents[1] / "pipelines" / "pipeline.toml"


def test_defaults_match_pipeline_toml():
    if not TOML.is_file():
        pytest.skip("pipelines/pipeline.toml not found")
    table = tomllib.loads(TOML.read_text())["features"]
    cfg = FeatureConfig.from_mapping(table)
    assert cfg == FeatureConfig()
    assert isinstance(cfg.map_feature_types, tuple) and isinstance(cfg.goal_route_offsets_s, tuple)


def test_from_mapping_and_coercion():
    cfg = FeatureConfig.from_mapping({"map_feature_types": ["lane", "road_edge"],
                                      "goal_route_offsets_s": [1, 2.5], "goal_endpoint_s": 6})
    assert cfg.map_feature_types == ("lane", "road_edge")
    assert cfg.goal_route_offsets_s == (1.0, 2.5) and cfg.goal_route_steps == (10, 25)
    assert cfg.goal_endpoint_s == 6.0 and cfg.goal_endpoint_step == 60
    assert FeatureConfig.from_mapping(cfg.to_dict()) == cfg
    with pytest.raises(ValueError, match="^bogus: unknown"):
        FeatureConfig.from_mapping({"bogus": 1})


@pytest.mark.parametrize("field, value", [
    ("num_agents", -1), ("num_agents", 2.0), ("num_agents", True), ("points_per_polyline", 1),
    ("num_map_polylines", -3), ("samples_per_chunk", 0), ("agent_box_ahead_m", -1.0),
    ("agent_box_side_m", float("nan")), ("agent_box_behind_m", "10"),
    ("map_feature_types", ()), ("map_feature_types", ("lane", "lane")),
    ("map_feature_types", ("roads",)), ("map_feature_types", "lane"),
    ("parked_rule", "future"), ("parked_speed_mps", -0.1), ("parked_lane_offset_m", -1.0),
    ("parked_misalign_rad", 4.0), ("goal_route_offsets_s", ()),
    ("goal_route_offsets_s", (1.0, 9.0)), ("goal_route_offsets_s", (0.0,)),
    ("goal_route_offsets_s", (1.05,)), ("goal_endpoint_s", 8.5),
    ("map_polyline_max_length_m", -5.0),
])
def test_bad_values_name_the_field(field, value):
    with pytest.raises(ValueError, match=f"^{field}: "):
        FeatureConfig(**{field: value})


def test_sample_arrays_follow_the_config():
    cfg = FeatureConfig(num_agents=3, num_map_polylines=7, points_per_polyline=5,
                        goal_route_offsets_s=(2.0, 4.0))
    shapes = {s.name: s.shape for s in sample_arrays(cfg)}
    assert shapes["agents"] == (3, 11) and shapes["map"] == (7, 5, 17)
    assert shapes["goal_route"] == (2, 2) and shapes["goal_endpoint_valid"] == ()
    smp = extract_sample(make_scenario([moving_track(0, 0, 0.0, 5.0)]), 0, cfg)
    assert {k: v.shape for k, v in smp.items()} == shapes
    assert smp["goal_route"].tolist() == [[10.0, 0.0], [20.0, 0.0]]


def test_zero_agents_and_polylines():
    cfg = FeatureConfig(num_agents=0, num_map_polylines=0)
    smp = extract_sample(make_scenario([moving_track(0, 0, 0.0, 5.0), track(3, 0, 0.0)]), 0, cfg)
    assert smp["agents"].shape == (0, 11) and smp["map"].shape == (0, 10, 17)
    assert sample_summary(smp)["num_agents"] == 0


def turn_track(turn_rad: float, speed: float = 8.0) -> dict:
    """Straight until the current step, then a constant-rate turn by `turn_rad` over 8 s."""
    h = np.where(np.arange(S) <= 10, 0.0, turn_rad * (np.arange(S) - 10) / 80)
    x = np.zeros(S)
    y = np.zeros(S)
    for i in range(1, S):
        x[i] = x[i - 1] + speed * 0.1 * np.cos(h[i])
        y[i] = y[i - 1] + speed * 0.1 * np.sin(h[i])
    x -= x[10]
    y -= y[10]
    return track(x, y, h, speed * np.cos(h), speed * np.sin(h))


@pytest.mark.parametrize("turn, expect", [(0.05, "straight"), (np.pi / 2, "left"),
                                          (-np.pi / 2, "right"), (np.pi, "u_turn"),
                                          (-0.95 * np.pi, "u_turn")])
def test_maneuver_from_the_future(turn, expect):
    smp = extract_sample(make_scenario([turn_track(turn)]), 0, FeatureConfig())
    s = sample_summary(smp)
    assert s["maneuver"] == expect
    assert s["future_path_length_m"] == pytest.approx(64.0, abs=0.05)
    assert s["ego_speed_mps"] == pytest.approx(8.0, rel=1e-6)
    dh = (turn + np.pi) % (2 * np.pi) - np.pi
    assert abs(((s["heading_change_rad"] - dh) + np.pi) % (2 * np.pi) - np.pi) < 1e-5


def test_stationary_and_no_future():
    still = extract_sample(make_scenario([track(5, 5, 1.0, vx=0.01)]), 0, FeatureConfig())
    assert sample_summary(still)["maneuver"] == "stationary"
    valid = np.arange(S) <= 10
    gone = extract_sample(make_scenario([moving_track(0, 0, 0.0, 9.0, valid=valid)]), 0,
                          FeatureConfig())
    s = sample_summary(gone)
    assert s == {**s, "maneuver": "stationary", "future_path_length_m": 0.0,
                 "num_future_valid": 0}
    # No future at all: future holds the current position, goals are invalid.
    assert not gone["future"].any() and not gone["goal_route_valid"].any()
    assert not gone["goal_endpoint_valid"]
    assert classify_maneuver(np.array([3.0, 0.0]), 0.0, 3.0, 0.0) == "straight"


def test_history_before_step_zero_and_gaps():
    valid = np.ones(S, bool)
    valid[[2, 5]] = False
    smp = extract_sample(make_scenario([moving_track(0, 0, 0.3, 5.0, valid=valid)]), 0,
                         FeatureConfig())
    hv = smp["ego_history_valid"]
    np.testing.assert_array_equal(np.flatnonzero(~hv), [2, 5])
    assert not smp["ego_history"][~hv].any()
    # Speed 5 m/s along the heading: ego-frame velocity (5, 0) at every valid step.
    np.testing.assert_allclose(smp["ego_history"][hv, 4:6], np.broadcast_to([5, 0], (9, 2)),
                               atol=1e-5)
    np.testing.assert_allclose(smp["ego_history"][hv, 0], (np.flatnonzero(hv) - 10) * 0.5,
                               atol=1e-5)


@pytest.mark.parametrize("disp, dh, expect", [
    ((-8.0, 12.0), 2.0, "u_turn"),     # 115 deg but ends 8 m behind the start
    ((10.0, 12.0), 2.0, "left"),
    ((10.0, -12.0), -1.0, "right"),
    ((0.0, 20.0), 2.7, "u_turn"),      # >= 150 deg
    ((40.0, 3.0), 0.3, "straight"),    # a lane change, 17 deg
    ((4.0, 0.0), 0.0, "stationary"),   # < 5 m and slow
])
def test_classify_maneuver(disp, dh, expect):
    assert classify_maneuver(np.array(disp), dh, 1.0, 1.5) == expect


def test_a_stored_config_is_read_with_defaults_and_without_retired_keys():
    from features.config import FeatureConfig

    stored = {"num_agents": 8, "a_key_this_version_retired": 3}     # and no other key
    assert FeatureConfig.from_stored(stored) == FeatureConfig(num_agents=8)
    import pytest

    with pytest.raises(ValueError):
        FeatureConfig.from_mapping(stored)                             # a user's table: strict
    with pytest.raises(ValueError, match="num_agents"):
        FeatureConfig.from_stored({"num_agents": -1})
