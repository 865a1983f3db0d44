"""sim.tracker: closed-loop tracking of logged-like plans with replanning every 10 steps
(the plan re-cut from the same reference at each replan), vectorised over mixed cases."""

from __future__ import annotations

import numpy as np
import pytest

from sim.dynamics import step
from sim.tracker import TrackerConfig, track

DT = 0.1
CASES = ("straight", "curve", "brake", "pull_away")
MEAN_ERROR_M = 0.3     # the bound each case's mean position error must stay below
SPEED_ERROR_M_S = 0.1  # the bound on the mean |speed error|


def _reference(case: str, steps: int = 80) -> np.ndarray:
    """(steps + 1, 4) states at t = 0..steps (scene frame, analytic): x, y, heading, speed."""
    t = np.arange(steps + 1) * DT
    h0, x0, y0, kappa = 0.4, 3.0, -2.0, 0.0
    if case == "straight":
        s, v = 10.0 * t, np.full_like(t, 10.0)
    elif case == "curve":  # 30 m radius at 10 m/s
        s, v, kappa = 10.0 * t, np.full_like(t, 10.0), 1.0 / 30.0
    elif case == "brake":  # 10 m/s, -3 m/s^2 to a stop at 3.33 s, then standing
        tt = np.minimum(t, 10.0 / 3.0)
        s, v = 10.0 * tt - 1.5 * tt ** 2, np.maximum(10.0 - 3.0 * t, 0.0)
    else:  # pull away from rest at 2 m/s^2 to 12 m/s
        s = np.where(t < 6.0, t ** 2, 36.0 + 12.0 * (t - 6.0))
        v = np.minimum(2.0 * t, 12.0)
    heading = h0 + kappa * s
    if kappa:
        x = x0 + (np.sin(heading) - np.sin(h0)) / kappa
        y = y0 - (np.cos(heading) - np.cos(h0)) / kappa
    else:
        x, y = x0 + s * np.cos(h0), y0 + s * np.sin(h0)
    return np.stack([x, y, heading, v], -1)


def closed_loop(refs: np.ndarray, plan_xy: np.ndarray | None = None, replan: int = 10,
                config: TrackerConfig = TrackerConfig()) -> np.ndarray:
    """Track refs (B, 81, 4) from refs[:, 0] for 80 steps, replanning every `replan` steps:
    the plan at step t is plan_xy[:, t+1..t+80] (default refs' positions), the last point
    held beyond the end. Returns the rollout (B, 80, 4) at t = 1..80."""
    plan_xy = refs[..., :2] if plan_xy is None else plan_xy
    state, out = refs[:, 0].copy(), []
    for t in range(80):
        if t % replan == 0:
            plan, start = plan_xy[:, np.minimum(np.arange(t + 1, t + 81), 80)], t
        accel, curvature = track(state, plan, t - start, config)
        state = step(state, accel, curvature)
        out.append(state)
    return np.stack(out, axis=1)


def _errors(refs, rollout):
    pos = np.linalg.norm(rollout[..., :2] - refs[:, 1:, :2], axis=-1)
    return pos, np.abs(rollout[..., 3] - refs[:, 1:, 3])


def test_tracks_logged_like_plans_closely():
    refs = np.stack([_reference(c) for c in CASES])  # B = 4, one of each case
    pos, speed = _errors(refs, closed_loop(refs))
    assert np.all(pos.mean(axis=1) < MEAN_ERROR_M), dict(zip(CASES, pos.mean(axis=1)))
    assert np.all(speed.mean(axis=1) < SPEED_ERROR_M_S), dict(zip(CASES, speed.mean(1)))
    # the first 7 s (before the reference ends and the held last point stops the plan)
    assert np.all(pos[:, :70].max(axis=1) < 0.1), pos[:, :70].max(axis=1)


def test_batch_rows_do_not_interact():
    refs = np.stack([_reference(c) for c in CASES])
    together = closed_loop(refs)
    for i in range(len(CASES)):
        np.testing.assert_allclose(together[i], closed_loop(refs[i:i + 1])[0], atol=1e-12)


def test_follows_a_plan_that_stops():
    refs = _reference("brake")[None]
    rollout = closed_loop(refs)
    assert rollout[0, -1, 3] == pytest.approx(0.0, abs=0.05)
    moved = np.diff(np.concatenate([refs[:, :1], rollout], 1)[0, :, :2], axis=0)
    along = moved @ np.array([np.cos(0.4), np.sin(0.4)])
    assert np.all(along >= -1e-12)  # never reverses
    assert np.all(rollout[0, :, 3] >= 0.0)
    stop = refs[0, -1, :2]
    assert np.linalg.norm(rollout[0, -1, :2] - stop) < 0.1
    assert np.abs(rollout[0, 40:, 3]).max() < 0.3  # stays (nearly) stopped after 4 s


def test_standing_plan_keeps_the_ego_standing():
    refs = np.zeros((2, 81, 4))
    refs[1, :, :2] = [5.0, -1.0]
    refs[1, :, 2] = 1.0
    rollout = closed_loop(refs)
    np.testing.assert_allclose(rollout[..., :2], refs[:, 1:, :2], atol=1e-9)
    assert np.all(np.abs(rollout[..., 3]) < 1e-9)


def test_noisy_logged_like_plans():
    """Plans with the 2 cm position jitter of logged tracks are still followed closely."""
    refs = np.stack([_reference(c) for c in CASES])
    noisy = refs[..., :2] + np.random.default_rng(0).normal(0.0, 0.02, refs[..., :2].shape)
    rollout = closed_loop(refs, plan_xy=noisy)
    pos, speed = _errors(refs, rollout)
    assert np.all(pos.mean(axis=1) < MEAN_ERROR_M), dict(zip(CASES, pos.mean(axis=1)))
    assert np.all(np.abs(rollout[..., 3] - refs[:, 1:, 3]).mean(1) < 0.2)


def test_elapsed_per_row_and_limits():
    ref = _reference("curve")
    plan = np.repeat(ref[None, 1:, :2], 2, axis=0)
    state = np.stack([ref[0], ref[3]])
    a, k = track(state, plan, np.array([0, 3]))
    a0, k0 = track(state[:1], plan[:1], 0)
    a3, k3 = track(state[1:], plan[1:], 3)
    np.testing.assert_allclose([a[0], k[0], a[1], k[1]], [a0[0], k0[0], a3[0], k3[0]])
    # on the circle: about its curvature, a little more (the step moves along the heading
    # at its start, outside the circle; the 2.5-5 m look-ahead steers that back)
    np.testing.assert_allclose(k, 1.0 / 30.0, rtol=0.2)
    # far off the plan: the commands stay within the bicycle limits
    a, k = track(np.array([[0.0, 50.0, 3.0, 30.0]]), plan[:1], 0)
    assert abs(a[0]) <= 6.0 and abs(k[0]) <= 0.3
