"""Differentiable planning costs for guided sampling, evaluated on plans in metres.

A cost is bound to a batch of B scenes and maps plans (B, K, 80, 2) (metres, ego frame, future
steps +0.1 .. +8 s) to one value per plan (B, K); it is differentiable in the plan. Each uses
only what a planner knows at the current step (the scene batch of `models.inputs`):

    collision   the ego's footprint (3 discs along its direction of travel) against the other
                agents' boxes, the agents moved at **constant velocity** from their current
                state (the store holds only the agents' current state, so no turn rate can be
                estimated; yaw is held): sum over steps and agents of
                relu(r + margin - signed distance)^2 * dt  [m^2 s]
    offroad     the ego's box (its direction of travel, the config's length and width)
                against the road edges of the scene's map (the safety metric's rule and
                function, ``models.geometry.edge_signed_distance``): sum over the corners and
                every `offroad_stride`-th step (8th) of relu(signed distance +
                margin)^2 * dt; a scene whose map holds no road edge (the lanes-only map
                of the paper's features config) uses the lane rule instead, which
                ``offroad_rule = "lane"`` picks for every scene: the distance of each
                waypoint (every `offroad_stride`-th) to the nearest drivable lane centreline
                (lanes that are not bike lanes), sum of relu(d - half lane width)^2 * dt
    route       the goal points (the planner's own goal input, the paper's **oracle**: the
                logged future at the features config's goal offsets, route +1..+5 s or the
                endpoint +8 s by default; :func:`goal_steps`): sum of
                relu(|x(t_g) - g| - tolerance)^2 over the valid goal points; no route cost
                for a model without a goal
    comfort     longitudinal / lateral acceleration and jerk by finite differences at 10 Hz
                (the ego's last two positions prepended), beyond nuPlan's comfort
                limits (``models.geometry.ComfortLimits``, the safety metrics' own):
                sum of relu(excess)^2 * dt

What each reads (scene batch <- store arrays, `models.inputs.scene_batch`): collision the
agents' x, y, vx, vy, cos_yaw, sin_yaw, length, width and agents_valid (<- ``agents``,
``agents_valid``: the current step); offroad the map's x, y, is_lane, is_road_edge,
type_code and map_valid (<- ``map``, ``map_valid``: the map, every stored polyline; the
road-edge pieces are chained where one's last point is the next one's first, so that
their joints are judged as inner vertices); comfort the ego's
x, y, vx, vy and ego_history_valid (<- ``ego_history*``: up to the current step); route
goal, goal_valid (<- ``goal_route*`` or ``goal_endpoint*``: the oracle goal, taken from
the logged future, as the model's own goal input is). Never the store's ``future*`` nor the
evaluation-only ``eval_*`` arrays (not in the scene batch; tested).

    config = GuidanceConfig(collision=1.0, offroad=1.0)
    steps = goal_steps("route", feature_config)   # the store's goal offsets, as steps
    terms = config.terms(scene, steps)       # [(cost, weight), ...] for Planner.sample
    plans = planner.sample(batch, k=20, guidance=terms, guidance_schedule=config.schedule)

To keep the compute bounded, collision checks every 4th step (0.4 s) against the
`max_agents` agents nearest each scene's plans (only the penetrating steps are
differentiated) and off-road every `offroad_stride`-th step (8th, 0.8 s; the lane rule
against the segments beside its nearest centreline point).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Protocol

import torch
from torch import Tensor

from features.config import FUTURE_STEPS, FeatureConfig
from features.schema import AGENT_CHANNELS, EGO_CHANNELS
from models.geometry import (DT, ComfortLimits, box_signed_distance, step_direction,
                             strided_waypoints)
from models.guidance_offroad import OFFROAD_RULES, EdgeOffroadCost, OffroadCost

_AGENT_XY = [AGENT_CHANNELS.index("x"), AGENT_CHANNELS.index("y")]
_AGENT_V = [AGENT_CHANNELS.index("vx"), AGENT_CHANNELS.index("vy")]
_AGENT_YAW = [AGENT_CHANNELS.index("cos_yaw"), AGENT_CHANNELS.index("sin_yaw")]
_AGENT_SIZE = [AGENT_CHANNELS.index("length"), AGENT_CHANNELS.index("width")]
_EGO_XY = [EGO_CHANNELS.index("x"), EGO_CHANNELS.index("y")]
_EGO_V = [EGO_CHANNELS.index("vx"), EGO_CHANNELS.index("vy")]
_BIG = 1e6


class Cost(Protocol):
    """plans (B, K, T, 2) metres -> (B, K) cost, differentiable in the plans."""

    def __call__(self, plans: Tensor) -> Tensor: ...


Terms = Sequence[tuple[Cost, float]]


@dataclass(frozen=True)
class GuidanceSchedule:
    """How the costs' gradient steers the sampler (see `Planner.sample`).

    At each of the last `active_fraction` of the DDIM steps, the predicted z0 takes
    `inner_steps` gradient steps z0 <- z0 - step_size * grad_z0 sum_j w_j J_j(decode(z0)),
    each capped so that no waypoint moves more than `max_step_m`; the sampler then steps from
    z_t towards the guided z0.
    """

    step_size: float = 0.005
    inner_steps: int = 1
    active_fraction: float = 0.1
    max_step_m: float = 3.0

    def __post_init__(self) -> None:
        if self.step_size < 0 or self.inner_steps < 1 or self.max_step_m <= 0:
            raise ValueError("step_size >= 0, inner_steps >= 1 and max_step_m > 0 required")
        if not 0.0 <= self.active_fraction <= 1.0:
            raise ValueError(f"active_fraction must be in [0, 1], got {self.active_fraction}")

    def active(self, index: int, num_steps: int) -> bool:
        """Whether DDIM step `index` (0 = the first, noisiest) is guided."""
        return index >= num_steps - round(self.active_fraction * num_steps)


@dataclass(frozen=True)
class GuidanceConfig:
    """Weights of the four costs and their geometry; `scale` multiplies every weight (the
    guidance weight w of the trade-off curve). A weight of 0 leaves that cost out. The
    defaults are evaluate's (chosen on validation, see the README)."""

    collision: float = 1.0
    offroad: float = 1.0
    route: float = 0.25
    comfort: float = 0.01
    scale: float = 1.0
    ego_length_m: float = 4.8
    ego_width_m: float = 2.0
    collision_margin_m: float = 0.3
    max_agents: int = 4
    half_lane_width_m: float = 1.5
    offroad_rule: str = "road_edge"
    offroad_stride: int = 8
    offroad_margin_m: float = 0.3
    route_tolerance_m: float = 0.5
    comfort_limits: ComfortLimits = ComfortLimits()
    schedule: GuidanceSchedule = field(default_factory=GuidanceSchedule)

    def __post_init__(self) -> None:
        if self.offroad_rule not in OFFROAD_RULES:
            raise ValueError(f"offroad_rule: one of {OFFROAD_RULES}, got {self.offroad_rule!r}")
        if self.offroad_stride < 1:
            raise ValueError(f"offroad_stride: >= 1, got {self.offroad_stride}")

    def scaled(self, scale: float) -> GuidanceConfig:
        return replace(self, scale=scale)

    def terms(self, scene: Mapping[str, Tensor], goal_indices: Sequence[int] | None = None
              ) -> list[tuple[Cost, float]]:
        """[(cost bound to `scene`, weight)] for the costs with a non-zero weight.

        goal_indices: the future-step index of each of scene["goal"]'s points
        (:func:`goal_steps` of the model's goal kind and the store's features config);
        empty: the model has no goal, no route cost. Required for a non-zero route weight.
        """
        if self.route * self.scale != 0 and goal_indices is None:
            raise ValueError("route guidance needs the goal points' future steps: "
                             "terms(scene, goal_steps(goal, features config))")
        built = {
            "collision": lambda: CollisionCost(scene, self.ego_length_m, self.ego_width_m,
                                               self.collision_margin_m, self.max_agents),
            "offroad": lambda: (
                EdgeOffroadCost(scene, self.ego_length_m, self.ego_width_m,
                                self.offroad_margin_m, self.half_lane_width_m,
                                self.offroad_stride)
                if self.offroad_rule == "road_edge"
                else OffroadCost(scene, self.half_lane_width_m, self.offroad_stride)),
            "route": lambda: RouteCost(scene, goal_indices, self.route_tolerance_m),
            "comfort": lambda: ComfortCost(scene, self.comfort_limits),
        }
        return [(make(), getattr(self, name) * self.scale) for name, make in built.items()
                if getattr(self, name) * self.scale != 0
                and (name != "route" or len(goal_indices))]


def total_cost(terms: Terms, plans: Tensor) -> Tensor:
    """sum_j w_j J_j(plans): (B, K)."""
    return sum((w * cost(plans) for cost, w in terms), torch.zeros(plans.shape[:2],
                                                                   dtype=plans.dtype,
                                                                   device=plans.device))


def _square_distance(p: Tensor, q: Tensor) -> Tensor:
    """|p - q|^2 (...) of broadcast 2-d vectors p, q (..., 2), per axis: no (..., 2)
    intermediate and no reduction over a last axis of 2, both slow in torch."""
    dx, dy = p[..., 0] - q[..., 0], p[..., 1] - q[..., 1]
    return dx * dx + dy * dy


def _times(steps: int, like: Tensor) -> Tensor:
    return torch.arange(1, steps + 1, dtype=like.dtype, device=like.device) * DT


class CollisionCost:
    """Soft collision of the ego's footprint with the agents' constant-velocity futures.

    The ego is `discs` discs of radius sqrt((L / 2n)^2 + (W / 2)^2) centred along its
    direction of travel (they cover the L x W box); an agent is its oriented box at
    p + v t with its current yaw. Cost per plan: sum over every `stride`-th step (0.4 s by
    default), the `max_agents` agents nearest the scene's plans and the discs of
    relu(r + margin - signed distance)^2 * (stride dt).
    """

    def __init__(self, scene: Mapping[str, Tensor], ego_length_m: float = 4.8,
                 ego_width_m: float = 2.0, margin_m: float = 0.3, max_agents: int = 4,
                 discs: int = 3, stride: int = 4) -> None:
        agents = scene["agents"]                                          # (B, A, 11)
        self.stride = stride
        steps = _times(FUTURE_STEPS, agents)[stride - 1::stride]          # (T / stride,)
        pos = agents[..., _AGENT_XY][..., None, :] \
            + agents[..., _AGENT_V][..., None, :] * steps[:, None]        # (B, A, T, 2)
        self.pos = pos.transpose(1, 2)                                    # (B, T, A, 2)
        self.cos_sin = agents[..., _AGENT_YAW]                            # (B, A, 2)
        self.half = agents[..., _AGENT_SIZE] / 2                          # (B, A, 2)
        self.valid = scene["agents_valid"]                                # (B, A)
        self.max_agents = max_agents
        self.margin = margin_m
        self.radius = ((ego_length_m / (2 * discs)) ** 2 + (ego_width_m / 2) ** 2) ** 0.5
        self.offsets = (torch.arange(discs, dtype=agents.dtype, device=agents.device)
                        - (discs - 1) / 2) * (ego_length_m / discs)       # (D,)

    def _nearest(self, plans: Tensor) -> Tensor:
        """Indices (B, M) of the agents that come nearest any of the scene's plans (at every
        other checked step)."""
        d = _square_distance(plans[:, :, ::2, None], self.pos[:, None, ::2])  # (B, K, T', A)
        d = d.amin(dim=(1, 2)).masked_fill(~self.valid, _BIG)
        return d.topk(min(self.max_agents, d.shape[1]), dim=1, largest=False).indices

    def _penetration(self, plans: Tensor, direction: Tensor, pos: Tensor, cos_sin: Tensor,
                     half: Tensor) -> Tensor:
        """relu(r + margin - signed distance) of the discs (..., D) of ego poses (..., 2)
        against agent boxes (..., 2), all broadcast."""
        discs = plans[..., None, :] + self.offsets[:, None] * direction[..., None, :]
        sd = box_signed_distance(discs, pos[..., None, :], cos_sin[..., None, :],
                                 half[..., None, :])
        return (self.radius + self.margin - sd).clamp(min=0)

    def __call__(self, plans: Tensor) -> Tensor:
        """The cost (B, K). Which (plan, step, agent) penetrate at all is found without
        gradient (a bounding-circle screen, then the discs); only those are recomputed with
        it (the others add 0 and a 0 gradient)."""
        b, k = plans.shape[:2]
        if self.valid.shape[1] == 0:
            return plans.new_zeros((b, k))
        plans, direction = strided_waypoints(plans, self.stride)          # (B, K, T', 2)
        with torch.no_grad():
            idx = self._nearest(plans)                                    # (B, M)
            rows = torch.arange(b, device=plans.device)[:, None]
            pos = self.pos.gather(2, idx[:, None, :, None].expand(-1, self.pos.shape[1], -1, 2))
            cos_sin, half = self.cos_sin[rows, idx], self.half[rows, idx]  # (B, M, 2)
            valid = self.valid[rows, idx]                                 # (B, M)
            # a disc can only reach a box whose circumcircle comes within its reach
            reach = (self.offsets.abs().max() + self.radius + self.margin
                     + half.norm(dim=-1) + 1e-3)                          # (B, M)
            gap = _square_distance(plans[:, :, :, None], pos[:, None])    # (B, K, T', M)
            near = (gap < reach[:, None, None].square()) & valid[:, None, None]
            bi, ki, ti, mi = near.nonzero(as_tuple=True)
            pen = self._penetration(plans[bi, ki, ti], direction[bi, ki, ti], pos[bi, ti, mi],
                                    cos_sin[bi, mi], half[bi, mi])        # (N, D)
            hit = (pen > 0).any(dim=-1)
            bi, ki, ti, mi = bi[hit], ki[hit], ti[hit], mi[hit]
        pen = self._penetration(plans[bi, ki, ti], direction[bi, ki, ti], pos[bi, ti, mi],
                                cos_sin[bi, mi], half[bi, mi])            # (H, D)
        per_hit = pen.square().sum(dim=-1) * (DT * self.stride)
        return plans.new_zeros(b * k).index_add(0, bi * k + ki, per_hit).reshape(b, k)


def goal_steps(goal: str, features: FeatureConfig) -> tuple[int, ...]:
    """Future-step indices (0 = +0.1 s) of the goal points of a goal kind, from the features
    config the store was built with: "route" its ``goal_route_offsets_s``, "endpoint" its
    ``goal_endpoint_s``, "none" no point (no route cost)."""
    if goal == "route":
        return tuple(s - 1 for s in features.goal_route_steps)
    if goal == "endpoint":
        return (features.goal_endpoint_step - 1,)
    if goal == "none":
        return ()
    raise ValueError(f"goal: must be route, endpoint or none, got {goal!r}")


class RouteCost:
    """Adherence to the planner's goal input (the oracle goal: the logged future at the goal
    offsets): sum over valid goal points of relu(|x(t_g) - g| - tolerance)^2, where t_g is
    goal point g's future step (`steps`, one per point of scene["goal"])."""

    def __init__(self, scene: Mapping[str, Tensor], steps: Sequence[int],
                 tolerance_m: float = 0.5) -> None:
        self.goal = scene["goal"]                                         # (B, G, 2)
        self.valid = scene["goal_valid"]                                  # (B, G)
        self.steps = [int(s) for s in steps]
        if len(self.steps) != self.goal.shape[1] or not all(0 <= s < FUTURE_STEPS
                                                            for s in self.steps):
            raise ValueError(f"route cost: {len(self.steps)} goal steps {self.steps} for "
                             f"{self.goal.shape[1]} goal points (each in 0..{FUTURE_STEPS - 1})")
        self.tolerance = tolerance_m

    def __call__(self, plans: Tensor) -> Tensor:
        d = (plans[:, :, self.steps] - self.goal[:, None]).norm(dim=-1)  # (B, K, G)
        excess = (d - self.tolerance).clamp(min=0).square()
        return (excess * self.valid[:, None]).sum(dim=-1)


def kinematics(plans: Tensor, history: Tensor, history_valid: Tensor
               ) -> tuple[Tensor, Tensor, Tensor]:
    """(longitudinal acceleration (B, K, T), lateral acceleration (B, K, T), jerk magnitude
    (B, K, T - 1)) by finite differences at 10 Hz. The path starts with the ego's position
    one step before the current one (history (B, 11, 6); where that step is invalid, the
    current velocity extrapolated back) and the current position (the origin), so the first
    acceleration is from the current state to the plan. Directions of travel as
    :func:`models.geometry.step_direction`."""
    v0 = history[:, -1, _EGO_V]                                           # (B, 2)
    prev = torch.where(history_valid[:, -2:-1], history[:, -2, _EGO_XY], -v0 * DT)
    # per axis, on (B, K, T) tensors: faster than on (..., 2) ones, forward and backward
    # (torch is slow to broadcast over a last axis of 2), the same values to the bit
    axes = []
    for start, plan in zip(prev.unbind(-1), plans.unbind(-1)):
        ends = torch.stack([start, torch.zeros_like(start)], dim=1)[:, None]   # (B, 1, 2)
        path = torch.cat([ends.expand(-1, plans.shape[1], -1), plan], dim=2)   # (B, K, T+2)
        steps = path.diff(dim=2)                                          # (B, K, T+1)
        acc = (steps / DT).diff(dim=2) / DT                               # (B, K, T)
        axes.append((steps[:, :, 1:], acc, acc.diff(dim=2) / DT))         # jerk (B, K, T-1)
    (sx, ax, jx), (sy, ay, jy) = axes
    ux, uy = step_direction(plans, steps=torch.stack([sx, sy], dim=-1)).unbind(-1)
    lon = ax * ux + ay * uy
    lat = ay * ux - ax * uy
    return lon, lat, (jx * jx + jy * jy + 1e-12).sqrt()


class ComfortCost:
    """Excess over the comfort limits: sum over steps of relu(a_lon - max)^2 +
    relu(min - a_lon)^2 + relu(|a_lat| - max)^2 + relu(|jerk| - max)^2, times dt."""

    def __init__(self, scene: Mapping[str, Tensor], limits: ComfortLimits = ComfortLimits()
                 ) -> None:
        self.history = scene["ego_history"]
        self.history_valid = scene["ego_history_valid"]
        self.limits = limits

    def __call__(self, plans: Tensor) -> Tensor:
        lim = self.limits
        lon, lat, jerk = kinematics(plans, self.history, self.history_valid)
        excess = ((lon - lim.max_lon_accel).clamp(min=0).square()
                  + (lim.min_lon_accel - lon).clamp(min=0).square()
                  + (lat.abs() - lim.max_abs_lat_accel).clamp(min=0).square()).sum(-1)
        excess = excess + (jerk - lim.max_abs_jerk).clamp(min=0).square().sum(-1)
        return excess * DT
