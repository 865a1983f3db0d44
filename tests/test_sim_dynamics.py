"""sim.dynamics: the bicycle model, its exact inverse, clipping, stops, and kinematic
infeasibility."""

from __future__ import annotations

import numpy as np

from sim.dynamics import (KIM_LIMITS, BicycleLimits, inverse, kinematic_infeasible, rollout,
                          step)

LIM = BicycleLimits()


def _random_states(rng, b):
    return np.stack([rng.uniform(-50, 50, b), rng.uniform(-50, 50, b),
                     rng.uniform(-np.pi, np.pi, b), rng.uniform(3.0, 25.0, b)], -1)


def test_inverse_recovers_in_limit_actions():
    rng = np.random.default_rng(0)
    b, t = 64, 30
    state = _random_states(rng, b)
    accel = rng.uniform(-1.0, 1.0, (b, t)) * LIM.max_accel
    # keep the speed positive: no stop inside the sequence (a stop is not invertible)
    accel = np.where(state[:, 3:4] + np.cumsum(accel, -1) * LIM.dt > 0.5, accel, 0.5)
    curv = rng.uniform(-1.0, 1.0, (b, t)) * LIM.max_curvature
    states = np.concatenate([state[:, None], rollout(state, accel, curv)], axis=1)
    a, k = inverse(states)
    np.testing.assert_allclose(a, accel, atol=1e-9)
    np.testing.assert_allclose(k, curv, atol=1e-9)


def test_step_matches_the_bicycle_formulas():
    state = np.array([[1.0, 2.0, 0.3, 10.0]])
    out = step(state, np.array([2.0]), np.array([0.1]))
    d = 10.0 * 0.1 + 0.5 * 2.0 * 0.01
    np.testing.assert_allclose(out[0], [1.0 + d * np.cos(0.3), 2.0 + d * np.sin(0.3),
                                        0.3 + 0.1 * d, 10.2], atol=1e-12)


def test_actions_are_clipped_to_the_limits():
    state = np.array([[0.0, 0.0, 0.0, 10.0]] * 2)
    big = step(state, np.array([50.0, -50.0]), np.array([2.0, -2.0]))
    at_limit = step(state, np.array([6.0, -6.0]), np.array([0.3, -0.3]))
    np.testing.assert_allclose(big, at_limit, atol=1e-12)
    a, k = inverse(np.stack([state, big], axis=1))
    np.testing.assert_allclose(a, [[6.0], [-6.0]], atol=1e-9)
    np.testing.assert_allclose(k, [[0.3], [-0.3]], atol=1e-9)


def test_a_stop_never_reverses():
    state = np.array([[0.0, 0.0, 0.5, 0.4], [0.0, 0.0, 0.5, 0.0]])
    out = step(state, np.array([-6.0, -6.0]), np.array([0.3, 0.3]))
    assert np.all(out[:, 3] == 0.0)
    # the first stops after its stopping distance v^2 / (2 |a|), along its heading
    d = 0.4 ** 2 / 12.0
    np.testing.assert_allclose(out[0, :2], [d * np.cos(0.5), d * np.sin(0.5)], atol=1e-12)
    np.testing.assert_allclose(out[1], state[1], atol=0)  # standing: no motion, no turning
    # braking for many steps: the position only moves forwards along the heading
    states = rollout(np.array([[0.0, 0.0, 0.0, 5.0]]), np.full((1, 30), -6.0),
                     np.zeros((1, 30)))
    assert np.all(np.diff(states[0, :, 0]) >= 0.0) and states[0, -1, 3] == 0.0
    np.testing.assert_allclose(states[0, -1, 0], 25.0 / 12.0, atol=1e-12)


def _logged_like(rng, t=81):
    """A smooth trajectory (speed 8-12 m/s, gentle turn) with 2 cm position jitter."""
    time = np.arange(t) * 0.1
    speed = 10.0 + 2.0 * np.sin(0.5 * time)
    heading = 0.3 + 0.02 * np.cumsum(speed) * 0.1 * 0.5
    step_xy = np.stack([np.cos(heading), np.sin(heading)], -1) * speed[:, None] * 0.1
    xy = np.cumsum(step_xy, 0) + rng.normal(0.0, 0.02, (t, 2))
    return xy, heading + rng.normal(0.0, 0.002, t)


def test_logged_like_trajectories_are_feasible():
    rng = np.random.default_rng(1)
    xy, heading = _logged_like(rng)
    valid = np.ones(len(heading), bool)
    flags = kinematic_infeasible(xy, heading, valid)
    assert flags.shape == (80,) and not flags.any()
    # standing still with jitter: curvature not judged below min_distance_m
    still = rng.normal(0.0, 0.005, (81, 2))
    assert not kinematic_infeasible(still, rng.normal(0, 0.05, 81), valid).any()


def test_a_lateral_jump_is_infeasible():
    rng = np.random.default_rng(2)
    xy, heading = _logged_like(rng)
    xy[40:, 1] += 10.0  # a 10 m sideways jump between steps 39 and 40
    valid = np.ones(len(heading), bool)
    flags = kinematic_infeasible(xy, heading, valid)
    # the speed is smoothed over 5 steps: the transitions around the jump are flagged
    assert flags[37:42].sum() >= 2 and not flags[:37].any() and not flags[42:].any()
    # not judged where an end of the transition is invalid
    valid[40] = False
    assert not kinematic_infeasible(xy, heading, valid)[39:41].any()
    # the same jump judged with a speed channel (as a rollout's) is the transition itself
    speed = np.full(len(heading), 10.0)
    speed[40] = 100.0
    assert np.nonzero(kinematic_infeasible(xy, heading, np.ones(81, bool), speed=speed))[0
                      ].tolist() == [39, 40]


def test_infeasible_from_a_speed_channel_and_thresholds():
    # a rollout of the model within the action limits is feasible at the metric's limits
    rng = np.random.default_rng(3)
    state = _random_states(rng, 8)
    accel = np.clip(rng.normal(0, 3, (8, 40)), -6, 6)
    curv = np.clip(rng.normal(0, 0.1, (8, 40)), -0.3, 0.3)
    states = np.concatenate([state[:, None], rollout(state, accel, curv)], axis=1)
    valid = np.ones(states.shape[:2], bool)
    assert not kinematic_infeasible(states[..., :2], states[..., 2], valid,
                                    speed=states[..., 3]).any()
    # a heading change of 0.5 rad over a 1 m step is beyond 0.3 1/m
    xy = np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]])
    flags = kinematic_infeasible(xy, np.array([0.0, 0.0, 0.5]), np.ones(3, bool),
                                 speed=np.full(3, 10.0))
    assert flags.tolist() == [False, True]
    assert KIM_LIMITS.max_accel == 10.4 and KIM_LIMITS.max_curvature == 0.3
