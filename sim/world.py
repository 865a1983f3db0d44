"""The simulated world of one (scenario, ego) pair, and the planner input built from it.

A :class:`World` holds the decoded scenario as logged and the **scene frame**: the ego frame
of the store's sample at the current step (origin at the ego's logged position, x along its
heading). At a replan at step ``t`` the planner's input is built by the very code that wrote
the sample store (:func:`features.extract.extract_sample`) on a copy of the scenario whose
ego rows from the current step on are the simulated states, and (reactive agents) whose
simulated agents' rows are theirs, with ``current_time_index = t``: the ego history is the
simulated past, the other agents and the map as logged at ``t``, the signal states those
of ``t``. The goal points of that sample are the logged ego positions still ahead of ``t``
(the paper's oracle goal, as in open loop). Goal points past the log's last valid ego step
(every replan from step 50 on has some: the log ends at step 90) are, by default
(``goals_past_log="constant_velocity"``), the log's last state extrapolated at its logged
velocity, so that the goal input keeps the form the models were trained on; ``"none"``
leaves them invalid (zeros), as the store writes a sample whose log ends early: an input
the models never met in training (all five points there), on which they brake (the README:
closed loop).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from features.config import FUTURE_STEPS, STEP_S, FeatureConfig
from features.extract import Scene, agent_tracks, extract_sample, prepare_scene
from womd_curation.scenario import Scenario


class SimError(ValueError):
    """A rollout cannot be simulated (the scenario is too short, the ego invalid at the
    current step): the stage records the reason for that rollout."""


GOALS_PAST_LOG = ("constant_velocity", "none")
"""What a replan's goal points past the log's last valid ego step are (the module docstring)."""


def _wrap(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2.0 * np.pi) - np.pi


@dataclass(frozen=True)
class Pose:
    """A planar frame: origin (x, y) and heading, in the frame it is given in."""

    x: float
    y: float
    heading: float

    def to_parent(self, xy: np.ndarray) -> np.ndarray:
        """Points (..., 2) in this frame -> the parent frame."""
        c, s = np.cos(self.heading), np.sin(self.heading)
        x, y = xy[..., 0], xy[..., 1]
        return np.stack([self.x + c * x - s * y, self.y + s * x + c * y], axis=-1)

    def from_parent(self, xy: np.ndarray) -> np.ndarray:
        """Points (..., 2) in the parent frame -> this frame."""
        c, s = np.cos(self.heading), np.sin(self.heading)
        dx, dy = xy[..., 0] - self.x, xy[..., 1] - self.y
        return np.stack([c * dx + s * dy, -s * dx + c * dy], axis=-1)


@dataclass(frozen=True, eq=False)
class World:
    """One (scenario, ego) pair to simulate from its current step to its last.

    Attributes:
        scenario: the decoded scenario, as logged.
        ego: the ego's track index.
        config: the features config of the store (the planner input is built with it).
        frame: the scene frame in world coordinates (the ego's state at the current step,
            exactly as extract_sample takes it).
        agents: (A',) track indices of the sample's agent slots at the current step.
    """

    scenario: Scenario
    ego: int
    config: FeatureConfig
    frame: Pose
    agents: np.ndarray

    @classmethod
    def build(cls, scenario: Scenario, ego: int, config: FeatureConfig) -> World:
        """Raises SimError where the scenario cannot be simulated."""
        t, cur = scenario.tracks, int(scenario.current_time_index)
        if t.num_steps < cur + 1 + FUTURE_STEPS:
            raise SimError(f"the scenario has {t.num_steps} steps; a rollout from step {cur} "
                           f"needs {cur + 1 + FUTURE_STEPS}")
        if scenario.map_features.num_features == 0:
            raise SimError("the scenario has no map: the planners would have no map input and "
                           "off-road could not be judged")
        if not (0 <= ego < t.num_tracks and t.valid[ego, cur]):
            raise SimError(f"ego track {ego} is not valid at the current step {cur}")
        h0 = float(_wrap(np.float64(t.heading[ego, cur])))
        frame = Pose(float(t.x[ego, cur]), float(t.y[ego, cur]), h0)
        return cls(scenario, ego, config, frame, agent_tracks(scenario, ego, config))

    @property
    def start(self) -> int:
        return int(self.scenario.current_time_index)

    def scenario_at(self, step: int, ego: np.ndarray, agents: tuple[np.ndarray, ...] | None
                    = None) -> Scenario:
        """The scenario as the planner sees it at `step`.

        Args:
            step: the replan step (start <= step).
            ego: (step - start, 4) simulated ego states [x, y, heading, speed] (scene frame)
                at steps start+1 .. step.
            agents: optional (xy (A', n, 2), heading (A', n), valid (A', n)) simulated states
                of the agent slots at steps start+1 .. step (scene frame); None: as logged.
        """
        n = step - self.start
        if ego.shape != (n, 4):
            raise ValueError(f"ego states: expected ({n}, 4), got {ego.shape}")
        t = self.scenario.tracks
        arrays = {f: getattr(t, f).copy() for f in ("x", "y", "heading", "velocity_x",
                                                      "velocity_y", "valid")}
        rows = slice(self.start + 1, step + 1)
        if n:
            self._write(arrays, np.array([self.ego]), rows, ego[None, :, :2],
                        ego[None, :, 2], ego[None, :, 3], np.ones((1, n), bool))
        if agents is not None and n and len(self.agents):
            xy, heading, valid = agents
            speed = self._speeds(xy, valid, arrays, rows)
            self._write(arrays, self.agents, rows, xy, heading, speed, valid)
        return replace(self.scenario, current_time_index=step,
                       tracks=replace(t, **arrays))

    def _speeds(self, xy: np.ndarray, valid: np.ndarray, arrays: dict, rows: slice
                ) -> np.ndarray:
        """Agent speeds (A', n) by finite differences of their positions (the first from the
        logged start state)."""
        c = self.start
        start_xy = self.frame.from_parent(np.stack([arrays["x"][self.agents, c],
                                                    arrays["y"][self.agents, c]], -1))
        path = np.concatenate([start_xy[:, None], xy], axis=1)
        return np.where(valid, np.linalg.norm(np.diff(path, axis=1), axis=-1) / STEP_S, 0.0)

    def _write(self, arrays: dict, tracks: np.ndarray, rows: slice, xy: np.ndarray,
               heading: np.ndarray, speed: np.ndarray, valid: np.ndarray) -> None:
        """Writes scene-frame states (len(tracks), n) into the world-frame track rows."""
        world = self.frame.to_parent(xy)
        h = _wrap(heading + self.frame.heading)
        idx = tracks  # (n,) with the slice `rows`: (n, steps)
        arrays["x"][idx, rows] = np.where(valid, world[..., 0], arrays["x"][idx, rows])
        arrays["y"][idx, rows] = np.where(valid, world[..., 1], arrays["y"][idx, rows])
        arrays["heading"][idx, rows] = np.where(valid, h, arrays["heading"][idx, rows])
        arrays["velocity_x"][idx, rows] = np.where(valid, speed * np.cos(h), 0.0)
        arrays["velocity_y"][idx, rows] = np.where(valid, speed * np.sin(h), 0.0)
        arrays["valid"][idx, rows] = valid

    def sample_at(self, step: int, ego: np.ndarray, agents: tuple[np.ndarray, ...] | None
                  = None, scene: Scene | None = None, eval_arrays: bool = False,
                  goals_past_log: str = "constant_velocity"
                  ) -> tuple[dict[str, np.ndarray], Pose]:
        """(the planner input at `step`: a sample as the store holds it, its frame in the
        scene frame). Arguments as :meth:`scenario_at`; `scene`: a prepared scene of the
        same scenario at `step` whose map to reuse (see :func:`scene_at`); `eval_arrays`:
        also the evaluation-only arrays (no planner reads them; zeros when False);
        `goals_past_log`: one of :data:`GOALS_PAST_LOG` (the module docstring)."""
        if goals_past_log not in GOALS_PAST_LOG:
            raise ValueError(f"goals_past_log: one of {GOALS_PAST_LOG}, got {goals_past_log!r}")
        sc = self.scenario_at(step, ego, agents)
        prepared = prepare_scene(sc, self.config) if scene is None else Scene(
            sc, self.config, scene.polylines)
        if scene is not None:  # the step's map work, shared by the egos of one scenario
            for name in ("eval_polylines", "lanes"):
                if name in scene.__dict__:
                    prepared.__dict__[name] = scene.__dict__[name]
        sample = extract_sample(sc, self.ego, self.config, prepared, eval_arrays)
        t = sc.tracks
        world = Pose(float(t.x[self.ego, step]), float(t.y[self.ego, step]),
                     float(_wrap(np.float64(t.heading[self.ego, step]))))
        if goals_past_log == "constant_velocity":
            self._extrapolate_goals(sample, step, world)
        local = self.frame.from_parent(np.array([world.x, world.y]))
        return sample, Pose(float(local[0]), float(local[1]),
                            float(_wrap(world.heading - self.frame.heading)))


    def _extrapolate_goals(self, sample: dict[str, np.ndarray], step: int, pose: Pose
                           ) -> None:
        """Fills `sample`'s invalid goal points (in place; the sample's frame is `pose`, in
        world coordinates) with the logged ego's last valid state moved on at its logged
        velocity to each point's step (held where the velocity is not finite)."""
        route, endpoint = sample["goal_route_valid"], sample["goal_endpoint_valid"]
        if route.all() and endpoint.all():
            return
        t, e = self.scenario.tracks, self.ego
        last = int(np.flatnonzero(t.valid[e])[-1])     # >= start: World.build checks it
        v = np.array([t.velocity_x[e, last], t.velocity_y[e, last]], np.float64)
        v = v if np.isfinite(v).all() else np.zeros(2)
        origin = np.array([t.x[e, last], t.y[e, last]], np.float64)

        def at(steps: np.ndarray) -> np.ndarray:
            return pose.from_parent(origin + v * ((steps - last) * STEP_S)[:, None])

        missing = ~route
        steps = step + np.asarray(self.config.goal_route_steps)[missing]
        sample["goal_route"][missing] = at(steps)
        route[missing] = True
        if not endpoint.all():
            sample["goal_endpoint"][:] = at(np.array([step + self.config.goal_endpoint_step]))[0]
            endpoint[...] = True


def scene_at(scenario: Scenario, step: int, config: FeatureConfig) -> Scene:
    """The map work of `scenario` at `step` (its signal states then), to share between the
    worlds of one scenario in :meth:`World.sample_at`."""
    return prepare_scene(replace(scenario, current_time_index=step), config)


def logged_states(world: World) -> tuple[np.ndarray, np.ndarray]:
    """(states (80, 4) [x, y, heading, speed] of the logged ego at steps start+1 .. start+80
    in the scene frame, valid (80,)): the expert's rollout, and the reference the tracker's
    tests follow."""
    t, c = world.scenario.tracks, world.start
    rows = slice(c + 1, c + 1 + FUTURE_STEPS)
    xy = world.frame.from_parent(np.stack([t.x[world.ego, rows], t.y[world.ego, rows]], -1))
    h = _wrap(t.heading[world.ego, rows].astype(np.float64) - world.frame.heading)
    v = np.hypot(t.velocity_x[world.ego, rows], t.velocity_y[world.ego, rows])
    return np.concatenate([xy, h[:, None], v[:, None]], axis=-1), t.valid[world.ego, rows]
