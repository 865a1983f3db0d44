"""models.safety on hand-built scenes: box overlap, near misses and rotation, collisions along
a plan, off-road by road edges (a box corner beyond an edge, the ego's width, an overpass
above or below the road, map coverage), off-road by lanes on a hand-made lane (distance,
road-edge crossings on both sides of the rule), collision or off-road counted once, comfort
on known constant-acceleration and constant-turn plans, on a smooth drive with 10 Hz
tracking noise and with a gap in the logged history; and the causality of the
evaluation-only arrays: never a model input, changing them changes no prediction."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from features.schema import EVAL_ALL_M, EVAL_ONLY_ARRAYS
from latent.fit import fit_codec_arrays
from latent.synthetic import smooth_trajectories
from latent.torch_codec import TorchTrajectoryCodec
from models.evaluation import (SAFETY_METRICS, bc_predict, diffusion_predict, evaluate,
                               ground_truth_predict, safety_columns)
from models.inputs import SCENE_ARRAYS, input_statistics, scene_batch
from models.networks import BCMLP, LatentDiffusion
from models.planner import Planner
from models.safety import (SafetyConfig, agents_near_path, boxes_overlap, eval_batch,
                           plan_heading, safety_metrics)

from _models import SHAPES, TINY, store_arrays

pytestmark = pytest.mark.usefixtures("one_torch_thread")
T = 80
TIME = np.arange(1, T + 1) * 0.1


def _t(*v: float) -> torch.Tensor:
    return torch.tensor(v, dtype=torch.float64)


# ---------------------------------------------------------------- boxes


@pytest.mark.parametrize("dx, hit", [(3.9, True), (4.1, False)])
def test_boxes_overlap_along_the_heading(dx, hit):
    size = _t(4.0, 2.0)
    assert bool(boxes_overlap(_t(0, 0), _t(0), size, _t(dx, 0), _t(0), size)) is hit


@pytest.mark.parametrize("dy, hit", [(1.95, True), (2.05, False)])
def test_boxes_overlap_side_by_side(dy, hit):
    size = _t(4.0, 2.0)
    assert bool(boxes_overlap(_t(0, 0), _t(0), size, _t(1.0, dy), _t(0), size)) is hit


def test_rotated_boxes_use_their_true_extent():
    size = _t(4.0, 2.0)
    # Rotated 90 deg, the other box reaches 1 m (its half width) along x, not 2 m.
    assert bool(boxes_overlap(_t(0, 0), _t(0), size, _t(2.9, 0), _t(math.pi / 2), size))
    assert not bool(boxes_overlap(_t(0, 0), _t(0), size, _t(3.1, 0), _t(math.pi / 2), size))
    # At 45 deg its extent along x is (2 + 1) cos 45 = 2.121 m.
    reach = 2.0 + 3.0 * math.cos(math.pi / 4)
    assert bool(boxes_overlap(_t(0, 0), _t(0), size, _t(reach - 0.05, 0), _t(math.pi / 4),
                              size))
    assert not bool(boxes_overlap(_t(0, 0), _t(0), size, _t(reach + 0.05, 0),
                                  _t(math.pi / 4), size))
    # A corner-to-corner near miss whose bounding discs overlap.
    assert not bool(boxes_overlap(_t(0, 0), _t(0), size, _t(4.3, 2.3), _t(0), size))


def test_plan_heading_follows_travel_and_holds_when_stopped():
    xy = np.zeros((1, 1, T, 2))
    xy[0, 0, :40, 1] = TIME[:40] * 5.0          # north at 5 m/s, then stopped
    xy[0, 0, 40:, 1] = xy[0, 0, 39, 1]
    h = plan_heading(torch.from_numpy(xy))[0, 0]
    assert torch.allclose(h, torch.full((T,), math.pi / 2, dtype=torch.float64))
    still = plan_heading(torch.zeros(1, 1, T, 2, dtype=torch.float64))
    assert bool((still == 0).all())             # never moved: the current heading


def test_plan_heading_is_not_spun_by_jitter():
    xy = _straight()                              # 1 m per step along x ...
    xy[0, 0, :, 1] = 0.3 * (-1.0) ** np.arange(T)  # ... with +-0.3 m of 10 Hz jitter
    raw = np.degrees(np.arctan2(np.diff(xy[0, 0, :, 1]), np.diff(xy[0, 0, :, 0])))
    assert np.abs(raw).max() > 30                 # step by step it swings by > 30 deg
    h = plan_heading(torch.from_numpy(xy))[0, 0]
    assert float(h.abs().max()) < math.radians(12)


# ---------------------------------------------------------------- scenes


def _scene(b: int = 1, agents: int = 2, lanes: int = 12, edges: int = 2) -> dict:
    """Store arrays of b scenes: an ego 4.5 x 2 m at rest history-wise moving +x at 10 m/s,
    a straight drivable lane along y = 0 from x = -20 to 220 m (12 pieces of 20 m), no
    agents and no edges (valid False) until a test adds them."""
    a = {"ego_history": np.zeros((b, 11, 6), np.float32),
         "ego_history_valid": np.ones((b, 11), bool),
         "agents": np.zeros((b, agents, 11), np.float32),
         "agents_valid": np.zeros((b, agents), bool),
         "eval_agents_future": np.zeros((b, agents, T, 2), np.float32),
         "eval_agents_future_heading": np.zeros((b, agents, T), np.float32),
         "eval_agents_future_valid": np.zeros((b, agents, T), bool),
         "eval_ego_size": np.tile(np.float32([4.5, 2.0]), (b, 1)),
         "eval_lanes": np.zeros((b, lanes, 10, 2), np.float32),
         "eval_lanes_valid": np.ones((b, lanes), bool),
         "eval_road_edges": np.zeros((b, edges, 10, 2), np.float32),
         "eval_road_edges_valid": np.zeros((b, edges), bool),
         "eval_road_edges_z": np.zeros((b, edges, 10), np.float32),
         "eval_road_edges_ends": np.zeros((b, edges, 2, 3), np.float32),
         "eval_road_edges_ends_valid": np.zeros((b, edges, 2), bool),
         "eval_map_radius": np.full((b, 2), EVAL_ALL_M, np.float32)}
    hist_t = np.arange(-10, 1) * 0.1
    a["ego_history"][:, :, 0] = 10.0 * hist_t
    a["ego_history"][:, :, 2] = 1.0
    a["ego_history"][:, :, 4] = 10.0
    for i in range(lanes):
        a["eval_lanes"][:, i, :, 0] = np.linspace(-20 + 20 * i, 20 * i, 10)
    # Road edges far away (the road on their left) make the map's hull cover |y| <= 30 m.
    a["eval_road_edges"][:, 0] = np.stack([np.linspace(220, -20, 10), np.full(10, 30.0)], -1)
    a["eval_road_edges"][:, 1] = np.stack([np.linspace(-20, 220, 10), np.full(10, -30.0)], -1)
    a["eval_road_edges_valid"][:] = True
    return a


def _curbs(a: dict, left: float, right: float | None = None, first: int = 2) -> None:
    """Road edges at y = left and y = -right (default: left) along the lane (slots first,
    first + 1), the road between them (on each edge's left)."""
    right = left if right is None else right
    a["eval_road_edges"][:, first] = np.stack([np.linspace(220, -20, 10), np.full(10, left)], -1)
    a["eval_road_edges"][:, first + 1] = np.stack([np.linspace(-20, 220, 10),
                                                   np.full(10, -right)], -1)


def _straight(v: float = 10.0, y: float = 0.0) -> np.ndarray:
    plan = np.zeros((1, 1, T, 2))
    plan[..., 0] = v * TIME
    plan[..., 1] = y
    return plan


def _metrics(plan: np.ndarray, arrays: dict, **kw) -> dict:
    return {k: v.numpy() for k, v in safety_metrics(plan, eval_batch(arrays, slice(None)),
                                                     **kw).items()}


def _park(a: dict, slot: int, x: float, y: float, yaw: float = 0.0,
          steps: slice = slice(None)) -> None:
    a["agents"][0, slot, :2] = (x, y)
    a["agents"][0, slot, 4:8] = (math.cos(yaw), math.sin(yaw), 4.5, 2.0)
    a["agents_valid"][0, slot] = True
    a["eval_agents_future"][0, slot, steps] = (x, y)
    a["eval_agents_future_heading"][0, slot, steps] = yaw
    a["eval_agents_future_valid"][0, slot, steps] = True


def test_a_plan_through_a_parked_car_collides_at_the_first_contact():
    a = _scene()
    _park(a, 0, 30.0, 0.0)
    m = _metrics(_straight(), a)
    # Contact once the ego's centre passes 30 - 4.5 = 25.5 m: step 25 (x = 26 m).
    assert m["collision"][0, 0] and m["collision_step"][0, 0] == 25


def test_near_misses_and_invalid_agents_do_not_collide():
    a = _scene()
    _park(a, 0, 30.0, 2.05)                      # 5 cm of lateral clearance
    _park(a, 1, 60.0, 0.0, steps=slice(0, 10))   # on the path, but logged only until 1 s
    m = _metrics(_straight(), a)
    assert not m["collision"][0, 0] and m["collision_step"][0, 0] == -1
    a["eval_agents_future"][0, 0, :, 1] = 1.95   # 5 cm of overlap
    assert _metrics(_straight(), a)["collision"][0, 0]


def test_a_crossing_agent_collides_only_when_it_is_there():
    a = _scene()
    # A pedestrian-sized box crossing x = 40 m at 1.5 m/s, at y = 0 at step 30 (3.1 s).
    a["agents"][0, 0, 4:8] = (0.0, 1.0, 0.8, 0.8)
    a["agents_valid"][0, 0] = True
    ty = 1.5 * (TIME - TIME[30])
    a["eval_agents_future"][0, 0] = np.stack([np.full(T, 40.0), ty], -1)
    a["eval_agents_future_heading"][0, 0] = math.pi / 2
    a["eval_agents_future_valid"][0, 0] = True
    assert not _metrics(_straight(8.0), a)["collision"][0, 0]     # passes it after 4.6 s
    hit = _metrics(_straight(40.0 / TIME[30]), a)                 # there at step 30
    # First contact 2.65 m before the crossing line, with the box's half widths: step 28.
    assert hit["collision"][0, 0] and hit["collision_step"][0, 0] == 28


# ---------------------------------------------------------------- off-road


@pytest.mark.parametrize("y, off", [(1.80, False), (1.90, True), (-1.90, True)])
def test_off_road_by_lanes_beyond_half_a_lane_width(y, off):
    plan = _straight(y=0.0)
    plan[0, 0, 40:, 1] = y                        # a sideways step after 4 s
    m = _metrics(plan, _scene())
    assert bool(m["offroad_lane"][0, 0]) is off and not m["offroad"][0, 0]


def test_the_half_width_is_a_setting():
    plan = _straight(y=1.9)
    assert _metrics(plan, _scene())["offroad_lane"][0, 0]
    assert not _metrics(plan, _scene(), config=SafetyConfig(lane_half_width_m=2.0))[
        "offroad_lane"][0, 0]


def test_crossing_a_road_edge_is_off_road_even_near_a_lane():
    a = _scene(lanes=18, edges=3)
    for j in range(6):                            # a second lane at y = 3 m from x = 100 m
        a["eval_lanes"][0, 12 + j] = np.stack([np.linspace(100 + 20 * j, 120 + 20 * j, 10),
                                               np.full(10, 3.0)], -1)
    a["eval_road_edges"][0, 2] = np.stack([np.linspace(90, 130, 10), np.full(10, 1.5)], -1)
    plan = _straight(v=20.0)
    for i in range(T):                            # drift to y = 3 m around x = 110 m
        plan[0, 0, i, 1] = np.clip((plan[0, 0, i, 0] - 105) / 10, 0, 1) * 3.0
    m = _metrics(plan, a)
    assert m["offroad_lane"][0, 0]                     # every point within 1.5 m of a lane
    a["eval_road_edges_valid"][0, 2] = False
    assert not _metrics(plan, a)["offroad_lane"][0, 0]
    # A plan on a centreline that crosses an edge (a lane cutting a curb corner) is on road.
    a["eval_road_edges_valid"][0, 2] = True
    a["eval_road_edges"][0, 2] = np.stack([np.full(10, 50.0), np.linspace(-1, 1, 10)], -1)
    assert not _metrics(_straight(), a)["offroad_lane"][0, 0]


def _edge_across(a: dict, x: float, y0: float = -1.0, y1: float = 1.0) -> None:
    """A road edge across the lane at x, from y0 to y1 (slot 2 of a 3-edge scene)."""
    a["eval_road_edges"][0, 2] = np.stack([np.full(10, x), np.linspace(y0, y1, 10)], -1)


@pytest.mark.parametrize("before, after, off", [
    (0.2, 0.2, False),     # both ends on the centreline: a lane cutting a curb corner
    (0.0, 0.9, True),      # from the lane to 0.9 m off it: a departure across the edge
    (0.9, 0.0, True),      # from 0.9 m off onto the lane, across the edge
    (0.9, 0.9, True),      # both ends off the centreline
])
def test_an_edge_crossing_counts_unless_both_step_ends_are_on_a_centreline(before, after, off):
    """The step from x = 50 to 51 m crosses an edge at x = 50.5 m; every position is within
    the 1.85 m half width, so only the crossing can make the plan off-road."""
    a = _scene(edges=3)
    _edge_across(a, 50.5)
    plan = _straight()
    plan[0, 0, :50, 1] = before                    # x = 1 .. 50 m
    plan[0, 0, 50:, 1] = after                     # x = 51 .. 80 m
    assert bool(_metrics(plan, a)["offroad_lane"][0, 0]) is off
    a["eval_road_edges_valid"][0, 2] = False       # no edge: on the road
    assert not _metrics(plan, a)["offroad_lane"][0, 0]


def test_the_first_step_measures_the_current_position():
    """The ego 1 m beside its lane's centreline (y = -1 m), its first step crosses an edge at
    x = 0.5 m and ends 0.2 m from the centreline: one end off it, so off-road (the current
    position used to be taken as on a centreline, excusing this step)."""
    a = _scene(edges=3)
    a["eval_lanes"][..., 1] = -1.0
    _edge_across(a, 0.5, -1.5, 0.5)
    plan = _straight(y=-0.8)
    assert _metrics(plan, a)["offroad_lane"][0, 0]
    a["eval_road_edges_valid"][0, 2] = False
    assert not _metrics(plan, a)["offroad_lane"][0, 0]


def test_collision_or_offroad_counts_a_plan_doing_both_once():
    """On a 7 m road: through a parked car then 3.5 m sideways, a box corner beyond the edge
    (both); 3.5 m to the other side (off-road only); stopping short of the car (neither)."""
    a = _scene(edges=4)
    _curbs(a, 3.5)
    _park(a, 0, 30.0, 0.0)
    both = _straight()
    both[0, 0, 40:, 1] = 3.0                       # past the car (hit at step 25), off-road
    beside = _straight(y=-3.0)
    short = _straight()
    short[0, 0, 15:, 0] = short[0, 0, 14, 0]       # stops at x = 15 m
    plans = np.concatenate([both, beside, short], axis=1)       # (1, 3, 80, 2)
    m = _metrics(plans, a)
    assert m["collision"][0].tolist() == [True, False, False]
    assert m["offroad"][0].tolist() == [True, True, False]
    assert m["collision_or_offroad"][0].tolist() == [True, True, False]
    a["future"], a["future_valid"] = both[:, 0].astype(np.float32), np.ones((1, T), bool)
    for best, flag in ((0, 1.0), (2, 0.0)):
        cols = safety_columns(plans, a, slice(None), [3], {3: np.array([best])})[3]
        assert cols["collision_or_offroad_rate"][0] == pytest.approx(2 / 3)   # not 3 / 3
        assert cols["collision_rate"][0] + cols["offroad_rate"][0] == pytest.approx(1.0)
        assert cols["collision_or_offroad_best"][0] == flag
        assert cols["offroad_lane_rate"][0] == pytest.approx(2 / 3)          # 3 m off the lane
    assert {"collision_or_offroad_rate", "collision_or_offroad_best", "offroad_lane_rate",
            "offroad_lane_best"} <= set(SAFETY_METRICS)


@pytest.mark.parametrize("left, right, width, off", [
    (1.10, 3.0, 2.0, False),   # the left corners 0.10 m inside the edge
    (0.90, 3.0, 2.0, True),    # ... 0.10 m beyond it: the centre is still 0.9 m inside
    (1.10, 3.0, 2.4, True),    # a wider ego reaches beyond it from the same place
    (3.00, 0.90, 2.0, True),   # the other side
])
def test_off_road_is_a_box_corner_beyond_a_road_edge(left, right, width, off):
    """The plan on the centreline (the lane rule never objects), road edges beside it."""
    a = _scene(edges=4)
    _curbs(a, left, right)
    a["eval_ego_size"][:, 1] = width
    m = _metrics(_straight(), a)
    assert bool(m["offroad"][0, 0]) is off and m["offroad_unknown"][0, 0] == 0
    assert not m["offroad_lane"][0, 0]


@pytest.mark.parametrize("dz, max_dz, off", [(0.0, 3.0, True), (2.5, 3.0, True),
                                             (6.0, 3.0, False), (-5.5, 3.0, False),
                                             (6.0, 10.0, True)])
def test_an_overpass_is_not_the_egos_road_edge(dz, max_dz, off):
    """A road edge across the road at x = 50 m, the road before it (a dead end): the plan
    through it is off the road unless that edge lies on another level (an overpass 6 m
    above, a road 5.5 m below), i.e. farther than edge_max_dz_m from the ego's height."""
    a = _scene(edges=3)
    a["eval_road_edges"][0, 2] = np.stack([np.full(10, 50.0), np.linspace(-25, 25, 10)], -1)
    a["eval_road_edges_z"][0, 2] = dz
    m = _metrics(_straight(), a, config=SafetyConfig(edge_max_dz_m=max_dz))
    assert bool(m["offroad"][0, 0]) is off
    assert not m["offroad_lane"][0, 0]             # the lane rule never looks at heights?


def test_plans_past_the_mapped_area_are_unknown_not_off_road():
    plan = _straight(v=40.0)                      # to 320 m: the map ends at 220 m
    m = _metrics(plan, _scene())
    assert not m["offroad"][0, 0]
    assert m["offroad_unknown"][0, 0] == pytest.approx(np.mean(40.0 * TIME > 220.0))
    a = _scene()
    a["eval_map_radius"][0, 1] = 131.0            # only edges nearer than this were stored
    m = _metrics(_straight(), a)
    # a front corner (x + 2.25, +-1) and its nearest edge 29 m away must both be inside it
    reach = np.hypot(10.0 * TIME + 2.25, 1.0) + 29.0
    assert m["offroad_unknown"][0, 0] == pytest.approx(np.mean(reach >= 131.0))


# ---------------------------------------------------------------- comfort


def _accelerating(acc: float, v0: float = 10.0) -> tuple[np.ndarray, dict]:
    a = _scene()
    th = np.arange(-10, 1) * 0.1
    a["ego_history"][0, :, 0] = v0 * th + 0.5 * acc * th ** 2
    a["ego_history"][0, :, 4] = v0 + acc * th
    plan = np.zeros((1, 1, T, 2))
    plan[0, 0, :, 0] = v0 * TIME + 0.5 * acc * TIME ** 2
    return plan, a


def test_comfort_of_a_constant_acceleration_plan():
    plan, a = _accelerating(2.0)
    m = _metrics(plan, a)
    assert m["max_lon_accel"][0, 0] == pytest.approx(2.0, abs=1e-5)
    assert m["max_decel"][0, 0] == pytest.approx(-2.0, abs=1e-5)
    assert m["max_lat_accel"][0, 0] == pytest.approx(0.0, abs=1e-5)
    assert m["max_lon_jerk"][0, 0] == pytest.approx(0.0, abs=1e-4)
    assert m["max_jerk"][0, 0] == pytest.approx(0.0, abs=1e-4)
    assert not m["uncomfortable"][0, 0]
    plan, a = _accelerating(3.0)
    assert _metrics(plan, a)["uncomfortable"][0, 0]                 # > 2.40 m/s^2
    plan, a = _accelerating(-3.0, v0=30.0)
    m = _metrics(plan, a)
    assert m["max_decel"][0, 0] == pytest.approx(3.0, abs=1e-5) and not m["uncomfortable"][0, 0]
    plan, a = _accelerating(-5.0, v0=20.0)                           # stops at 4 s
    plan[0, 0, 40:, 0] = plan[0, 0, 39, 0]
    assert _metrics(plan, a)["uncomfortable"][0, 0]


@pytest.mark.parametrize("radius, bad", [(25.0, False), (19.0, True)])
def test_lateral_acceleration_on_a_constant_turn(radius, bad):
    v = 10.0
    a = _scene()
    th = np.arange(-10, 1) * 0.1                  # history on the same circle
    ang = lambda t: v * t / radius  # noqa: E731
    a["ego_history"][0, :, 0] = radius * np.sin(ang(th))
    a["ego_history"][0, :, 1] = radius * (1 - np.cos(ang(th)))
    plan = np.zeros((1, 1, T, 2))
    plan[0, 0, :, 0] = radius * np.sin(ang(TIME))
    plan[0, 0, :, 1] = radius * (1 - np.cos(ang(TIME)))
    m = _metrics(plan, a)
    assert m["max_lat_accel"][0, 0] == pytest.approx(v * v / radius, rel=0.02)
    assert abs(m["max_lon_accel"][0, 0]) < 0.1
    assert bool(m["uncomfortable"][0, 0]) is bad   # limit 4.89 m/s^2


def _ar1(rng: np.random.Generator, n: int, steps: int, phi: float = 0.4) -> np.ndarray:
    """(n, steps) stationary AR(1) noise of unit variance."""
    w = rng.standard_normal((n, steps))
    e = np.zeros((n, steps))
    e[:, 0] = w[:, 0]
    for t in range(1, steps):
        e[:, t] = phi * e[:, t - 1] + math.sqrt(1 - phi * phi) * w[:, t]
    return e


def test_tracking_noise_is_not_discomfort():
    """A smooth 10 m/s drive as a real track gives it: 20 tracks with the calibrated 10 Hz
    tracking noise of moving WOMD vehicles (womd_curation.synthetic.noise: AR(1), phi 0.4,
    13.5 mm along / 3.4 mm across at the median track) at twice the median level (beyond
    the real p90), history included. None is uncomfortable (the previous 9-step cubic
    derivatives put jerks of 10-20 m/s^3 on them)."""
    rng = np.random.default_rng(0)
    n, steps = 20, 11 + T
    t = np.arange(-10, T + 1) * 0.1
    x = 10.0 * t + 2 * 0.0135 * _ar1(rng, n, steps)
    y = 2 * 0.0034 * _ar1(rng, n, steps)
    a = _scene(b=n)
    a["ego_history"][:, :, 0], a["ego_history"][:, :, 1] = x[:, :11], y[:, :11]
    plans = np.stack([x[:, 11:], y[:, 11:]], -1)[:, None]
    m = _metrics(plans, a)
    assert not m["uncomfortable"].any()
    assert float(m["max_jerk"].max()) < 0.25 * 8.37 and float(m["max_lon_jerk"].max()) < 4.13 / 2


def test_a_gap_in_the_logged_history_is_not_a_jerk():
    """Accelerating at 2 m/s^2 with history steps 6-8 not logged (zeros in the store): the
    gap is interpolated and the windows reading it do not count, so the jerks stay 0 (filled
    from the current velocity it read as a jump of 0.04-0.16 m: a jerk of 4.95 m/s^3)."""
    plan, a = _accelerating(2.0)
    a["ego_history_valid"][0, 6:9] = False
    a["ego_history"][0, 6:9] = 0.0
    m = _metrics(plan, a)
    assert m["max_jerk"][0, 0] == pytest.approx(0.0, abs=1e-4)
    assert m["max_lon_jerk"][0, 0] == pytest.approx(0.0, abs=1e-4)
    assert m["max_lon_accel"][0, 0] == pytest.approx(2.0, abs=1e-5)
    assert not m["uncomfortable"][0, 0]


def test_a_sudden_change_of_acceleration_is_a_jerk():
    """From +2 to -3.5 m/s^2 within 0.3 s at 3 s: every acceleration is within its limits,
    the longitudinal jerk (4.65 m/s^3 through the 1.4 s filter) is not."""
    dt = 0.01
    tt = np.arange(-1.0, 8.0 + 1e-9, dt)
    acc = np.where(tt < 3.0, 2.0, 2.0 - 5.5 * np.clip((tt - 3.0) / 0.3, 0.0, 1.0))
    v = 15.0 + np.cumsum(acc) * dt
    x = np.cumsum(v) * dt
    now = int(np.argmin(np.abs(tt)))
    x, v = x - x[now], v - v[now] + 15.0
    t = np.arange(-10, T + 1) * 0.1
    a = _scene()
    a["ego_history"][0, :, 0], a["ego_history"][0, :, 4] = np.interp(t[:11], tt, x), 15.0
    plan = np.zeros((1, 1, T, 2))
    plan[0, 0, :, 0] = np.interp(t[11:], tt, x)
    m = _metrics(plan, a)
    assert m["max_lon_accel"][0, 0] < 2.4 and m["max_decel"][0, 0] < 4.05
    assert m["max_lon_jerk"][0, 0] == pytest.approx(4.65, abs=0.05)
    assert m["uncomfortable"][0, 0]


def test_a_plan_that_ignores_the_current_speed_is_uncomfortable():
    a = _scene()                                  # moving at 10 m/s ...
    assert _metrics(np.zeros((1, 1, T, 2)), a)["uncomfortable"][0, 0]   # ... plan at rest


def test_plan_valid_restricts_the_steps_that_count():
    a = _scene()
    _park(a, 0, 60.0, 0.0)
    plan = _straight()
    valid = np.zeros((1, 1, T), bool)
    valid[..., :40] = True                         # the collision (step 54) is not counted
    m = _metrics(plan, a, plan_valid=torch.from_numpy(valid))
    assert not m["collision"][0, 0] and m["collision"].dtype == bool
    assert _metrics(plan, a)["collision"][0, 0]


def test_agents_near_the_logged_path():
    a = _scene()
    _park(a, 0, 50.0, 9.0)
    gt = torch.from_numpy(_straight()[:, 0])
    near = agents_near_path(gt, torch.ones(1, T, dtype=torch.bool), eval_batch(a, slice(None)))
    assert bool(near["near_path"][0]) and float(near["min_gap_m"][0]) == pytest.approx(9.0)
    a["eval_agents_future"][0, 0, :, 1] = 11.0
    near = agents_near_path(gt, torch.ones(1, T, dtype=torch.bool), eval_batch(a, slice(None)))
    assert not bool(near["near_path"][0])


# ---------------------------------------------------------------- causality


def test_eval_only_arrays_are_never_model_inputs():
    assert set(EVAL_ONLY_ARRAYS).isdisjoint(SCENE_ARRAYS)
    assert all(n.startswith("eval_") for n in EVAL_ONLY_ARRAYS)
    arrays = _with_eval(store_arrays(3, seed=1), seed=0)
    batch = scene_batch(arrays, slice(None), "route")
    assert not any(k.startswith("eval_") for k in batch)


def _with_eval(arrays: dict, seed: int) -> dict:
    n, a = arrays["agents"].shape[:2]
    out = dict(arrays)
    fixed = np.random.default_rng(99)             # the ego's future: the same for every seed
    out["future"] = np.cumsum(fixed.normal(1.0, 0.2, (n, T, 2)), axis=1).astype(np.float32)
    r = np.random.default_rng(seed)
    out["future_valid"] = np.ones((n, T), bool)
    out["future_heading"] = np.zeros((n, T), np.float32)
    out |= {"eval_agents_future": r.normal(0, 20, (n, a, T, 2)).astype(np.float32),
            "eval_agents_future_heading": r.normal(0, 1, (n, a, T)).astype(np.float32),
            "eval_agents_future_valid": r.random((n, a, T)) < 0.7,
            "eval_ego_size": np.tile(np.float32([4.5, 2.0]), (n, 1)),
            "eval_lanes": r.normal(0, 30, (n, 8, 10, 2)).astype(np.float32),
            "eval_lanes_valid": r.random((n, 8)) < 0.8,
            "eval_road_edges": r.normal(0, 30, (n, 4, 10, 2)).astype(np.float32),
            "eval_road_edges_valid": r.random((n, 4)) < 0.8,
            "eval_road_edges_z": r.normal(0, 2, (n, 4, 10)).astype(np.float32),
            "eval_road_edges_ends": r.normal(0, 30, (n, 4, 2, 3)).astype(np.float32),
            "eval_road_edges_ends_valid": r.random((n, 4, 2)) < 0.5,
            "eval_map_radius": np.full((n, 2), EVAL_ALL_M, np.float32)}
    return out


def test_changing_the_eval_only_arrays_changes_no_prediction():
    base = store_arrays(4, seed=3)
    torch.manual_seed(0)
    stats = input_statistics(base, "route")
    diffusion = LatentDiffusion(TINY, SHAPES, stats).eval()
    bc = BCMLP(TINY, SHAPES, stats).eval()
    codec = TorchTrajectoryCodec.from_codec(
        fit_codec_arrays(smooth_trajectories(500, seed=1, noise_m=0.02)), dtype=torch.float64)
    predictors = {"diffusion": diffusion_predict(Planner(diffusion, codec), 4, 5, seed=0),
                  "bc": bc_predict(bc), "truth": ground_truth_predict}
    one, two = _with_eval(base, seed=0), _with_eval(base, seed=1)
    for name, predict in predictors.items():
        keep = range(4)
        m1, _, p1 = evaluate(predict, one, "route", 0, [4], 2, keep=keep, truth=name == "truth")
        m2, _, p2 = evaluate(predict, two, "route", 0, [4], 2, keep=keep, truth=name == "truth")
        for i in keep:                            # the same plans, bit for bit
            np.testing.assert_array_equal(p1[i], p2[i])
        np.testing.assert_array_equal(m1[4]["min_ade"], m2[4]["min_ade"])
        # ... scored against other ground truth: the safety columns see the change.
        assert set(SAFETY_METRICS) <= set(m1[4])
        assert any(not np.array_equal(m1[4][c], m2[4][c], equal_nan=True)
                   for c in ("collision_rate", "offroad_rate", "agent_near_path",
                             "offroad_unknown"))
