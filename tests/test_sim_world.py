"""sim.world: the planner input at a replan is the store's feature code on the simulated
state (one code path), in the frame of the simulated pose."""

from __future__ import annotations

import numpy as np
import pytest

from features.config import FeatureConfig
from features.extract import extract_sample
from sim.world import Pose, SimError, World, logged_states, scene_at
from womd_curation.decode import decode_scenario
from womd_curation.synthetic import SyntheticConfig, make_scenario


@pytest.fixture(scope="module")
def scenarios():
    config = SyntheticConfig(num_scenarios=6, seed=5)
    return [decode_scenario(make_scenario(config, i).SerializeToString(deterministic=True))
            for i in range(6)]


def _world(sc, config=FeatureConfig()) -> World:
    return World.build(sc, int(sc.sdc_track_index), config)


def test_at_the_current_step_the_input_is_the_store_sample_exactly(scenarios):
    config = FeatureConfig()
    for sc in scenarios:
        w = _world(sc, config)
        sample, pose = w.sample_at(w.start, np.zeros((0, 4)), eval_arrays=True)
        stored = extract_sample(sc, int(sc.sdc_track_index), config)
        assert sample.keys() == stored.keys()
        for name in stored:
            np.testing.assert_array_equal(sample[name], stored[name], err_msg=name)
        assert pose == Pose(0.0, 0.0, 0.0)
        # what the planners read is the same without the evaluation-only arrays
        lean, _ = w.sample_at(w.start, np.zeros((0, 4)))
        for name in stored:
            if name.startswith("eval_"):
                assert not lean[name].any(), name
            else:
                np.testing.assert_array_equal(lean[name], stored[name], err_msg=name)


def test_a_later_input_is_built_from_the_simulated_past_in_its_frame(scenarios):
    sc = scenarios[0]
    w = _world(sc)
    states, valid = logged_states(w)
    assert valid.all()
    moved = states[:20].copy()
    moved[:, 1] += 1.0                      # the simulated ego drove 1 m to the left
    sample, pose = w.sample_at(w.start + 20, moved)
    assert pose.x == pytest.approx(moved[-1, 0]) and pose.y == pytest.approx(moved[-1, 1])
    assert pose.heading == pytest.approx(moved[-1, 2], abs=1e-6)   # float32 heading store
    # ego history: the simulated states in the new frame; the current one at the origin
    hist = sample["ego_history"]
    np.testing.assert_allclose(hist[-1, :2], 0.0, atol=1e-9)
    back = pose.to_parent(hist[:, :2].astype(np.float64))
    np.testing.assert_allclose(back, moved[-11:, :2], atol=1e-4)
    np.testing.assert_allclose(np.hypot(hist[-1, 4], hist[-1, 5]), moved[-1, 3], rtol=1e-5)
    # the goal and the future are the logged positions still ahead, seen from the new pose
    logged_ahead = pose.from_parent(states[20:, :2])
    np.testing.assert_allclose(sample["future"][:60], logged_ahead, atol=1e-4)
    assert not sample["future_valid"][60:].any()           # past the log's last step


def test_goal_points_past_the_log_are_the_log_extrapolated(scenarios):
    """At a replan 6 s in, the route goal points at +1 and +2 s are logged; those at +3..+5 s
    and the 8 s endpoint lie past the log's last step (9 s): by default the log's last
    state moved on at its logged velocity, valid; with "none" invalid zeros, as the store
    writes a sample whose log ends early."""
    sc = scenarios[2]
    w = _world(sc)
    states, _ = logged_states(w)
    at = w.start + 60
    sample, pose = w.sample_at(at, states[:60])
    bare, _ = w.sample_at(at, states[:60], goals_past_log="none")
    offsets = np.asarray(w.config.goal_route_steps)                       # 10, 20, .. 50
    inside = at + offsets <= 90
    assert inside.tolist() == [True, True, False, False, False]
    assert bare["goal_route_valid"].tolist() == inside.tolist()
    assert not bare["goal_route"][~inside].any() and not bare["goal_endpoint_valid"]
    assert sample["goal_route_valid"].all() and sample["goal_endpoint_valid"]
    np.testing.assert_array_equal(sample["goal_route"][inside], bare["goal_route"][inside])
    t, e = sc.tracks, w.ego
    v = np.array([t.velocity_x[e, 90], t.velocity_y[e, 90]], np.float64)
    assert np.linalg.norm(v) > 1.0                                        # it is moving
    world = w.frame.to_parent(np.array([pose.x, pose.y]))
    expected = np.array([t.x[e, 90], t.y[e, 90]]) + v * (at + offsets[~inside] - 90)[:, None] * 0.1
    local = Pose(float(world[0]), float(world[1]), pose.heading + w.frame.heading)
    np.testing.assert_allclose(sample["goal_route"][~inside], local.from_parent(expected),
                               atol=1e-4)
    endpoint = np.array([t.x[e, 90], t.y[e, 90]]) + v * (at + 80 - 90) * 0.1
    np.testing.assert_allclose(sample["goal_endpoint"], local.from_parent(endpoint), atol=1e-4)
    # the other arrays are the store's code either way
    for name in sample:
        if not name.startswith("goal"):
            np.testing.assert_array_equal(sample[name], bare[name], err_msg=name)
    with pytest.raises(ValueError, match="goals_past_log"):
        w.sample_at(at, states[:60], goals_past_log="hold")


def test_an_ego_whose_log_ends_early_gets_its_goal_extrapolated_from_the_start(scenarios):
    """An ego whose log ends at step 70: at the current step the store leaves its 8 s
    endpoint (step 90) invalid; the simulator's input is the store's sample but for that
    point, the log's last state moved on at its velocity (with "none": the store's, exactly)."""
    from dataclasses import replace

    sc = scenarios[3]
    e = int(sc.sdc_track_index)
    valid = sc.tracks.valid.copy()
    valid[e, 71:] = False
    short = replace(sc, tracks=replace(sc.tracks, valid=valid))
    w = World.build(short, e, FeatureConfig())
    stored = extract_sample(short, e, w.config)
    assert stored["goal_route_valid"].all() and not stored["goal_endpoint_valid"]
    bare, _ = w.sample_at(w.start, np.zeros((0, 4)), eval_arrays=True, goals_past_log="none")
    sample, _ = w.sample_at(w.start, np.zeros((0, 4)), eval_arrays=True)
    for name in stored:
        np.testing.assert_array_equal(bare[name], stored[name], err_msg=name)
        if not name.startswith("goal_endpoint"):
            np.testing.assert_array_equal(sample[name], stored[name], err_msg=name)
    t = short.tracks
    v = np.array([t.velocity_x[e, 70], t.velocity_y[e, 70]], np.float64)
    end = np.array([t.x[e, 70], t.y[e, 70]]) + v * 2.0                  # step 90: 2 s on
    assert sample["goal_endpoint_valid"]
    np.testing.assert_allclose(sample["goal_endpoint"], w.frame.from_parent(end), atol=1e-4)


def test_a_shared_scene_gives_the_same_input(scenarios):
    sc = scenarios[1]
    w = _world(sc)
    states, _ = logged_states(w)
    a, _ = w.sample_at(w.start + 30, states[:30])
    b, _ = w.sample_at(w.start + 30, states[:30], scene=scene_at(sc, w.start + 30, w.config))
    for name in a:
        np.testing.assert_array_equal(a[name], b[name], err_msg=name)


def test_simulated_agents_replace_their_tracks_in_the_input(scenarios):
    sc = next(s for s in scenarios if len(_world(s).agents) >= 2)
    w = _world(sc)
    stored = extract_sample(sc, int(sc.sdc_track_index), w.config)
    # the slots are the tracks agent_tracks names: their positions match the stored agents
    t = sc.tracks
    xy = w.frame.from_parent(np.stack([t.x[w.agents, w.start], t.y[w.agents, w.start]], -1))
    np.testing.assert_allclose(stored["agents"][:len(w.agents), :2], xy, atol=1e-4)
    states, _ = logged_states(w)
    n = len(w.agents)
    frozen = np.repeat(xy[:, None], 10, axis=1)              # the agents stood still
    heading = np.zeros((n, 10))
    sample, _ = w.sample_at(w.start + 10, states[:10],
                            (frozen, heading, np.ones((n, 10), bool)))
    sc10 = w.scenario_at(w.start + 10, states[:10], (frozen, heading, np.ones((n, 10), bool)))
    np.testing.assert_allclose(sc10.tracks.x[w.agents, w.start + 10], t.x[w.agents, w.start],
                               atol=1e-6)
    assert np.all(sc10.tracks.velocity_x[w.agents, w.start + 10] == 0.0)
    assert sample["agents_valid"].any()


def test_a_short_scenario_is_a_reason_not_a_crash(scenarios):
    from dataclasses import replace

    sc = scenarios[2]
    t = sc.tracks
    cut = replace(t, **{f: getattr(t, f)[:, :50] for f in ("x", "y", "z", "length", "width",
                                                           "height", "heading", "velocity_x",
                                                           "velocity_y", "valid")})
    with pytest.raises(SimError, match="50 steps"):
        World.build(replace(sc, tracks=cut), int(sc.sdc_track_index), FeatureConfig())


def test_a_scenario_without_a_map_is_a_reason(scenarios):
    from dataclasses import replace

    sc = scenarios[3]
    m = sc.map_features
    empty = replace(m, **{f: getattr(m, f)[:0] for f in ("feature_id", "kind", "type_code",
                                                         "speed_limit_mph", "interpolating")},
                    point_offsets=m.point_offsets[:1])
    assert empty.num_features == 0
    with pytest.raises(SimError, match="no map"):
        World.build(replace(sc, map_features=empty), int(sc.sdc_track_index), FeatureConfig())
