"""sim.agents: IDM agents on their logged paths (free motion, leaders, static and replayed
agents)."""

from __future__ import annotations

import numpy as np

from sim.agents import IDMAgents, IDMConfig

DT = 0.1
T = np.arange(1, 81) * DT  # steps 11..90
CAR = (4.5, 1.9)
FAR_EGO = np.array([[-200.0, 200.0, 0.0, 0.0]])
EGO_SIZE = np.array([[4.8, 2.0]])


def _agents(log_xy, log_heading=None, speed0=None, valid0=None, log_valid=None, **kw):
    """IDMAgents for B = 1 from logged positions (A, 80, 2) and their step-10 state (the
    straight-line extrapolation one step back unless given)."""
    log_xy = np.asarray(log_xy, float)
    a = log_xy.shape[0]
    xy0 = 2 * log_xy[:, 0] - log_xy[:, 1]
    d = log_xy[:, 1] - log_xy[:, 0]
    heading = np.arctan2(d[:, 1], d[:, 0]) if log_heading is None else log_heading[:, 0]
    log_heading = (np.repeat(heading[:, None], 80, 1) if log_heading is None
                   else log_heading)
    speed0 = np.linalg.norm(d, axis=-1) / DT if speed0 is None else np.asarray(speed0)
    valid0 = np.ones(a, bool) if valid0 is None else valid0
    log_valid = np.ones((a, 80), bool) if log_valid is None else log_valid
    return IDMAgents(xy0[None], heading[None], speed0[None], np.tile(CAR, (1, a, 1)),
                     valid0[None], log_xy[None], log_heading[None], log_valid[None], **kw)


def _run(agents, ego=FAR_EGO, steps=80):
    xy, heading, valid, speed = [], [], [], []
    for _ in range(steps):
        agents.advance(ego, EGO_SIZE)
        s = agents.states()
        xy.append(s[0][0]), heading.append(s[1][0]), valid.append(s[2][0])
        speed.append(agents.speeds()[0])
    return (np.stack(xy, 1), np.stack(heading, 1), np.stack(valid, 1), np.stack(speed, 1))


def _line(s, y=0.0):
    return np.stack([s, np.full_like(s, y)], -1)


def test_free_agents_reproduce_their_logged_motion():
    tt = np.minimum(T, 4.0)
    braking = 10.0 * tt - 0.75 * tt ** 2 + np.where(T > 4.0, 4.0 * (T - 4.0), 0.0)
    radius, w = 25.0, 8.0 / 25.0  # 8 m/s on a 25 m radius
    curve = np.stack([radius * np.sin(w * T), 30.0 + radius * (1 - np.cos(w * T))], -1)
    log = np.stack([_line(10.0 * T), _line(braking, 10.0), curve])
    heading = np.stack([np.zeros(80), np.zeros(80), w * T])
    heading0 = np.array([0.0, 0.0, 0.0])
    xy0 = np.array([[0.0, 0.0], [0.0, 10.0], [0.0, 30.0]])
    agents = IDMAgents(xy0[None], heading0[None], np.array([[10.0, 10.0, 8.0]]),
                       np.tile(CAR, (1, 3, 1)), np.ones((1, 3), bool), log[None],
                       heading[None], np.ones((1, 3, 80), bool))
    xy, head, valid, _ = _run(agents)
    err = np.linalg.norm(xy - log, axis=-1)
    assert err[0].max() < 1e-9                      # constant speed: exactly the log
    assert err[1].max() < 0.5, err[1].max()         # braking 10 -> 4 m/s at 1.5 m/s^2
    assert err[2].max() < 0.1, err[2].max()         # a curve at constant speed
    assert np.abs(head[2] - heading[2]).max() < 0.02
    assert valid.all()


def test_agent_stops_behind_a_stopped_ego():
    agents = _agents(_line(8.0 * T)[None])           # 8 m/s along y = 0
    ego = np.array([[35.0, 0.3, 0.1, 0.0]])          # stopped on its path, 35 m ahead
    xy, _, _, speed = _run(agents, ego)
    ext = 0.5 * (4.8 * np.cos(0.1) + 2.0 * np.sin(0.1))
    gap = 35.0 - xy[0, :, 0] - 0.5 * CAR[0] - ext
    assert gap.min() >= IDMConfig().min_gap_m, gap.min()
    assert speed[0, -1] < 0.3 and gap[-1] < 2.0      # it has (nearly) stopped, close behind
    assert np.all(np.diff(xy[0, :, 0]) >= 0.0)       # no reversing


def test_agent_stops_behind_a_parked_agent_on_its_path():
    log = np.stack([_line(8.0 * T), np.tile([30.0, 0.2], (80, 1))])
    agents = _agents(log, speed0=[8.0, 0.0])
    assert agents.static[0].tolist() == [False, True]
    xy, _, _, speed = _run(agents)
    gap = xy[1, :, 0] - xy[0, :, 0] - CAR[0]
    assert gap.min() >= IDMConfig().min_gap_m and speed[0, -1] < 0.5
    np.testing.assert_allclose(xy[1], log[1])        # the parked car stays where it is


def test_nothing_ahead_accelerates_at_most_max_accel():
    log = _line(1.5 * T ** 2)[None]                   # the log pulls away at 3 m/s^2
    agents = _agents(log, speed0=[0.0])
    _, _, _, speed = _run(agents)
    dv = np.diff(np.concatenate([[0.0], speed[0]]))
    cfg = IDMConfig()
    assert dv.max() <= cfg.max_accel * DT + 1e-12
    assert dv[:10].min() > 0.9 * cfg.max_accel * DT  # and does accelerate


def test_a_car_in_the_next_lane_is_not_a_leader():
    log = np.stack([_line(8.0 * T), np.tile([20.0, 3.6], (80, 1))])
    agents = _agents(log, speed0=[8.0, 0.0])
    xy, _, _, _ = _run(agents)
    np.testing.assert_allclose(xy[0], log[0], atol=1e-9)


def test_replayed_and_invalid_agents_follow_the_log():
    log = np.stack([_line(8.0 * T), _line(5.0 * T, 5.0), _line(6.0 * T, -5.0)])
    log_valid = np.ones((3, 80), bool)
    log_valid[0, 50:] = False                          # leaves the scene at step 61
    valid0 = np.array([True, False, True])             # agent 1 appears after step 10
    replay = np.array([[False, False, True]])          # e.g. a pedestrian
    agents = _agents(log, valid0=valid0, log_valid=log_valid, replay=replay)
    xy, _, valid, _ = _run(agents)
    assert agents.reactive[0].tolist() == [True, False, False]
    assert valid[0, :50].all() and not valid[0, 50:].any()
    assert not valid[1].any()                          # never valid: not valid at step 10
    np.testing.assert_allclose(xy[2], log[2])
    np.testing.assert_allclose(xy[0, :50], log[0, :50], atol=1e-9)


def test_rollouts_are_independent_across_the_batch():
    log = np.stack([_line(8.0 * T), np.tile([30.0, 0.2], (80, 1))])
    ego = np.array([[25.0, 0.0, 0.0, 0.0], [-200.0, 200.0, 0.0, 0.0]])
    one = _agents(log, speed0=[8.0, 0.0])
    xy0, h0 = one.xy0, one.heading0
    both = IDMAgents(np.repeat(xy0, 2, 0), np.repeat(h0, 2, 0), np.array([[8.0, 0.0]] * 2),
                     np.tile(CAR, (2, 2, 1)), np.ones((2, 2), bool),
                     np.repeat(log[None], 2, 0), np.zeros((2, 2, 80)), np.ones((2, 2, 80), bool))
    for _ in range(80):
        both.advance(ego, np.repeat(EGO_SIZE, 2, 0))
    for b in range(2):
        single = _agents(log, speed0=[8.0, 0.0])
        _run(single, ego[b:b + 1])
        np.testing.assert_allclose(both.states()[0][b], single.states()[0][0], atol=1e-12)
    # the stopped ego at 25 m stops agent 0 earlier than the parked car at 30 m does
    assert both.states()[0][0, 0, 0] < both.states()[0][1, 0, 0] - 4.0
