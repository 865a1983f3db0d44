"""sim.metrics: closed-loop metrics of rollouts.

The logged future replayed as the rollout (synthetic held-out samples of the project's
generator; the 22 real WOMD egos where ``../shared/womd_samples`` is present) scores as the
log: ADE 0, progress 1, no collision. On hand-made scenes: braking to a stop at once makes
no progress (composite 0); steering across a road edge is off-road from the step a box
corner crosses it; nuPlan's collision types (into a parked car: at fault; rear-ended while
stopped or slower: not at fault; a lateral contact: at fault only when spanning two lanes);
TTC when closing fast on an agent ahead; driving against the lane (direction compliance 0 /
0.5 / 1); off-route and log divergence; a kinematically infeasible heading jump.
"""

from __future__ import annotations

import math
import numpy as np
import pytest
import torch

from features import FeatureConfig, extract_sample
from features.schema import EVAL_ALL_M
from models.geometry import box_corners
from sim.metrics import ClosedLoopConfig, rollout_batch, rollout_metrics
from womd_curation.synthetic import SyntheticConfig, generate_shards

from _egos import kept_egos, real_paths, stack

pytestmark = pytest.mark.usefixtures("one_torch_thread")
T = 80
TIME = np.arange(1, T + 1) * 0.1


# ---------------------------------------------------------------- helpers



def _replay(arrays: dict) -> tuple[np.ndarray, np.ndarray]:
    """The logged future as a rollout: positions, logged heading, speed from positions
    (backward differences, the current position before the first)."""
    fut, fv = arrays["future"].astype(np.float64), arrays["future_valid"]
    step = np.linalg.norm(np.diff(np.concatenate([np.zeros_like(fut[:, :1]), fut], 1), axis=1),
                          axis=-1)
    states = np.concatenate([fut, arrays["future_heading"][..., None], step[..., None] / 0.1], -1)
    return states, fv


def _metrics(states: np.ndarray, arrays: dict, valid: np.ndarray | None = None,
             config: ClosedLoopConfig = ClosedLoopConfig()) -> dict:
    states = states if states.ndim == 3 else states[None]
    valid = np.ones(states.shape[:2], bool) if valid is None else valid
    return rollout_metrics(states, valid, rollout_batch(arrays, slice(None)), config)


def _scene(v0: float = 10.0, agents: int = 2, lane_y: float = 0.0,
           curbs: float | None = None) -> dict:
    """Store arrays of one scene: the ego (4.5 x 2 m) moving +x at v0 in its history and its
    logged future, a drivable lane along +x at y = lane_y from x = -100 to 300 m (20 pieces),
    road edges far away (y = +-30 m) and, with `curbs`, at y = +-curbs (the road between)."""
    edges = 4
    a = {"ego_history": np.zeros((1, 11, 6), np.float32),
         "ego_history_valid": np.ones((1, 11), bool),
         "agents": np.zeros((1, agents, 11), np.float32),
         "agents_valid": np.zeros((1, agents), bool),
         "eval_agents_future": np.zeros((1, agents, T, 2), np.float32),
         "eval_agents_future_heading": np.zeros((1, agents, T), np.float32),
         "eval_agents_future_valid": np.zeros((1, agents, T), bool),
         "eval_ego_size": np.float32([[4.5, 2.0]]),
         "eval_lanes": np.zeros((1, 20, 10, 2), np.float32),
         "eval_lanes_valid": np.ones((1, 20), bool),
         "eval_road_edges": np.zeros((1, edges, 10, 2), np.float32),
         "eval_road_edges_valid": np.zeros((1, edges), bool),
         "eval_road_edges_z": np.zeros((1, edges, 10), np.float32),
         "eval_road_edges_ends": np.zeros((1, edges, 2, 3), np.float32),
         "eval_road_edges_ends_valid": np.zeros((1, edges, 2), bool),
         "eval_map_radius": np.full((1, 2), EVAL_ALL_M, np.float32),
         "future": np.stack([v0 * TIME, np.zeros(T)], -1)[None].astype(np.float32),
         "future_heading": np.zeros((1, T), np.float32),
         "future_valid": np.ones((1, T), bool)}
    a["ego_history"][0, :, 0] = v0 * np.arange(-10, 1) * 0.1
    a["ego_history"][0, :, 2] = 1.0
    a["ego_history"][0, :, 4] = v0
    for i in range(20):
        a["eval_lanes"][0, i] = np.stack([np.linspace(-100 + 20 * i, -80 + 20 * i, 10),
                                          np.full(10, lane_y)], -1)
    for slot, y in enumerate([30.0, -30.0] + ([curbs, -curbs] if curbs else [])):
        x = np.linspace(300, -100, 10) if y > 0 else np.linspace(-100, 300, 10)  # road on the left
        a["eval_road_edges"][0, slot] = np.stack([x, np.full(10, y)], -1)
        a["eval_road_edges_valid"][0, slot] = True
    return a


def _agent(a: dict, slot: int, xy: np.ndarray, heading: float, xy0: np.ndarray,
           size: tuple[float, float] = (4.5, 2.0)) -> None:
    """Agent `slot`: current position xy0 (2,), logged future xy (T, 2), constant heading."""
    a["agents"][0, slot, :2] = xy0
    a["agents"][0, slot, 4:8] = (math.cos(heading), math.sin(heading), *size)
    a["agents_valid"][0, slot] = True
    a["eval_agents_future"][0, slot] = xy
    a["eval_agents_future_heading"][0, slot] = heading
    a["eval_agents_future_valid"][0, slot] = True


def _straight(v: float, y: float = 0.0, heading: float = 0.0) -> np.ndarray:
    """(80, 4) states moving at v along the heading from (0, y)."""
    return np.stack([v * TIME * math.cos(heading), y + v * TIME * math.sin(heading),
                     np.full(T, heading), np.full(T, v)], -1)


# ---------------------------------------------------------------- the logged future


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory) -> dict[str, np.ndarray]:
    """The SDC samples of 30 generated scenarios (seed 7, as the safety floor's)."""
    root = tmp_path_factory.mktemp("sim_metrics")
    generate_shards(root, SyntheticConfig(num_scenarios=30, num_shards=1, seed=7))
    samples = [extract_sample(sc, e, FeatureConfig())
               for sc, e in kept_egos(sorted(root.glob("*.tfrecord*")), "sdc")]
    assert len(samples) >= 20
    return stack(samples)


def test_the_logged_future_replayed_scores_as_the_log(synthetic):
    states, valid = _replay(synthetic)
    m = _metrics(states, synthetic, valid)
    assert np.all(m["ade"] == 0) and np.all(m["fde"] == 0)
    assert m["progress"] == pytest.approx(np.ones(len(states)), abs=1e-9)
    assert np.allclose(m["progress_m"], m["log_progress_m"]) and m["log_progress_m"].min() > 5
    assert not m["collision"].any() and not m["at_fault_collision"].any()
    assert not m["off_route"].any() and m["max_path_distance_m"].max() < 0.05
    assert not m["offroad"].any() and not m["ttc_violation"].any()
    assert np.all(m["direction_compliance"] == 1) and not m["uncomfortable"].any()
    assert m["score"] == pytest.approx(np.ones(len(states)), abs=1e-9)


def test_braking_to_a_stop_at_once_makes_no_progress(synthetic):
    """From the logged current speed at 6 m/s^2 (the bicycle's limit) along the current
    heading: the stop comes after v0^2 / 12 m, under a fifth of a long enough log."""
    v0 = np.linalg.norm(synthetic["ego_history"][:, -1, 4:6].astype(np.float64), axis=-1)
    t = np.minimum(TIME[None], v0[:, None] / 6.0)
    s = v0[:, None] * t - 3.0 * t ** 2
    states = np.stack([s, np.zeros_like(s), np.zeros_like(s),
                       np.maximum(v0[:, None] - 6.0 * TIME, 0.0)], -1)
    m = _metrics(states, synthetic)
    long = m["log_progress_m"] > 5.0 * np.maximum(v0 ** 2 / 12.0, 2.0) * 1.05
    assert long.sum() >= 10
    assert np.all(m["progress"][long] < 0.2) and not m["making_progress"][long].any()
    assert np.all(m["score"][long] == 0.0)
    assert m["progress_m"][long] == pytest.approx(v0[long] ** 2 / 12.0, abs=0.05)


@pytest.fixture(scope="module")
def real() -> dict[str, np.ndarray]:
    egos = kept_egos(real_paths(), "tracks_to_predict")
    assert len(egos) == 22
    return stack([extract_sample(sc, e, FeatureConfig()) for sc, e in egos])


def test_real_logged_futures_replayed_score_as_the_log(real):
    """The 22 real egos: no collision, progress 1, ADE 0, on the route; off-road only the
    one that turns into a driveway across a road edge (as the open-loop floor); three turn
    across opposite lanes (3.3-4.7 m backward along them in 1 s: compliance 0.5)."""
    states, valid = _replay(real)
    m = _metrics(states, real, valid)
    assert not m["collision"].any() and not m["ttc_violation"].any()
    assert m["progress"] == pytest.approx(np.ones(22), abs=1e-9)
    assert np.all(m["ade"] == 0) and not m["off_route"].any()
    assert m["offroad"].sum() == 1 and not m["wrong_way"].any()
    assert (m["direction_compliance"] == 0.5).sum() == 3 and m["max_backward_m"].max() < 5.0


# ---------------------------------------------------------------- road and route


def test_steering_across_a_road_edge_is_off_road_when_a_corner_crosses_it():
    """Constant curvature 0.01 1/m at 10 m/s on a 7 m road: off-road from the first step a
    box corner is beyond the edge (y > 3.5 m), before the centre crosses (< 1 s after)."""
    a = _scene(curbs=3.5)
    s, kappa = 10.0 * TIME, 0.01
    h = kappa * s
    states = np.stack([np.sin(h) / kappa, (1 - np.cos(h)) / kappa, h, np.full(T, 10.0)], -1)
    m = _metrics(states, a)
    corners = box_corners(torch.from_numpy(states[:, :2]),
                          torch.from_numpy(np.stack([np.cos(h), np.sin(h)], -1)),
                          torch.tensor([4.5, 2.0], dtype=torch.float64)).numpy()
    corner_out = int(np.argmax((corners[..., 1] > 3.5).any(-1)))
    centre_out = int(np.argmax(states[:, 1] > 3.5))
    first = int(np.argmax(m["step_offroad"][0]))
    assert m["offroad"][0] and first == corner_out == 20 and centre_out == 26
    assert m["score"][0] == 0.0
    straight = _metrics(_straight(10.0), a)
    assert not straight["offroad"][0] and straight["offroad_unknown"][0] == 0


def test_off_route_log_divergence_and_progress_along_the_log():
    a = _scene()
    beside = _metrics(np.stack([_straight(10.0, y=4.0), _straight(10.0, y=6.0)]),
                      {k: np.concatenate([v, v]) for k, v in a.items()})
    assert beside["ade"] == pytest.approx([4.0, 6.0]) and beside["fde"] == pytest.approx([4, 6])
    assert beside["off_route"].tolist() == [False, True]      # > 5 m from the log
    faster = _metrics(_straight(15.0), a)                     # beyond the log's end at 80 m
    assert not faster["off_route"][0] and faster["progress"][0] == 1.0
    assert faster["fde"][0] == pytest.approx(40.0)
    slower = _metrics(_straight(5.0), a)
    assert slower["progress"][0] == pytest.approx(0.5) and slower["making_progress"][0]
    assert slower["log_progress_m"][0] == pytest.approx(80.0)


@pytest.mark.parametrize("v, compliance", [(10.0, 0.0), (3.0, 0.5), (1.0, 1.0)])
def test_driving_against_the_lane(v, compliance):
    """Backward along the lane at v m/s: v m in 1 s (nuPlan: 1 below 2 m, 0.5 below 6 m)."""
    m = _metrics(_straight(v, heading=math.pi), _scene())
    assert m["max_backward_m"][0] == pytest.approx(v)
    assert m["direction_compliance"][0] == compliance
    assert bool(m["wrong_way"][0]) is (compliance == 0) and m["step_wrong_way"][0].all()
    along = _metrics(_straight(v), _scene())
    assert along["direction_compliance"][0] == 1.0 and not along["step_wrong_way"].any()


def test_a_heading_jump_is_kinematically_infeasible():
    states = _straight(10.0)
    states[40, 2] = 0.5                              # 0.5 rad over a 1 m step: 0.5 1/m > 0.3
    m = _metrics(states, _scene())
    assert np.flatnonzero(m["step_kinematic_infeasible"][0]).tolist() == [40, 41]
    assert not _metrics(_straight(10.0), _scene())["kinematic_infeasible"][0]


# ---------------------------------------------------------------- collisions and TTC


def test_driving_into_a_parked_car_is_an_at_fault_collision():
    a = _scene()
    _agent(a, 0, np.tile([30.0, 0.0], (T, 1)), 0.0, np.array([30.0, 0.0]))
    m = _metrics(_straight(10.0), a)
    # Contact once the ego's centre passes 30 - 4.5 = 25.5 m: step 25 (x = 26 m).
    assert m["collision"][0] and m["collision_step"][0] == 25
    assert m["at_fault_collision"][0] and np.flatnonzero(m["step_at_fault"][0]).tolist() == [25]
    assert m["ttc_violation"][0] and m["score"][0] == 0.0


@pytest.mark.parametrize("v_ego, lane_y", [(0.0, 0.0), (1.0, 0.0), (1.0, -1.5)])
def test_rear_ended_is_a_collision_but_not_at_fault(v_ego, lane_y):
    """An agent from 30 m behind at 5 m/s hits the ego stopped (STOPPED_EGO) or slower
    (ACTIVE_REAR: behind the rear axle, even while the ego spans two lanes); the ego's
    score stays 1."""
    a = _scene(v0=v_ego, lane_y=lane_y)
    _agent(a, 0, np.stack([-30.0 + 5.0 * TIME, np.zeros(T)], -1), 0.0, np.array([-30.0, 0.0]))
    m = _metrics(_straight(v_ego), a)
    assert m["collision"][0] and not m["at_fault_collision"][0]
    assert not m["ttc_violation"][0] and m["score"][0] == 1.0


@pytest.mark.parametrize("lane_y, fault", [(0.0, False), (-1.5, True)])
def test_a_lateral_contact_is_at_fault_only_when_spanning_two_lanes(lane_y, fault):
    """An agent crossing from the left at 3 m/s meets the ego's side (not its bumper) at
    step 22; the ego on its lane's centreline is not at fault, 1.5 m off it (its box 0.65 m
    into the next 3.7 m lane) it is (nuPlan: ACTIVE_LATERAL in multiple lanes)."""
    a = _scene(v0=5.0, lane_y=lane_y)
    _agent(a, 0, np.stack([np.full(T, 11.0), 10.0 - 3.0 * TIME], -1), -math.pi / 2,
           np.array([11.0, 10.0]))
    m = _metrics(_straight(5.0), a)
    assert m["collision"][0] and m["collision_step"][0] == 22
    assert bool(m["at_fault_collision"][0]) is fault


def test_ttc_fires_when_closing_fast_on_an_agent_ahead():
    """At 10 m/s behind an agent at 2 m/s, 25.5 m of bumper gap at the start: the gap
    closes at 8 m/s, so a projected overlap within 0.9 s once it is below 7.2 m (step 22),
    contact at step 31 (TTC 0 there, at fault); following at 10 m/s never fires."""
    a = _scene()
    _agent(a, 0, np.stack([30.0 + 2.0 * TIME, np.zeros(T)], -1), 0.0, np.array([30.0, 0.0]))
    m = _metrics(_straight(10.0), a)
    assert m["ttc_violation"][0] and int(np.argmax(m["step_ttc"][0])) == 22
    assert m["collision_step"][0] == 31 and m["at_fault_collision"][0]
    assert m["min_ttc_s"][0] == 0.0
    a = _scene()
    _agent(a, 0, np.stack([15.0 + 10.0 * TIME, np.zeros(T)], -1), 0.0, np.array([15.0, 0.0]))
    m = _metrics(_straight(10.0), a)
    assert not m["ttc_violation"][0] and np.isinf(m["min_ttc_s"][0]) and m["score"][0] == 1.0


def test_bad_inputs_are_refused():
    a = _scene()
    with pytest.raises(ValueError, match="rollout must be"):
        rollout_metrics(np.zeros((1, T, 3)), np.ones((1, T), bool), rollout_batch(a, slice(None)))
    with pytest.raises(ValueError, match="ttc_s"):
        ClosedLoopConfig(ttc_s=0.0)
