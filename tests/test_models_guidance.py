"""Cost guidance (models/guidance.py, Planner.sample(guidance=...)): each cost's value and
gradient on hand-made scenes (a plan through a parked car, a plan off the lane, a plan off its
route, a plan accelerating too hard), that the route cost takes its goal steps from the
store's features config (and a model without a goal gets none), that guidance lowers a known
cost on a toy model, that weight 0 gives exactly the unguided samples, that guided sampling is
seeded, and that guided plans never read the ground-truth future nor the evaluation-only
arrays.

CPU only, tiny models, float64 where values are compared."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from latent.fit import fit_codec_arrays
from latent.synthetic import smooth_trajectories
from latent.torch_codec import TorchTrajectoryCodec
from features.config import FeatureConfig
from features.schema import EGO_CHANNELS, sample_arrays
from models.evaluation import diffusion_predict
from models.guidance import (DT, CollisionCost, ComfortCost, EdgeOffroadCost, GuidanceConfig,
                             GuidanceSchedule, OffroadCost, RouteCost, goal_steps, kinematics,
                             total_cost)
from models.geometry import box_signed_distance, step_direction
from models.guidance_offroad import chained_ends
from models.inputs import input_statistics, scene_batch
from models.networks import LatentDiffusion
from models.planner import Planner

from _egos import kept_egos, real_paths, stack
from _models import A, K, SHAPES, TINY, store_arrays

pytestmark = pytest.mark.usefixtures("one_torch_thread")
F64 = torch.float64
T = torch.arange(1, 81, dtype=F64) * DT


def _scene(agents=(), lanes=(), goal=None, v0=(10.0, 0.0), edges=()) -> dict[str, torch.Tensor]:
    """One scene: agents as (x, y, vx, vy, yaw, length, width); lanes as ((x0, y0), (x1, y1),
    lane type) straight polylines of 10 points, then road edges as (points (10, 2)) (and one
    empty slot: the store kept every polyline); goal (G, 2); the ego moving at v0 (ego
    frame)."""
    a = torch.zeros(1, max(1, len(agents)), 11, dtype=F64)
    for i, (x, y, vx, vy, yaw, length, width) in enumerate(agents):
        a[0, i, :8] = torch.tensor([x, y, vx, vy, np.cos(yaw), np.sin(yaw), length, width])
    m = torch.zeros(1, len(lanes) + len(edges) + 1, 10, 17, dtype=F64)
    for i, (p0, p1, lane_type) in enumerate(lanes):
        s = torch.linspace(0, 1, 10, dtype=F64)[:, None]
        m[0, i, :, :2] = torch.tensor(p0, dtype=F64) + s * (torch.tensor(p1, dtype=F64)
                                                             - torch.tensor(p0, dtype=F64))
        m[0, i, :, 4] = 1.0
        m[0, i, :, 11] = lane_type
    for j, pts in enumerate(edges):
        m[0, len(lanes) + j, :, :2] = torch.as_tensor(np.asarray(pts), dtype=F64)
        m[0, len(lanes) + j, :, 6] = 1.0                         # is_road_edge
        m[0, len(lanes) + j, :, 11] = 1                          # ROAD_EDGE_BOUNDARY
    hist = torch.zeros(1, 11, 6, dtype=F64)
    steps = torch.arange(-10, 1, dtype=F64) * DT
    hist[0, :, 0] = steps * v0[0]
    hist[0, :, 1] = steps * v0[1]
    hist[0, :, 4:6] = torch.tensor(v0, dtype=F64)
    g = torch.zeros(1, 5, 2, dtype=F64) if goal is None else torch.as_tensor(goal, dtype=F64)[None]
    return {"agents": a, "agents_valid": torch.tensor([[True] * len(agents) or [False]]),
            "map": m, "map_valid": torch.tensor([[True] * (len(lanes) + len(edges)) + [False]]),
            "goal": g, "goal_valid": torch.ones(g.shape[:2], dtype=torch.bool),
            "ego_history": hist, "ego_history_valid": torch.ones(1, 11, dtype=torch.bool)}


def _static(x: float, y: float = 0.0) -> torch.Tensor:
    return torch.tensor([x, y], dtype=F64).expand(1, 1, 80, 2).clone()


def _straight(speed: float, y: float = 0.0) -> torch.Tensor:
    return torch.stack([speed * T, torch.full_like(T, y)], -1)[None, None].clone()


def _grad(cost, plan: torch.Tensor) -> torch.Tensor:
    plan = plan.clone().requires_grad_(True)
    cost(plan).sum().backward()
    return plan.grad


PARKED = (20.0, 0.0, 0.0, 0.0, 0.0, 4.5, 1.8)      # a parked car 20 m ahead, on the ego's path


def test_collision_value_and_gradient_in_front_of_a_parked_car():
    """Stopped 1 m short of a parked car's rear (front disc centre to box face): each of
    the 80 steps penetrates r + margin - 1 m."""
    cost = CollisionCost(_scene([PARKED]), 4.8, 2.0, margin_m=0.3, stride=1)
    r = (0.8 ** 2 + 1.0 ** 2) ** 0.5
    x = 20 - 2.25 - 1.6 - 1.0
    pen = r + 0.3 - 1.0
    assert float(cost(_static(x))) == pytest.approx(80 * pen ** 2 * DT, rel=1e-9)
    g = _grad(cost, _static(x))
    torch.testing.assert_close(g[..., 0], torch.full((1, 1, 80), 2 * pen * DT, dtype=F64))
    torch.testing.assert_close(g[..., 1], torch.zeros(1, 1, 80, dtype=F64))
    assert float(cost(_static(x - 1.0))) == 0.0                 # 2 m short: clear
    # every 4th step (the default), each weighs 0.4 s: the same total, the gradient on them
    every4 = CollisionCost(_scene([PARKED]), 4.8, 2.0, margin_m=0.3)
    assert float(every4(_static(x))) == pytest.approx(80 * pen ** 2 * DT, rel=1e-9)
    g4 = _grad(every4, _static(x))[0, 0, :, 0]
    torch.testing.assert_close(g4[3::4], torch.full((20,), 2 * pen * 4 * DT, dtype=F64))
    g4[3::4] = 0
    assert float(g4.abs().max()) < 1e-12


def test_collision_through_a_parked_car_and_around_it():
    cost = CollisionCost(_scene([PARKED]), stride=1)
    through = _straight(5.0)                                   # reaches 20 m at 4 s
    around = _straight(5.0, y=4.0)                             # 4 m to the side
    assert float(cost(through)) > 1.0
    assert float(cost(around)) == 0.0
    g = _grad(cost, through)
    hit = (torch.arange(80) >= 25) & (torch.arange(80) <= 55)    # ~2.9 .. 5.1 s
    assert (g[0, 0, ~hit] == 0).all() and g[0, 0, hit].abs().sum() > 0
    torch.autograd.gradcheck(lambda p: cost(p), (through + 0.013).requires_grad_(True))


def test_collision_moves_agents_at_constant_velocity():
    """An agent 30 m behind a stopped ego at 5 m/s reaches it after ~6 s: cost only then."""
    ego = _static(30.0)
    moving = CollisionCost(_scene([(0.0, 0.0, 5.0, 0.0, 0.0, 4.5, 1.8)]), stride=1)
    assert float(CollisionCost(_scene([(0.0, 0.0, 0.0, 0.0, 0.0, 4.5, 1.8)]))(ego)) == 0.0
    g = _grad(moving, ego)
    touched = g[0, 0].abs().sum(-1) > 0
    steps = torch.nonzero(touched).flatten()
    assert float(moving(ego)) > 0 and 40 <= int(steps.min()) and int(steps.max()) <= 79


def test_collision_screen_equals_every_disc_against_every_agent():
    """The bounding-circle screen skips only pairs that cannot touch: with every agent kept
    (max_agents = A), the cost and its gradient equal the sum over all steps, agents and
    discs of relu(r + margin - signed distance)^2 dt."""
    rng = np.random.default_rng(3)
    agents = [(float(rng.uniform(0, 60)), float(rng.uniform(-6, 6)), float(rng.uniform(-5, 5)),
               0.0, float(rng.uniform(-1, 1)), 4.5, 1.8) for _ in range(6)]
    scene = _scene(agents)
    cost = CollisionCost(scene, 4.8, 2.0, margin_m=0.3, max_agents=6, stride=1)
    plans = torch.stack([_straight(v, y)[0, 0] for v, y in
                         [(4.0, 0.0), (6.0, 1.0), (8.0, -2.0), (2.0, 3.0)]])[None]
    plans = (plans + torch.as_tensor(rng.normal(0, 0.3, plans.shape))).requires_grad_(True)

    def brute(p: torch.Tensor) -> torch.Tensor:
        direction = step_direction(p)
        a = scene["agents"][0]
        pos = a[:, None, :2] + a[:, None, 2:4] * T[:, None]            # (A, 80, 2)
        discs = p[..., None, :] + cost.offsets[:, None] * direction[..., None, :]
        sd = box_signed_distance(discs[..., None, :, :], pos.transpose(0, 1)[:, :, None],
                                 a[:, None, 4:6], a[:, None, 6:8] / 2)  # (1, K, 80, A, D)
        return (cost.radius + 0.3 - sd).clamp(min=0).square().sum(dim=(-1, -2, -3)) * DT

    value = cost(plans)
    assert float(value.detach().sum()) > 0 and int((value > 0).sum()) >= 2
    torch.testing.assert_close(value, brute(plans), rtol=1e-12, atol=0)
    torch.testing.assert_close(torch.autograd.grad(value.sum(), plans)[0],
                               torch.autograd.grad(brute(plans).sum(), plans)[0],
                               rtol=1e-12, atol=1e-15)


def test_offroad_value_and_gradient_off_the_lane():
    """A lane along y = 0 and a bike lane along y = 3: a plan at y = 3 is 1.25 m beyond half
    a lane width (1.75 m); at y = 1 it is on the road."""
    scene = _scene(lanes=[((-10.0, 0.0), (100.0, 0.0), 2), ((-10.0, 3.0), (100.0, 3.0), 3)])
    cost = OffroadCost(scene, half_lane_width_m=1.75, stride=1)
    off = _straight(8.0, y=3.0)
    assert float(cost(off)) == pytest.approx(80 * 1.25 ** 2 * DT, rel=1e-9)
    torch.testing.assert_close(_grad(cost, off)[..., 1],
                               torch.full((1, 1, 80), 2 * 1.25 * DT, dtype=F64))
    assert float(cost(_straight(8.0, y=1.0))) == 0.0
    # every 8th waypoint (the default), each weighs 0.8 s
    assert float(OffroadCost(scene)(off)) == pytest.approx(80 * 1.25 ** 2 * DT, rel=1e-9)
    # beyond the mapped area (past the lanes' end at x = 100 m) nothing is judged
    assert float(cost(off + torch.tensor([120.0, 0.0], dtype=F64))) == 0.0
    torch.autograd.gradcheck(lambda p: cost(p), (off + 0.01).requires_grad_(True))
    # no drivable lane in the scene: no opinion
    assert float(OffroadCost(_scene(lanes=[((-10.0, 3.0), (100.0, 3.0), 3)]))(off)) == 0.0


def _edge(x0: float, x1: float, y: float) -> np.ndarray:
    """A straight road edge of 10 points from (x0, y) to (x1, y)."""
    return np.stack([np.linspace(x0, x1, 10), np.full(10, y)], -1)


ROAD = [_edge(120.0, -10.0, 3.5), _edge(-10.0, 120.0, -3.5)]   # a 7 m road, on each's left


def test_edge_offroad_value_and_gradient_beyond_a_road_edge():
    """The 4.8 x 2 m box 2.8 m left of the centre of a 7 m road: its left corners 0.3 m
    beyond the edge, (0.3 + 0.3 margin)^2 each at each 8th step; on the centre, 0."""
    scene = _scene(edges=ROAD)
    cost = EdgeOffroadCost(scene, 4.8, 2.0, margin_m=0.3)
    assert float(cost(_straight(8.0))) == 0.0
    off = _straight(8.0, y=2.8)
    assert float(cost(off)) == pytest.approx(10 * 2 * 0.6 ** 2 * 8 * DT, rel=1e-9)
    g = _grad(cost, off)
    assert (g[0, 0, 7::8, 1] > 0).all() and float(g[0, 0, :, 0].abs().max()) < 1e-9
    torch.testing.assert_close(g[0, 0, 7::8, 1], torch.full((10,), 2 * 2 * 0.6 * 8 * DT,
                                                            dtype=F64))
    torch.autograd.gradcheck(lambda p: cost(p), (off + 0.013).requires_grad_(True))
    # beyond the mapped area (past the edges' end at x = 120 m) nothing is judged
    assert float(cost(off + torch.tensor([130.0, 0.0], dtype=F64))) == 0.0


def test_edge_offroad_without_edges_is_the_lane_rule_and_pieces_are_chained():
    """A lanes-only map (the paper's features config) takes the lane cost; road-edge pieces
    that share an end point are chained (each knows the other's neighbouring point)."""
    lanes = [((-10.0, 0.0), (100.0, 0.0), 2), ((-10.0, 3.0), (100.0, 3.0), 3)]
    off = _straight(8.0, y=3.0)
    lanes_only = _scene(lanes=lanes)
    lane_cost = float(OffroadCost(lanes_only, 1.75)(off))
    assert lane_cost > 0
    assert float(EdgeOffroadCost(lanes_only, half_lane_width_m=1.75)(off)) == lane_cost
    pieces = _scene(edges=[_edge(-10.0, 40.0, -3.5), _edge(40.0, 120.0, -3.5)])
    lines = pieces["map"][..., :2]
    valid = pieces["map_valid"]
    (before, bv), (after, av) = chained_ends(lines, valid)
    assert bv[0].tolist() == [False, True, False] and av[0].tolist() == [True, False, False]
    torch.testing.assert_close(after[0, 0], lines[0, 1, 1])
    torch.testing.assert_close(before[0, 1], lines[0, 0, -2])


def test_a_batch_mixing_maps_with_and_without_edges_costs_each_scene_as_alone():
    """Each scene takes its own rule (edges where its map has them, lanes otherwise), and
    its cost and gradient do not depend on the other scenes of the batch."""
    lanes = [((-10.0, 0.0), (100.0, 0.0), 2), ((-10.0, 3.0), (100.0, 3.0), 3)]  # 3: bike
    alone = [_scene(edges=ROAD), _scene(lanes=lanes), _scene(edges=ROAD[:1])]
    width = max(s["map"].shape[1] for s in alone)
    batch = {key: torch.cat([_pad_map(s, width)[key] for s in alone]) for key in alone[0]}
    plans = torch.stack([_straight(8.0, y)[0, 0] for y in (2.8, 3.0, 4.0)])[:, None]
    plans = plans.expand(-1, 2, -1, -1).clone().requires_grad_(True)
    mixed = EdgeOffroadCost(batch)(plans)
    (grad,) = torch.autograd.grad(mixed.sum(), plans)
    for i, scene in enumerate(alone):
        own = plans[i:i + 1].detach().requires_grad_(True)
        value = EdgeOffroadCost(scene)(own)
        assert float(value.detach().min()) > 0
        torch.testing.assert_close(mixed[i:i + 1], value, rtol=0, atol=0)
        torch.testing.assert_close(grad[i:i + 1], torch.autograd.grad(value.sum(), own)[0],
                                   rtol=0, atol=0)


def _pad_map(scene: dict[str, torch.Tensor], width: int) -> dict[str, torch.Tensor]:
    """The scene with its map padded by invalid polylines to `width` of them."""
    extra = width - scene["map"].shape[1]
    m = torch.cat([scene["map"], scene["map"].new_zeros(1, extra, *scene["map"].shape[2:])], 1)
    v = torch.cat([scene["map_valid"], scene["map_valid"].new_zeros(1, extra)], 1)
    return {**scene, "map": m, "map_valid": v}


def test_route_value_and_gradient():
    goal = torch.stack([8.0 * T[[9, 19, 29, 39, 49]], torch.zeros(5, dtype=F64)], -1)
    cost = RouteCost(_scene(goal=goal), goal_steps("route", FeatureConfig()), tolerance_m=0.5)
    assert float(cost(_straight(8.0))) == 0.0
    off = _straight(8.0, y=1.5)
    assert float(cost(off)) == pytest.approx(5 * 1.0 ** 2, rel=1e-9)
    g = _grad(cost, off)[0, 0, :, 1]
    assert set(torch.nonzero(g).flatten().tolist()) == {9, 19, 29, 39, 49}
    torch.testing.assert_close(g[[9, 19, 29, 39, 49]], torch.full((5,), 2.0, dtype=F64))


def _route_terms(scene, goal: str, features: FeatureConfig):
    return GuidanceConfig(collision=0.0, offroad=0.0, route=1.0, comfort=0.0).terms(
        scene, goal_steps(goal, features))


def test_the_route_cost_uses_the_stores_goal_offsets():
    """A store built with route goals at +2..+6 s: the route cost compares the plan at those
    steps (19, ..., 59), not at the default +1..+5 s; the endpoint at its own +6 s."""
    features = FeatureConfig(goal_route_offsets_s=(2.0, 3.0, 4.0, 5.0, 6.0), goal_endpoint_s=6.0)
    assert goal_steps("route", features) == (19, 29, 39, 49, 59)
    assert goal_steps("endpoint", features) == (59,)
    steps = [19, 29, 39, 49, 59]
    goal = torch.stack([8.0 * T[steps], torch.zeros(5, dtype=F64)], -1)
    ((cost, w),) = _route_terms(_scene(goal=goal), "route", features)
    assert isinstance(cost, RouteCost) and w == 1.0
    assert float(cost(_straight(8.0))) == 0.0                  # on the goal points
    g = _grad(cost, _straight(8.0, y=1.5))[0, 0, :, 1]
    assert set(torch.nonzero(g).flatten().tolist()) == set(steps)
    endpoint = _scene(goal=torch.tensor([[8.0 * float(T[59]), 0.0]], dtype=F64))
    ((cost, _),) = _route_terms(endpoint, "endpoint", features)
    assert float(cost(_straight(8.0))) == 0.0
    # goal points and steps that disagree in number are an error, never a silent misfit
    one_offset = FeatureConfig(goal_route_offsets_s=(2.0,))
    with pytest.raises(ValueError, match="goal steps"):
        RouteCost(_scene(goal=goal), goal_steps("route", one_offset))
    with pytest.raises(ValueError, match="goal points' future steps"):
        GuidanceConfig(route=1.0).terms(_scene(goal=goal))


def test_a_model_without_a_goal_gets_no_route_cost(toy):
    planner, batch, _ = toy
    arrays = store_arrays(4, seed=3)
    scene = scene_batch(arrays, slice(None), "none")
    assert _route_terms(scene, "none", FeatureConfig()) == []
    assert [type(c) for c, _ in GuidanceConfig().terms(scene, goal_steps("none", FeatureConfig()))
            ] == [CollisionCost, EdgeOffroadCost, ComfortCost]
    lanes = GuidanceConfig(offroad_rule="lane").terms(scene, goal_steps("none", FeatureConfig()))
    assert [type(c) for c, _ in lanes] == [CollisionCost, OffroadCost, ComfortCost]
    route_only = GuidanceConfig(collision=0.0, offroad=0.0, route=1.0, comfort=0.0)
    guided = diffusion_predict(planner, 3, 8, seed=0, guidance=route_only, goal="none",
                               features=FeatureConfig())(batch, arrays, 0)
    plain = diffusion_predict(planner, 3, 8, seed=0)(batch, arrays, 0)
    assert np.array_equal(guided, plain)


def test_comfort_value_and_kinematics():
    """Constant acceleration a from the ego's own history: every finite-difference
    acceleration is a and every jerk 0; a = 3 m/s^2 exceeds 2.4 by 0.6 at each of 80 steps."""
    v0, a = 5.0, 3.0

    def accelerating(a: float) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
        scene = _scene(v0=(v0, 0.0))
        hist_t = torch.arange(-10, 1, dtype=F64) * DT
        scene["ego_history"][0, :, 0] = v0 * hist_t + 0.5 * a * hist_t ** 2
        return scene, torch.stack([v0 * T + 0.5 * a * T ** 2, torch.zeros_like(T)], -1)[None, None]

    scene, plan = accelerating(a)
    lon, lat, jerk = kinematics(plan, scene["ego_history"], scene["ego_history_valid"])
    torch.testing.assert_close(lon, torch.full_like(lon, a))
    torch.testing.assert_close(lat, torch.zeros_like(lat))
    assert float(jerk.max()) < 1e-5
    cost = ComfortCost(scene)
    assert float(cost(plan)) == pytest.approx(80 * 0.6 ** 2 * DT, rel=1e-6)
    calm_scene, calm = accelerating(2.0)
    assert float(ComfortCost(calm_scene)(calm)) == 0.0
    # the same plan after a history at constant speed: the accelerations are 1 (the first
    # step's velocity is its midpoint's), then 2 m/s^2: one jerk of 10 m/s^3 (limit 8.37)
    assert float(ComfortCost(_scene(v0=(v0, 0.0)))(calm)) == pytest.approx(
        (10.0 - 8.37) ** 2 * DT, rel=1e-6)
    # a circle at 10 m/s of radius 15 m: lateral acceleration v^2 / R = 6.7 m/s^2
    ang = 10.0 * T / 15.0
    circle = torch.stack([15 * torch.sin(ang), 15 * (1 - torch.cos(ang))], -1)[None, None]
    scene = _scene(v0=(10.0, 0.0))
    _, lat, _ = kinematics(circle, scene["ego_history"], scene["ego_history_valid"])
    assert float(lat[0, 0, 5:].mean()) == pytest.approx(100 / 15, rel=0.02)
    torch.autograd.gradcheck(lambda p: ComfortCost(scene)(p), circle.clone().requires_grad_(True))


def test_per_axis_geometry_equals_the_vector_formulas():
    """kinematics and box_corners work per axis for speed: the same values to the bit as the
    formulas on (..., 2) tensors they replaced, and the same gradients."""
    from models.geometry import box_corners, strided_waypoints

    torch.manual_seed(3)
    plans = (torch.randn(3, 5, 80, 2) * 0.3 + torch.tensor([1.0, 0.0])).cumsum(2)
    history = torch.randn(3, 11, len(EGO_CHANNELS))
    history_valid = torch.tensor([True, False, True])[:, None].expand(3, 11).clone()

    xy = [EGO_CHANNELS.index("x"), EGO_CHANNELS.index("y")]
    v = [EGO_CHANNELS.index("vx"), EGO_CHANNELS.index("vy")]

    def vector_kinematics(p):
        v0 = history[:, -1, v]
        prev = torch.where(history_valid[:, -2:-1], history[:, -2, xy], -v0 * DT)
        start = torch.stack([prev, torch.zeros_like(v0)], dim=1)
        path = torch.cat([start[:, None].expand(-1, p.shape[1], -1, -1), p], dim=2)
        steps = path.diff(dim=2)
        acc = (steps / DT).diff(dim=2) / DT
        jerk = acc.diff(dim=2) / DT
        u = step_direction(p, steps=steps[:, :, 1:])
        lon = acc[..., 0] * u[..., 0] + acc[..., 1] * u[..., 1]
        lat = acc[..., 1] * u[..., 0] - acc[..., 0] * u[..., 1]
        return lon, lat, (jerk[..., 0] * jerk[..., 0] + jerk[..., 1] * jerk[..., 1]
                          + 1e-12).sqrt()

    def vector_corners(centre, direction, size):
        n = torch.stack([-direction[..., 1], direction[..., 0]], dim=-1)
        along = (0.5 * size[..., :1] * direction)[..., None, :]
        across = (0.5 * size[..., 1:] * n)[..., None, :]
        s = torch.tensor([[1.0, 1.0], [1.0, -1.0], [-1.0, -1.0], [-1.0, 1.0]])
        return centre[..., None, :] + s[:, :1] * along + s[:, 1:] * across

    direction = step_direction(plans)
    size = torch.tensor([4.8, 2.0])
    for ours, theirs in ((kinematics(plans, history, history_valid), vector_kinematics(plans)),
                         ((box_corners(plans, direction, size),),
                          (vector_corners(plans, direction, size),))):
        for a, b in zip(ours, theirs):
            assert torch.equal(a, b)
    weights = [torch.randn(x.shape) for x in vector_kinematics(plans)]
    p1, p2 = plans.clone().requires_grad_(True), plans.clone().requires_grad_(True)
    (g1,) = torch.autograd.grad(sum((w * x).sum() for w, x in zip(
        weights, kinematics(p1, history, history_valid))), p1)
    (g2,) = torch.autograd.grad(sum((w * x).sum() for w, x in zip(
        weights, vector_kinematics(p2))), p2)
    torch.testing.assert_close(g1, g2, rtol=1e-6, atol=1e-6)
    for stride in (1, 4, 8, 7):                 # 7: 80 is no multiple, the slices themselves
        points, direction = strided_waypoints(plans, stride)
        assert torch.equal(points, plans[..., stride - 1::stride, :])
        assert torch.equal(direction, step_direction(plans, stride=stride))


# -- guided sampling on a toy model ----------------------------------------------------------


@pytest.fixture(scope="module")
def toy():
    """A tiny v-prediction model (random weights), a float64 codec of smooth trajectories,
    and one scene with one drivable lane along y = -6 (bike lanes at y = +-80 make the map
    cover the plans): most unguided plans are off it."""
    codec = TorchTrajectoryCodec.from_codec(
        fit_codec_arrays(smooth_trajectories(2000, seed=1, noise_m=0.02)), dtype=F64)
    arrays = store_arrays(4, seed=3)
    torch.manual_seed(0)
    model = LatentDiffusion(replace(TINY, prediction="v", latent_scale=2.0), SHAPES,
                            input_statistics(arrays, "route")).eval()
    planner = Planner(model, codec)
    batch = scene_batch(arrays, slice(None), "route")
    lanes = [((-20.0, -6.0), (150.0, -6.0), 2), ((-20.0, -80.0), (150.0, -80.0), 3),
             ((-20.0, 80.0), (150.0, 80.0), 3)]
    scene = {k: v.expand(4, *v.shape[1:]).clone() for k, v in _scene(lanes=lanes).items()}
    return planner, batch, scene


def test_guidance_lowers_the_offroad_cost(toy):
    planner, batch, scene = toy
    cost = OffroadCost(scene)
    plain = planner.sample(batch, k=8, num_steps=20, seed=1)
    sched = GuidanceSchedule(step_size=0.1, inner_steps=4, active_fraction=0.5, max_step_m=5.0)
    guided = planner.sample(batch, k=8, num_steps=20, seed=1, guidance=[(cost, 1.0)],
                            guidance_schedule=sched)
    before, after = float(cost(plain).mean()), float(cost(guided).mean())
    assert before > 1.0 and after < 0.5 * before


def test_weight_zero_is_exactly_unguided_and_guided_is_seeded(toy):
    planner, batch, scene = toy
    terms = GuidanceConfig(collision=1.0, offroad=1.0, route=1.0, comfort=1.0).terms(
        scene, goal_steps("route", FeatureConfig()))
    plain = planner.sample(batch, k=4, num_steps=10, seed=5)
    zero = planner.sample(batch, k=4, num_steps=10, seed=5, guidance=[(c, 0.0) for c, _ in terms])
    assert torch.equal(plain, zero)
    assert GuidanceConfig().scaled(0.0).terms(scene) == []
    a = planner.sample(batch, k=4, num_steps=10, seed=5, guidance=terms)
    b = planner.sample(batch, k=4, num_steps=10, seed=5, guidance=terms)
    assert torch.equal(a, b) and not torch.equal(a, plain)


def test_schedule_guides_the_last_fraction_of_the_steps():
    s = GuidanceSchedule(active_fraction=0.3)
    assert [s.active(i, 10) for i in range(10)] == [False] * 7 + [True] * 3
    assert not any(GuidanceSchedule(active_fraction=0.0).active(i, 10) for i in range(10))
    with pytest.raises(ValueError):
        GuidanceSchedule(active_fraction=1.5)


def test_the_trust_region_caps_each_step_in_metres(toy):
    planner, _, scene = toy
    codec = planner.codec
    z0 = torch.zeros(4, 16)
    terms = [(OffroadCost(scene), 1e6)]
    out = planner._guide(z0, terms, GuidanceSchedule(step_size=1.0, max_step_m=0.5), 4, 1)
    move = codec.decode_delta((out - z0) / planner.model.config.latent_scale)
    assert float(move.norm(dim=-1).amax()) == pytest.approx(0.5, rel=1e-4)
    assert float(total_cost(terms, codec.decode(out[:, None].double() / 2.0)).sum()) < \
        float(total_cost(terms, codec.decode(z0[:, None].double())).sum())


def _with_truth(arrays: dict, near: np.ndarray, seed: int) -> dict:
    """arrays plus every ``future*`` and ``eval_*`` array of the schema, random for `seed`:
    points (the futures, lanes, road edges) within a few metres of points of `near`
    (N, K, 80, 2) (plans), where a cost reading them would feel them; masks mostly true."""
    r = np.random.default_rng(seed)
    n = len(arrays["agents"])
    pool = near.reshape(n, -1, 2)
    out = dict(arrays)
    for s in sample_arrays(FeatureConfig(num_agents=A, points_per_polyline=K)):
        if not s.name.startswith(("future", "eval_")):
            continue
        shape = (n, *s.shape)
        if s.dtype == bool:
            v = r.random(shape) < 0.7
        elif len(s.shape) >= 2 and s.shape[-1] == 2:
            pick = r.integers(0, pool.shape[1], size=(n, int(np.prod(s.shape[:-1]))))
            v = np.take_along_axis(pool, pick[..., None], 1).reshape(shape)
            v = v + r.normal(0, 1.5, shape)
        else:
            v = np.abs(r.normal(size=shape)) * 5 + 0.5
        out[s.name] = v.astype(s.dtype)
    return out


def test_guided_predictions_ignore_the_ground_truth_and_the_eval_arrays(toy):
    """Guided sampling with every cost on: new values in every ``future*`` and ``eval_*``
    array (the logged future, the agents' futures, the ego size, the scoring map) change no
    plan, bit for bit, while the guidance itself moves the plans."""
    planner, _, _ = toy
    base = store_arrays(4, seed=3)
    batch = scene_batch(base, slice(None), "route")
    plain = diffusion_predict(planner, 3, 8, seed=0)(batch, base, 0)
    one, two = _with_truth(base, plain, seed=0), _with_truth(base, plain, seed=1)
    truth = [n for n in one if n.startswith(("future", "eval_"))]
    assert len(truth) == 15 and all(not np.array_equal(one[n], two[n]) for n in truth)
    guidance = GuidanceConfig(collision=1.0, offroad=1.0, route=1.0, comfort=1.0, scale=4.0)
    predict = diffusion_predict(planner, 3, 8, seed=0, guidance=guidance,
                                features=FeatureConfig())
    first = predict(batch, one, 0)
    assert np.array_equal(first, predict(batch, two, 0))
    assert not np.array_equal(first, plain)


@pytest.mark.parametrize("stride", [4, 8])
def test_the_off_road_cost_leaves_real_logged_driving_almost_alone(stride):
    """The real egos' logged futures, scored by the off-road guidance cost (its 0.3 m margin
    included) at the default stride (8) and the previous one (4): at most 2 of the 22 cost
    anything (2 at both strides; one turns into a driveway across a road edge, as the
    metric's floor says)."""
    from features.extract import extract_sample

    egos = kept_egos(real_paths(), "tracks_to_predict")
    samples = stack([extract_sample(sc, e, FeatureConfig()) for sc, e in egos])
    scene = scene_batch(samples, slice(None), "route", 0)
    logged = torch.as_tensor(samples["future"], dtype=torch.float32)[:, None]
    cost = EdgeOffroadCost(scene, stride=stride)(logged)[:, 0]
    assert len(egos) == 22 and int((cost > 0).sum()) <= 2
