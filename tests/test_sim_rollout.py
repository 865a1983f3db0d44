"""sim.rollout + sim.metrics end to end on synthetic store samples: the expert follows the
log, a planner that brakes makes no progress, one that steers off the road is flagged within
1 s of leaving it, and rollouts are deterministic."""

from __future__ import annotations

import numpy as np
import pytest

from features.config import FeatureConfig
from features.extract import extract_sample
from sim import planners
from sim.metrics import rollout_batch, rollout_metrics
from sim.rollout import SimConfig, initial_state, simulate
from sim.world import World
from womd_curation.decode import decode_scenario
from womd_curation.synthetic import SyntheticConfig, make_scenario

from _egos import kept_egos, real_paths, stack


@pytest.fixture(scope="module")
def scenes():
    config = SyntheticConfig(num_scenarios=24, seed=11)
    worlds, samples = [], []
    for i in range(24):
        sc = decode_scenario(make_scenario(config, i).SerializeToString(deterministic=True))
        ego = int(sc.sdc_track_index)
        if not sc.tracks.valid[ego, 10:].all():
            continue
        worlds.append(World.build(sc, ego, FeatureConfig()))
        samples.append(extract_sample(sc, ego, FeatureConfig()))
    start = stack(samples)
    moving = np.linalg.norm(start["future"][:, -1], axis=-1) > 20.0
    assert moving.sum() >= 8
    return [w for w, m in zip(worlds, moving) if m], {k: v[moving] for k, v in start.items()}


def _score(out, start):
    return rollout_metrics(out.states, np.ones(out.states.shape[:2], bool),
                           rollout_batch(start, slice(None)))


def test_the_expert_follows_the_log(scenes):
    worlds, start = scenes
    out = simulate(worlds, start, planners.log_replay)
    m = _score(out, start)
    assert out.plans.shape == (len(worlds), 8, 80, 2)
    np.testing.assert_allclose(out.plans[:, 0], start["future"], atol=1e-6)
    assert m["ade"].max() < 0.2 and m["progress"].min() > 0.98
    assert not m["offroad"].any() and not m["kinematic_infeasible"].any()
    assert (m["score"] > 0.9).mean() > 0.9


def test_every_replan_gives_the_planner_five_goal_points(scenes):
    """The route goal at each of the 8 replans: by default all five points, the logged ones
    and, past the log's end (replans from 4 s in on), the log extrapolated, ahead of the ego as
    the log drives on; with goals_past_log "none", replan r (r s in) has min(5, 8 - r)."""
    worlds, start = scenes
    seen = {}

    def spy(name):
        def plan(samples, replan):
            seen.setdefault(name, []).append((samples["goal_route_valid"].copy(),
                                              samples["goal_route"].copy()))
            return planners.log_replay(samples, replan)
        return plan

    simulate(worlds, start, spy("cv"))
    simulate(worlds, start, spy("none"), SimConfig(goals_past_log="none"))
    for r, ((valid, goal), (bare_valid, bare)) in enumerate(zip(seen["cv"], seen["none"])):
        assert valid.all()
        assert (bare_valid.sum(-1) == min(5, 8 - r)).all()
        np.testing.assert_array_equal(goal[bare_valid], bare[bare_valid])
        assert (goal[..., 0][~bare_valid] > 0).all()          # ahead: the egos all drive on
    with pytest.raises(ValueError, match="goals_past_log"):
        SimConfig(goals_past_log="hold")


def test_a_planner_that_brakes_makes_no_progress(scenes):
    worlds, start = scenes

    def brake(samples, replan):     # stay where you are
        return np.zeros_like(samples["future"], dtype=np.float64)

    out = simulate(worlds, start, brake)
    m = _score(out, start)
    assert (out.states[:, -1, 3] < 1e-6).all()                       # stopped, never reversed
    assert (np.diff(out.states[:, :, 0], axis=1) >= -1e-9).all()
    assert (m["progress"] < 0.2).all() and (m["score"] == 0).all()


def test_a_planner_that_steers_off_the_road_is_flagged_within_a_second(scenes):
    worlds, start = scenes

    def veer(samples, replan):      # a constant left curve at the current speed
        v = np.hypot(*samples["ego_history"][:, -1, 4:6].T)[:, None]
        s = v * 0.1 * np.arange(1, 81)
        r = 15.0
        return np.stack([r * np.sin(s / r), r * (1 - np.cos(s / r))], axis=-1)

    out = simulate(worlds, start, veer, SimConfig(replan_every=80))
    m = _score(out, start)
    flagged = m["offroad"]
    assert flagged.mean() > 0.5
    # the first off-road step comes within 10 steps of the centre first crossing a road edge
    from models.geometry import edge_signed_distance
    import torch

    b = rollout_batch(start, slice(None))
    from models.safety import edge_inputs

    lines, valid, before, after = edge_inputs(b, 3.0)
    centre = edge_signed_distance(torch.as_tensor(out.states[..., :2]), lines, valid, before,
                                  after).numpy()
    for i in np.flatnonzero(flagged):
        crossed = np.flatnonzero(centre[i] > 0)
        if crossed.size:
            first_flag = int(np.argmax(m["step_offroad"][i]))
            assert first_flag <= crossed[0] + 10


def test_rollouts_are_deterministic(scenes):
    worlds, start = scenes
    a = simulate(worlds[:3], {k: v[:3] for k, v in start.items()}, planners.constant_velocity,
                 SimConfig(agents="idm"))
    b = simulate(worlds[:3], {k: v[:3] for k, v in start.items()}, planners.constant_velocity,
                 SimConfig(agents="idm"))
    np.testing.assert_array_equal(a.states, b.states)
    np.testing.assert_array_equal(a.agents_xy, b.agents_xy)
    np.testing.assert_allclose(initial_state(start)[:, 3],
                               np.hypot(*start["ego_history"][:, -1, 4:6].T))


@pytest.fixture(scope="module")
def real():
    egos = kept_egos(real_paths(), "tracks_to_predict")
    assert len(egos) == 22
    return ([World.build(sc, e, FeatureConfig()) for sc, e in egos],
            stack([extract_sample(sc, e, FeatureConfig()) for sc, e in egos]))


def test_the_expert_drives_the_real_scenes_as_logged(real):
    """The 22 real egos, the log through the tracker and the bicycle, replanning every 1 s:
    no collision, progress 1, centimetres from the log; off-road only the ego that turns into
    a driveway across a road edge (the open-loop floor's one)."""
    worlds, start = real
    out = simulate(worlds, start, planners.log_replay)
    full = start["future_valid"].all(-1)
    m = _score(out, start)
    assert not m["collision"].any()
    assert m["progress"][full].min() > 0.98
    assert np.median(m["ade"][full]) < 0.1
    assert m["offroad"].sum() <= 1


def test_the_safety_stop_leaves_real_logged_driving_as_it_drove(real):
    """Logged driving meets no agent, so the safety stop should seldom brake it: on the 22
    real egos it brakes at none of the 176 replans (3 before it left crossing agents to
    the planner), and the rollouts score as the expert's."""
    worlds, start = real
    replans: list[bool] = []

    def expert_with_stop(samples, replan):
        plans, stopped = planners.safety_stop(samples, planners.log_replay(samples, replan))
        replans.extend(stopped.tolist())
        return plans

    out = simulate(worlds, start, expert_with_stop)
    full = start["future_valid"].all(-1)
    m = _score(out, start)
    assert len(replans) == 8 * 22 and sum(replans) <= 0.05 * len(replans)
    assert not m["collision"].any()
    assert m["progress"][full].min() > 0.98
    assert np.median(m["ade"][full]) < 0.1
    assert m["offroad"].sum() <= 1


def test_the_safety_stop_keeps_constant_velocity_out_of_most_of_its_collisions():
    """Constant velocity drives into what stands or slows ahead; through the safety stop it
    brakes for it (48 synthetic scenes: 7 collisions without the stop, 3 with it, all at
    fault; the limit leaves room for a rollout that flips on another CPU's rounding)."""
    config = SyntheticConfig(num_scenarios=48, seed=11)
    worlds, samples = [], []
    for i in range(48):
        sc = decode_scenario(make_scenario(config, i).SerializeToString(deterministic=True))
        ego = int(sc.sdc_track_index)
        if sc.tracks.valid[ego, 10:].all():
            worlds.append(World.build(sc, ego, FeatureConfig()))
            samples.append(extract_sample(sc, ego, FeatureConfig()))
    start = stack(samples)
    plain = _score(simulate(worlds, start, planners.constant_velocity), start)
    stopped = _score(simulate(worlds, start, planners.with_safety_stop(
        planners.constant_velocity)), start)
    assert plain["collision"].sum() >= 5
    assert stopped["collision"].sum() <= 0.6 * plain["collision"].sum()
    assert stopped["progress"].mean() > plain["progress"].mean() - 0.05
