"""Closed-loop rollouts: a planner drives B worlds from the current step to the last.

Every ``replan_every`` steps (from the current step, 10) each world's planner input is built
from its simulated state (``sim.world``), the planner returns one plan per world, and for the
next ``replan_every`` steps the tracker (``sim.tracker``) turns the newest plan into an
acceleration and a curvature that the kinematic bicycle (``sim.dynamics``) integrates. The
other agents are replayed as logged (``agents = "log"``, non-reactive) or move along their
logged paths at IDM speeds (``"idm"``, ``sim.agents``), reacting to the simulated ego. The B
worlds advance in lock step, so each replan is one batched planner call.
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from features.config import FUTURE_STEPS
from features.schema import AGENT_CHANNELS, AGENT_IS_PARKED
from sim.agents import IDMAgents, IDMConfig
from sim.dynamics import BicycleLimits, step
from sim.planners import PlanFn
from sim.tracker import TrackerConfig, track
from sim.world import GOALS_PAST_LOG, World, scene_at

AGENT_MODES = ("log", "idm")
AGENT_IS_VEHICLE = AGENT_CHANNELS.index("is_vehicle")


@dataclass(frozen=True)
class SimConfig:
    """Attributes:
        replan_every: R, steps between replans (10 = 1 s; 5 and 20 as options).
        agents: "log" (non-reactive log replay) or "idm" (reactive, ``sim.agents``).
        limits: the bicycle's action limits.
        tracker: the tracker's gains.
        idm: the reactive agents' parameters.
        goals_past_log: a replan's goal points past the log's end (``sim.world``):
            "constant_velocity" (the log extrapolated) or "none" (invalid, zeros).
    """

    replan_every: int = 10
    agents: str = "log"
    goals_past_log: str = "constant_velocity"
    limits: BicycleLimits = field(default_factory=BicycleLimits)
    tracker: TrackerConfig = field(default_factory=TrackerConfig)
    idm: IDMConfig = field(default_factory=IDMConfig)

    def __post_init__(self) -> None:
        if not 1 <= self.replan_every <= FUTURE_STEPS:
            raise ValueError(f"replan_every: 1..{FUTURE_STEPS} steps, got {self.replan_every}")
        if self.agents not in AGENT_MODES:
            raise ValueError(f"agents: one of {AGENT_MODES}, got {self.agents!r}")
        if self.goals_past_log not in GOALS_PAST_LOG:
            raise ValueError(f"goals_past_log: one of {GOALS_PAST_LOG}, got "
                             f"{self.goals_past_log!r}")


@dataclass(frozen=True)
class Rollouts:
    """B rollouts, scene frame, steps start+1 .. start+80.

    Attributes:
        states: (B, 80, 4) ego [x, y, heading, speed].
        agents_xy, agents_heading, agents_valid: (B, A, 80, 2), (B, A, 80), (B, A, 80): the
            agents of the store's slots as simulated (the log for non-reactive runs).
        plans: (B, R', 80, 2) each replan's plan in the scene frame (R' replans).
        seconds: wall time spent building inputs ("features"), planning ("planning") and
            tracking + integrating ("dynamics").
    """

    states: np.ndarray
    agents_xy: np.ndarray
    agents_heading: np.ndarray
    agents_valid: np.ndarray
    plans: np.ndarray
    seconds: dict[str, float]


def initial_state(start: Mapping[str, np.ndarray]) -> np.ndarray:
    """(B, 4) the ego at the current step in the scene frame: the origin, heading 0, its
    logged speed (the sample's current ego velocity)."""
    v = start["ego_history"][:, -1, 4:6].astype(np.float64)
    b = len(v)
    return np.stack([np.zeros(b), np.zeros(b), np.zeros(b), np.hypot(v[:, 0], v[:, 1])], -1)


def _log_agents(start: Mapping[str, np.ndarray]) -> tuple[np.ndarray, ...]:
    return (start["eval_agents_future"].astype(np.float64),
            start["eval_agents_future_heading"].astype(np.float64),
            start["eval_agents_future_valid"].astype(bool))


def _idm(start: Mapping[str, np.ndarray], config: IDMConfig) -> IDMAgents:
    a = start["agents"].astype(np.float64)
    xy, log_h, log_v = _log_agents(start)
    # parked vehicles stay put; agents that are not vehicles (pedestrians, cyclists) are
    # replayed as logged, as nuPlan's IDM agents are vehicles only
    return IDMAgents(a[..., 0:2], np.arctan2(a[..., 5], a[..., 4]), np.hypot(a[..., 2], a[..., 3]),
                     a[..., 6:8], start["agents_valid"].astype(bool), xy, log_h, log_v, config,
                     parked=a[..., AGENT_IS_PARKED] > 0.5,
                     replay=a[..., AGENT_IS_VEHICLE] < 0.5)


def _stack(samples: Sequence[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    return {k: np.stack([s[k] for s in samples]) for k in samples[0]}


def _to_scene(plan: np.ndarray, poses: Sequence) -> np.ndarray:
    """Plans (B, 80, 2) in each sample's ego frame -> the scene frame."""
    return np.stack([p.to_parent(x) for p, x in zip(poses, plan)])


def simulate(worlds: Sequence[World], start: Mapping[str, np.ndarray], plan: PlanFn,
             config: SimConfig = SimConfig()) -> Rollouts:
    """Roll B worlds out under `plan`.

    Args:
        worlds: the B worlds (one start step for all).
        start: their store samples at the start step (B, ...): the initial speed and, for
            the agents, the slots' logged states.
        plan: the planner.
        config: replanning, agents, dynamics, tracker.
    """
    b, r = len(worlds), config.replan_every
    c0 = worlds[0].start
    if any(w.start != c0 for w in worlds):
        raise ValueError("simulate: the worlds must share their start step")
    seconds = {"features": 0.0, "planning": 0.0, "dynamics": 0.0}
    log_xy, log_h, log_v = _log_agents(start)
    reactive = _idm(start, config.idm) if config.agents == "idm" else None
    ag_xy, ag_h, ag_v = np.zeros_like(log_xy), np.zeros_like(log_h), np.zeros_like(log_v)
    state = initial_state(start)
    states = np.zeros((b, FUTURE_STEPS, 4))
    plans, current, ego_size = [], None, start["eval_ego_size"].astype(np.float64)
    scenarios = {id(w.scenario): w.scenario for w in worlds}
    for i in range(FUTURE_STEPS):
        if i % r == 0:
            t0 = time.perf_counter()
            shared = {key: scene_at(sc, c0 + i, worlds[0].config)
                      for key, sc in scenarios.items()}
            built = [w.sample_at(c0 + i, states[j, :i], _agents_so_far(
                reactive, ag_xy, ag_h, ag_v, j, i, len(w.agents)), shared[id(w.scenario)],
                goals_past_log=config.goals_past_log)
                     for j, w in enumerate(worlds)]
            t1 = time.perf_counter()
            local = plan(_stack([s for s, _ in built]), i // r)
            t2 = time.perf_counter()
            current = _to_scene(local, [p for _, p in built])
            plans.append(current)
            seconds["features"] += t1 - t0
            seconds["planning"] += t2 - t1
        t0 = time.perf_counter()
        accel, curvature = track(state, current, i % r, config.tracker, config.limits)
        if reactive is not None:  # the agents react to the ego at their own step
            reactive.advance(state, ego_size)
            ag_xy[:, :, i], ag_h[:, :, i], ag_v[:, :, i] = reactive.states()
        state = step(state, accel, curvature, config.limits)
        states[:, i] = state
        seconds["dynamics"] += time.perf_counter() - t0
    if reactive is None:
        ag_xy, ag_h, ag_v = log_xy, log_h, log_v
    return Rollouts(states, ag_xy, ag_h, ag_v, np.stack(plans, axis=1), seconds)


def _agents_so_far(reactive: IDMAgents | None, xy: np.ndarray, heading: np.ndarray,
                   valid: np.ndarray, j: int, i: int, n: int) -> tuple[np.ndarray, ...] | None:
    """World j's simulated agent slots 0..n-1 at steps 1..i (None: replayed as logged)."""
    if reactive is None:
        return None
    return xy[j, :n, :i], heading[j, :n, :i], valid[j, :n, :i]
