"""The safety stop (sim.planners.safety_stop): a plan that would run into an agent ahead is
re-timed along its own path to stop short of it; every other plan is left as it is."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from features.schema import AGENT_CHANNELS, EGO_CHANNELS
from models.geometry import boxes_overlap
from sim.planners import SafetyStop, safety_stop, stop_before, with_safety_stop

T = np.arange(1, 81) * 0.1


def _scene(agents: list[tuple[float, float, float, float]], speed: float = 10.0) -> dict:
    """One scene: the ego at the origin driving +x at `speed`; agents (x, y, vx, vy) of
    4.5 x 2 m, yaw along their velocity (+x when standing)."""
    a = np.zeros((1, 16, len(AGENT_CHANNELS)), np.float32)
    valid = np.zeros((1, 16), bool)
    for i, (x, y, vx, vy) in enumerate(agents):
        a[0, i, [AGENT_CHANNELS.index(c) for c in ("x", "y", "vx", "vy")]] = x, y, vx, vy
        yaw = np.arctan2(vy, vx) if vx or vy else 0.0
        a[0, i, AGENT_CHANNELS.index("cos_yaw")] = np.cos(yaw)
        a[0, i, AGENT_CHANNELS.index("sin_yaw")] = np.sin(yaw)
        a[0, i, AGENT_CHANNELS.index("length")] = 4.5
        a[0, i, AGENT_CHANNELS.index("width")] = 2.0
        valid[0, i] = True
    history = np.zeros((1, 11, len(EGO_CHANNELS)), np.float32)
    history[0, :, EGO_CHANNELS.index("vx")] = speed
    history[0, :, EGO_CHANNELS.index("cos_heading")] = 1.0
    return {"agents": a, "agents_valid": valid, "ego_history": history}


def _straight(speed: float = 10.0) -> np.ndarray:
    return np.stack([speed * T, np.zeros_like(T)], axis=-1)[None]      # (1, 80, 2)


def _overlaps(plan: np.ndarray, x: float) -> bool:
    """Whether the ego's box (4.8 x 2, heading +x) on plan (80, 2) ever overlaps the box of
    a stopped agent at (x, 0)."""
    p = torch.as_tensor(plan)
    t = lambda *v: torch.tensor(v, dtype=p.dtype)  # noqa: E731
    return bool(boxes_overlap(p, torch.zeros(80, dtype=p.dtype), t(4.8, 2.0), t(x, 0.0),
                              t(0.0)[0], t(4.5, 2.0)).any())


def test_a_plan_into_a_stopped_car_stops_short_of_it():
    plan = _straight()
    scene = _scene([(25.0, 0.3, 0.0, 0.0)])
    assert _overlaps(plan[0], 25.0)
    out, stopped = safety_stop(scene, plan)
    assert stopped.tolist() == [True]
    assert not _overlaps(out[0], 25.0)
    # the last point short of the contact: the ego's front (2.4 m) meets the agent's rear
    # (22.75 m) between 2.0 and 2.1 s, at x = 20 m; the stop is 2 m before it
    assert out[0, -1, 0] == pytest.approx(18.0, abs=1e-9)
    assert np.allclose(out[0, 60:], out[0, -1])                         # it stays stopped
    speed = np.linalg.norm(np.diff(np.concatenate([[[0.0, 0.0]], out[0]]), axis=0), axis=1)
    assert speed.max() / 0.1 <= 10.0 + 1e-9                             # never faster
    decel = -np.diff(speed[:15]) / 0.1 / 0.1
    assert decel.max() == pytest.approx(100 / 36, rel=1e-6)           # v^2 / (2 * 18 m)
    assert np.allclose(out[0, :, 1], 0.0)                               # the plan's own path


@pytest.mark.parametrize("agent", [
    (60.0, 0.0, 0.0, 0.0),      # ahead, but reached after the 3 s horizon
    (-12.0, 0.0, 15.0, 0.0),    # behind and faster: braking would not help
    (25.0, 3.7, 0.0, 0.0),      # stopped in the next lane
    (15.0, 0.0, 10.0, 0.0),     # ahead at the ego's own speed
    (20.0, 14.0, 0.0, -8.0),    # crossing the plan at speed: left to the planner
])
def test_plans_that_meet_no_agent_ahead_are_kept(agent):
    plan = _straight()
    out, stopped = safety_stop(_scene([agent]), plan)
    assert stopped.tolist() == [False]
    assert np.array_equal(out, plan)


def test_the_deceleration_is_capped_and_the_plan_is_never_overtaken():
    plan = _straight(15.0)[0]
    capped = stop_before(plan, 15.0, 5.0, max_decel=6.0)               # needs 22.5 m/s^2
    assert capped[-1, 0] == pytest.approx(15.0 ** 2 / 12.0, rel=1e-9)  # stops at 6 m/s^2
    slow = np.stack([2.0 * T, np.zeros_like(T)], axis=-1)              # slower than the brake
    kept = stop_before(slow, 15.0, 100.0, max_decel=6.0)
    assert np.allclose(kept, slow)
    assert np.array_equal(stop_before(slow, 0.0, 3.0, max_decel=6.0), np.zeros_like(slow))


def test_with_safety_stop_wraps_a_planner():
    scene = _scene([(25.0, 0.0, 0.0, 0.0)])
    plan = with_safety_stop(lambda samples, replan: _straight(), SafetyStop(buffer_m=0.0))
    out = plan(scene, 0)
    assert out[0, -1, 0] == pytest.approx(20.0, abs=1e-9)
    with pytest.raises(ValueError, match="safety stop"):
        SafetyStop(horizon_s=0.0)


def test_standing_agents_at_any_angle_and_slower_leads_stop_the_ego():
    plan = _straight()
    crossing = _scene([(20.0, 14.0, 0.0, -8.0)])
    assert safety_stop(crossing, plan, SafetyStop(lead_deg=180.0))[1].tolist() == [True]
    across = _scene([(25.0, 0.0, 0.0, 0.0)])
    yaw = np.pi / 2                                     # a car standing across the lane
    across["agents"][0, 0, AGENT_CHANNELS.index("cos_yaw")] = np.cos(yaw)
    across["agents"][0, 0, AGENT_CHANNELS.index("sin_yaw")] = np.sin(yaw)
    assert safety_stop(across, plan)[1].tolist() == [True]
    slower = _scene([(12.0, 0.5, 3.0 * np.cos(0.5), 3.0 * np.sin(0.5))])  # 29 deg, 3 m/s
    out, stopped = safety_stop(slower, plan)
    assert stopped.tolist() == [True] and out[0, -1, 0] < 12.0
