"""Differentiable planning costs for guided sampling, evaluated on plans in metres.

A cost is bound to a batch of B scenes and maps plans (B, K, 80, 2) (metres, ego frame, future
steps +0.1 .. +8 s) to one value per plan (B, K); it is differentiable in the plan. Each uses
only what a planner knows at the current step (the scene batch of `models.inputs`):

    collision   the ego's footprint (3 discs along its direction of travel) against the other
                agents' boxes, the agents moved at **constant velocity** from their current
                state (the store holds only the agents' current state, so no turn rate can be
                estimated; yaw is held): sum over steps and agents of
                relu(r + margin - signed distance)^2 * dt  [m^2 s]
    offroad     the distance of each waypoint to the nearest drivable lane centreline segment
                (lanes that are not bike lanes): sum of relu(d - half lane width)^2 * dt
    route       the goal points (route: +1..+5 s, endpoint: +8 s; the planner's own goal
                input): sum of relu(|x(t_g) - g| - tolerance)^2 over the valid goal points
    comfort     longitudinal / lateral acceleration and jerk by finite differences at 10 Hz
                (the ego's last two positions prepended), beyond nuPlan's comfort
                limits: sum of relu(excess)^2 * dt

Never the ground-truth futures: the store's `future*` arrays (and any evaluation-only agent
futures) are not part of the scene batch the costs are built from.

    config = GuidanceConfig(collision=1.0, offroad=1.0)
    terms = config.terms(scene)              # [(cost, weight), ...] for Planner.sample
    plans = planner.sample(batch, k=20, guidance=terms, guidance_schedule=config.schedule)

To keep the compute bounded, collision checks every 4th step (0.4 s) against the
`max_agents` agents nearest each scene's plans (only the penetrating steps are
differentiated) and off-road every 8th waypoint (0.8 s) against the segments beside its
nearest centreline point.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Protocol

import torch
from torch import Tensor

DT = 0.1                       # seconds between future steps
MAP_X, MAP_Y, MAP_IS_LANE, MAP_TYPE = 0, 1, 4, 11
LANE_BIKE = 3                  # LaneType.BIKE_LANE: not drivable
AGENT_X, AGENT_VX, AGENT_COS, AGENT_LEN = 0, 2, 4, 6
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
    active_fraction: float = 0.2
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
class ComfortLimits:
    """nuPlan's comfort thresholds (ego_is_comfortable): m/s^2 and m/s^3."""

    max_lon_accel: float = 2.40
    min_lon_accel: float = -4.05
    max_abs_lat_accel: float = 4.89
    max_abs_jerk: float = 8.37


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
    route_tolerance_m: float = 0.5
    comfort_limits: ComfortLimits = ComfortLimits()
    schedule: GuidanceSchedule = field(default_factory=GuidanceSchedule)

    def scaled(self, scale: float) -> GuidanceConfig:
        return replace(self, scale=scale)

    def terms(self, scene: Mapping[str, Tensor]) -> list[tuple[Cost, float]]:
        """[(cost bound to `scene`, weight)] for the costs with a non-zero weight."""
        built = {
            "collision": lambda: CollisionCost(scene, self.ego_length_m, self.ego_width_m,
                                               self.collision_margin_m, self.max_agents),
            "offroad": lambda: OffroadCost(scene, self.half_lane_width_m),
            "route": lambda: RouteCost(scene, self.route_tolerance_m),
            "comfort": lambda: ComfortCost(scene, self.comfort_limits),
        }
        return [(make(), getattr(self, name) * self.scale) for name, make in built.items()
                if getattr(self, name) * self.scale != 0]


def total_cost(terms: Terms, plans: Tensor) -> Tensor:
    """sum_j w_j J_j(plans): (B, K)."""
    return sum((w * cost(plans) for cost, w in terms), torch.zeros(plans.shape[:2],
                                                                   dtype=plans.dtype,
                                                                   device=plans.device))


def _times(steps: int, like: Tensor) -> Tensor:
    return torch.arange(1, steps + 1, dtype=like.dtype, device=like.device) * DT


def travel_direction(plans: Tensor, floor_m: float = 0.05) -> Tensor:
    """Unit direction of travel (B, K, T, 2): the step from the previous waypoint (the first
    from the current position, the origin) plus `floor_m` along the current heading (+x), so a
    stopped plan keeps the current heading instead of an undefined one."""
    prev = torch.cat([torch.zeros_like(plans[..., :1, :]), plans[..., :-1, :]], dim=-2)
    step = plans - prev
    step = step + torch.tensor([floor_m, 0.0], dtype=plans.dtype, device=plans.device)
    return step / step.norm(dim=-1, keepdim=True)


def box_signed_distance(points: Tensor, centre: Tensor, cos_sin: Tensor, half: Tensor) -> Tensor:
    """Signed distance of points (..., 2) to oriented boxes (centre (..., 2), heading as
    (cos, sin) (..., 2), half extents (..., 2)); negative inside. Broadcasts."""
    d = points - centre
    c, s = cos_sin[..., 0], cos_sin[..., 1]
    local = torch.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], -1)
    q = local.abs() - half
    outside = (q.clamp(min=0).square().sum(-1) + 1e-12).sqrt()
    inside = q.max(dim=-1).values.clamp(max=0)
    return outside + inside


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
        steps = _times(80, agents)[stride - 1::stride]                    # (T / stride,)
        pos = agents[..., None, AGENT_X:AGENT_X + 2] \
            + agents[..., None, AGENT_VX:AGENT_VX + 2] * steps[:, None]   # (B, A, T, 2)
        self.pos = pos.transpose(1, 2)                                    # (B, T, A, 2)
        self.cos_sin = agents[..., AGENT_COS:AGENT_COS + 2]               # (B, A, 2)
        self.half = agents[..., AGENT_LEN:AGENT_LEN + 2] / 2              # (B, A, 2)
        self.valid = scene["agents_valid"]                                # (B, A)
        self.max_agents = max_agents
        self.margin = margin_m
        self.radius = ((ego_length_m / (2 * discs)) ** 2 + (ego_width_m / 2) ** 2) ** 0.5
        self.offsets = (torch.arange(discs, dtype=agents.dtype, device=agents.device)
                        - (discs - 1) / 2) * (ego_length_m / discs)       # (D,)

    def _nearest(self, plans: Tensor) -> Tensor:
        """Indices (B, M) of the agents that come nearest any of the scene's plans (at every
        other checked step)."""
        d = (plans[:, :, ::2, None] - self.pos[:, None, ::2]).square().sum(-1)  # (B, K, T', A)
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
        gradient; only those are recomputed with it (the others add 0 and a 0 gradient)."""
        b, k = plans.shape[:2]
        if self.valid.shape[1] == 0:
            return plans.new_zeros((b, k))
        direction = travel_direction(plans)[:, :, self.stride - 1::self.stride]
        plans = plans[:, :, self.stride - 1::self.stride]                 # (B, K, T', 2)
        with torch.no_grad():
            idx = self._nearest(plans)                                    # (B, M)
            rows = torch.arange(b, device=plans.device)[:, None]
            pos = self.pos.gather(2, idx[:, None, :, None].expand(-1, self.pos.shape[1], -1, 2))
            cos_sin, half = self.cos_sin[rows, idx], self.half[rows, idx]  # (B, M, 2)
            valid = self.valid[rows, idx]                                 # (B, M)
            pen = self._penetration(plans[:, :, :, None], direction[:, :, :, None],
                                    pos[:, None], cos_sin[:, None, None],
                                    half[:, None, None])                  # (B, K, T', M, D)
            hit = ((pen > 0).any(dim=-1) & valid[:, None, None]).nonzero(as_tuple=True)
        bi, ki, ti, mi = hit
        pen = self._penetration(plans[bi, ki, ti], direction[bi, ki, ti], pos[bi, ti, mi],
                                cos_sin[bi, mi], half[bi, mi])            # (H, D)
        per_hit = pen.square().sum(dim=-1) * (DT * self.stride)
        return plans.new_zeros(b * k).index_add(0, bi * k + ki, per_hit).reshape(b, k)


def point_segment_distance(points: Tensor, a: Tensor, b: Tensor) -> Tensor:
    """Distance of points (..., 2) to segments a-b (..., 2); broadcasts."""
    ab = b - a
    t = ((points - a) * ab).sum(-1) / ab.square().sum(-1).clamp(min=1e-9)
    foot = a + t.clamp(0, 1)[..., None] * ab
    return ((points - foot).square().sum(-1) + 1e-12).sqrt()


class OffroadCost:
    """Distance beyond half a lane width from every drivable lane centreline.

    Drivable: valid map polylines of the lane kind whose lane type is not a bike lane;
    segments join consecutive points of a polyline. Cost per plan: sum over every `stride`-th
    waypoint (0.8 s by default) of relu(distance to the nearest segment - half lane width)^2
    * (stride dt), over the waypoints the stored map covers: inside the bounding box of the
    scene's map points (grown by the half width), and, where the store kept its maximum of
    polylines (the nearest ones), nearer the ego than the farthest kept one minus the half
    width. A scene without a drivable lane costs 0.

    The nearest segment is searched among the four beside the waypoint's nearest centreline
    point of every other point (found without gradient by `torch.cdist`); with points at most
    2.2 m apart (10 per <= 20 m piece), searched 4.4 m apart, this overestimates the distance
    by at most sqrt(d^2 + 2.2^2) - d, and only where two lanes are about equally near.
    """

    def __init__(self, scene: Mapping[str, Tensor], half_lane_width_m: float = 1.75,
                 stride: int = 8) -> None:
        m = scene["map"]                                                  # (B, P, Q, 17)
        b, p, q = m.shape[:3]
        drivable = scene["map_valid"] & (m[..., 0, MAP_IS_LANE] > 0.5) \
            & (m[..., 0, MAP_TYPE].round() != LANE_BIKE)                  # (B, P)
        xy = m[..., MAP_X:MAP_Y + 1]
        # Segment j of polyline i joins points j and j + 1; the last point of a polyline
        # repeats itself (a zero-length segment), so each point n has segments n - 1 and n.
        nxt = torch.cat([xy[:, :, 1:], xy[:, :, -1:]], dim=2)
        self.a, self.b = xy.flatten(1, 2), nxt.flatten(1, 2)              # (B, P*Q, 2)
        # the search looks at every other point: the segments beside the nearest one
        # (2 on each side) hold the nearest segment along that polyline
        self.q = q
        self.points = torch.where(drivable[..., None, None], xy, _BIG)[:, :, ::2].flatten(1, 2)
        self.has_lane = drivable.any(dim=1)                               # (B,)
        self.half_width = half_lane_width_m
        self.stride = stride
        pts = xy.flatten(1, 2)
        ok = scene["map_valid"][:, :, None].expand(-1, -1, q).flatten(1, 2)[..., None]
        self.lo = torch.where(ok, pts, _BIG).amin(dim=1) - half_lane_width_m   # (B, 2)
        self.hi = torch.where(ok, pts, -_BIG).amax(dim=1) + half_lane_width_m
        near = xy.norm(dim=-1).amin(dim=-1)                               # (B, P)
        far = torch.where(scene["map_valid"], near, 0.0).amax(dim=1)      # (B,)
        full = scene["map_valid"].all(dim=1)
        self.radius = torch.where(full, far - half_lane_width_m, torch.full_like(far, _BIG))

    def covered(self, points: Tensor) -> Tensor:
        """Whether the stored map covers points (B, ..., 2): (B, ...)."""
        shape = (points.shape[0],) + (1,) * (points.ndim - 2)
        lo, hi = self.lo.reshape(*shape, 2), self.hi.reshape(*shape, 2)
        inside = ((points >= lo) & (points <= hi)).all(dim=-1)
        return inside & (points.norm(dim=-1) < self.radius.reshape(shape))

    def distance(self, plans: Tensor) -> Tensor:
        """Distance (B, K, T) of each waypoint of plans (B, K, T, 2) to the nearest drivable
        centreline segment (see the class docstring); _BIG without a drivable lane."""
        b, k, t = plans.shape[:3]
        flat = plans.reshape(b, k * t, 2)
        with torch.no_grad():
            near = torch.cdist(flat.to(self.points.dtype), self.points).argmin(dim=-1)
            per = (self.q + 1) // 2                                       # searched per polyline
            line, j = near // per, 2 * (near % per)                       # point j of polyline
            offsets = torch.arange(-2, 2, device=plans.device)
            j = (j[..., None] + offsets).clamp(0, self.q - 1)            # segments j-2 .. j+1
            seg = line[..., None] * self.q + j                            # (B, K*T, 4)
        rows = torch.arange(b, device=plans.device)[:, None, None]
        a, e = self.a[rows, seg], self.b[rows, seg]                       # (B, K*T, 2C, 2)
        d = point_segment_distance(flat[:, :, None], a, e).amin(dim=-1)
        d = torch.where(self.has_lane[:, None], d, torch.full_like(d, _BIG))
        return d.reshape(b, k, t)

    def __call__(self, plans: Tensor) -> Tensor:
        plans = plans[:, :, self.stride - 1::self.stride]                 # (B, K, T', 2)
        excess = (self.distance(plans) - self.half_width).clamp(min=0)
        excess = excess * (self.covered(plans) & self.has_lane[:, None, None])
        return excess.square().sum(dim=-1) * (DT * self.stride)


def goal_steps(num_goal_points: int) -> tuple[int, ...]:
    """Future-step indices of the goal points: 5 route points at +1..+5 s, or the +8 s
    endpoint (the store's default goal offsets)."""
    if num_goal_points == 5:
        return (9, 19, 29, 39, 49)
    if num_goal_points == 1:
        return (79,)
    raise ValueError(f"no goal times for {num_goal_points} goal points")


class RouteCost:
    """Adherence to the planner's goal input: sum over valid goal points of
    relu(|x(t_g) - g| - tolerance)^2."""

    def __init__(self, scene: Mapping[str, Tensor], tolerance_m: float = 0.5) -> None:
        self.goal = scene["goal"]                                         # (B, G, 2)
        self.valid = scene["goal_valid"]                                  # (B, G)
        self.steps = list(goal_steps(self.goal.shape[1]))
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
    :func:`travel_direction`."""
    v0 = history[:, -1, 4:6]                                              # (B, 2)
    prev = torch.where(history_valid[:, -2:-1], history[:, -2, 0:2], -v0 * DT)
    start = torch.stack([prev, torch.zeros_like(v0)], dim=1)              # (B, 2, 2)
    path = torch.cat([start[:, None].expand(-1, plans.shape[1], -1, -1), plans], dim=2)
    vel = path.diff(dim=2) / DT                                           # (B, K, T+1, 2)
    acc = vel.diff(dim=2) / DT                                            # (B, K, T, 2)
    jerk = acc.diff(dim=2) / DT                                           # (B, K, T-1, 2)
    u = travel_direction(plans)
    lon = (acc * u).sum(-1)
    lat = acc[..., 1] * u[..., 0] - acc[..., 0] * u[..., 1]
    return lon, lat, (jerk.square().sum(-1) + 1e-12).sqrt()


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
