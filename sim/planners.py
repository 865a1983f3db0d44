"""The planners the simulator runs, each a :data:`PlanFn`.

A planner maps the inputs of B scenes at one replan (samples as the store holds them, built
from the simulated state by ``sim.world``, stacked (B, ...)) to one plan per scene, (B, 80, 2)
positions at the next 80 steps in each sample's ego frame. Diffusion draws K plans and must
execute one, chosen without the logged future (:data:`SELECTION_RULES`):

- ``cost``: the plan of lowest no-oracle guidance cost (collision with the agents extrapolated
  at constant velocity, off-road, comfort: ``models.guidance``, the costs that read no logged
  future), as Diffusion-ES selects by its reward;
- ``medoid``: the plan of smallest mean distance to the other K - 1 (the mode of the draw).

:func:`with_safety_stop` wraps any planner in a **safety stop** (:class:`SafetyStop`): where
the plan it returns brings the ego's box into contact with an agent ahead that it follows or
that stands, extrapolated at constant velocity from the replan step (what the costs assume),
within `horizon_s`, the plan keeps its path but is re-timed to brake at a constant
deceleration to a stop `buffer_m` before its last point short of the contact (at most
`max_decel`; never faster along the path than the plan). It reads only the planner's own
input (the agents' current states).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, replace

import numpy as np
import torch

from features.config import STEP_S, FeatureConfig
from features.schema import AGENT_CHANNELS, EGO_CHANNELS
from models.baselines import constant_velocity_from_history
from models.geometry import boxes_overlap, step_direction
from models.guidance import GuidanceConfig, goal_steps, total_cost
from models.inputs import scene_batch
from models.networks import BCMLP
from models.planner import Planner

PlanFn = Callable[[Mapping[str, np.ndarray], int], np.ndarray]
"""(samples (B, ...), replan index) -> plans (B, 80, 2), ego frame of each sample."""

SELECTION_RULES = ("cost", "medoid")
_AGENT = {name: AGENT_CHANNELS.index(name) for name in AGENT_CHANNELS}
_EGO_V = [EGO_CHANNELS.index("vx"), EGO_CHANNELS.index("vy")]


def log_replay(samples: Mapping[str, np.ndarray], replan: int) -> np.ndarray:
    """The expert: the logged future from the simulated pose (the sample's `future`; steps
    past the log's last valid one hold its last position)."""
    return samples["future"].astype(np.float64)


def constant_velocity(samples: Mapping[str, np.ndarray], replan: int) -> np.ndarray:
    """The simulated velocity at the replan step, held."""
    return constant_velocity_from_history(samples["ego_history"])


def bc_mlp(model: BCMLP, goal: str, num_map_polylines: int = 0,
           device: torch.device | str = "cpu") -> PlanFn:
    def plan(samples: Mapping[str, np.ndarray], replan: int) -> np.ndarray:
        batch = scene_batch(samples, slice(None), goal, num_map_polylines, device)
        with torch.no_grad():
            return model.predict(batch).cpu().double().numpy()
    return plan


def medoid(plans: np.ndarray) -> np.ndarray:
    """(B,) index of the plan (B, K, T, 2) of smallest mean distance to the others."""
    d = np.linalg.norm(plans[:, :, None] - plans[:, None], axis=-1).mean(axis=-1)  # (B, K, K)
    return d.sum(axis=-1).argmin(axis=-1)


def selection_costs(guidance: GuidanceConfig) -> GuidanceConfig:
    """The no-oracle costs of `guidance` (no route cost), at scale 1, to rank K plans."""
    return replace(guidance, route=0.0, scale=1.0)


def diffusion(planner: Planner, goal: str, features: FeatureConfig, k: int,
              num_steps: int | None, seed: int, select: str = "cost",
              noise_scale: float = 1.0, guidance: GuidanceConfig | None = None,
              ranking: GuidanceConfig = GuidanceConfig(), num_map_polylines: int = 0
              ) -> PlanFn:
    """K DDIM samples per scene (cost-guided with `guidance` when given), one executed by
    the rule `select`; `ranking`'s no-oracle costs rank them for the ``cost`` rule. The noise
    of replan r is seeded with seed + r (the same scene and replan: the same plans)."""
    if select not in SELECTION_RULES:
        raise ValueError(f"select: one of {SELECTION_RULES}, got {select!r}")
    goal_idx = goal_steps(goal, features)
    rank = selection_costs(ranking)

    def plan(samples: Mapping[str, np.ndarray], replan: int) -> np.ndarray:
        scene = scene_batch(samples, slice(None), goal, 0, planner.device)  # the costs' map
        p = num_map_polylines or scene["map"].shape[1]                      # the model's
        batch = {**scene, "map": scene["map"][:, :p].contiguous(),
                 "map_valid": scene["map_valid"][:, :p].contiguous()}
        terms, schedule = ((guidance.terms(scene, goal_idx), guidance.schedule)
                           if guidance is not None else ([], None))
        plans = planner.sample(batch, k=k, num_steps=num_steps, seed=seed + replan,
                               noise_scale=noise_scale, guidance=terms,
                               guidance_schedule=schedule)                  # (B, K, 80, 2)
        if select == "medoid":
            best = medoid(plans.cpu().double().numpy())
        else:
            with torch.no_grad():
                best = total_cost(rank.terms(scene, ()), plans).argmin(dim=-1).cpu().numpy()
        return plans.cpu().double().numpy()[np.arange(len(best)), best]
    return plan


@dataclass(frozen=True)
class SafetyStop:
    """The safety stop of :func:`with_safety_stop` (chosen on the demo's validation split,
    closed loop; see the README).

    Attributes:
        horizon_s: contacts predicted within this time after the replan trigger a stop.
        buffer_m: the stop is this far (along the path) before the point of contact.
        max_decel: the largest deceleration of the re-timed plan, m/s^2 (the bicycle's).
        lead_deg: only agents heading within this angle of the ego's direction of travel at
            the contact (a vehicle it follows) count, or
        standing_speed: agents slower than this (m/s), whatever their heading: an agent
            crossing the plan at speed is left to the planner (its constant-velocity
            future crosses the path of many a plan whose logged one does not).
        ego_length_m, ego_width_m: the ego's box (the guidance costs' defaults).
    """

    horizon_s: float = 3.0
    buffer_m: float = 2.0
    max_decel: float = 6.0
    lead_deg: float = 45.0
    standing_speed: float = 1.0
    ego_length_m: float = 4.8
    ego_width_m: float = 2.0

    def __post_init__(self) -> None:
        if self.horizon_s <= 0 or self.buffer_m < 0 or self.max_decel <= 0:
            raise ValueError("safety stop: horizon_s > 0, buffer_m >= 0, max_decel > 0 "
                             f"required, got {self}")


def first_contact(plans: np.ndarray, agents: np.ndarray, agents_valid: np.ndarray,
                  steps: int, config: SafetyStop = SafetyStop()) -> np.ndarray:
    """(B,) the first step index (0 = +0.1 s) within `steps` at which the ego's box on plans
    (B, T, 2) (heading: its direction of travel) overlaps the box of a valid agent (agents
    (B, A, 11) at the current step, moved at constant velocity, yaw held) that, at their
    first contact, is ahead of the ego (its centre) and heads within `config.lead_deg` of
    the ego's direction or is slower than `config.standing_speed`; `steps` where none
    does."""
    size = (config.ego_length_m, config.ego_width_m)
    p = torch.as_tensor(plans[:, :steps], dtype=torch.float64)          # (B, S, 2)
    ag = torch.as_tensor(agents, dtype=torch.float64)
    direction = step_direction(p)
    heading = torch.atan2(direction[..., 1], direction[..., 0])
    t = torch.arange(1, p.shape[1] + 1, dtype=torch.float64) * STEP_S
    xy = (ag[..., [_AGENT["x"], _AGENT["y"]]][:, :, None]
          + ag[..., [_AGENT["vx"], _AGENT["vy"]]][:, :, None] * t[:, None])  # (B, A, S, 2)
    yaw = torch.atan2(ag[..., _AGENT["sin_yaw"]], ag[..., _AGENT["cos_yaw"]])[..., None]
    size_a = ag[..., [_AGENT["length"], _AGENT["width"]]][:, :, None]
    overlap = boxes_overlap(p[:, None], heading[:, None], torch.tensor(size, dtype=p.dtype),
                            xy, yaw, size_a)                                # (B, A, S)
    overlap &= torch.as_tensor(agents_valid).bool()[:, :, None]
    first = torch.where(overlap.any(-1), overlap.int().argmax(-1), steps)  # (B, A)
    # ahead of the ego at the first contact (an agent from behind may pass through it later)
    at = first.clamp(max=p.shape[1] - 1)
    rel = xy.gather(2, at[..., None, None].expand(-1, -1, 1, 2))[:, :, 0] \
        - p.gather(1, at[..., None].expand(-1, -1, 2))
    towards = direction.gather(1, at[..., None].expand(-1, -1, 2))          # (B, A, 2)
    along = (rel * towards).sum(-1)
    turn = yaw[..., 0] - torch.atan2(towards[..., 1], towards[..., 0])
    lead = torch.cos(turn) >= math.cos(math.radians(config.lead_deg))
    standing = torch.linalg.vector_norm(ag[..., [_AGENT["vx"], _AGENT["vy"]]], dim=-1) \
        < config.standing_speed
    return torch.where((along > 0) & (lead | standing), first, steps).amin(-1).numpy()


def stop_before(plan: np.ndarray, speed: float, stop_m: float, max_decel: float
                ) -> np.ndarray:
    """plan (T, 2) re-timed along its own path (the origin first) to brake from `speed` at
    the constant deceleration that stops it after `stop_m` of path (at most `max_decel`,
    so it may stop later), never ahead of the plan's own arc length at any step."""
    path = np.concatenate([np.zeros((1, 2)), plan])
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))])
    decel = min(speed ** 2 / (2 * stop_m), max_decel) if stop_m > 0 else max_decel
    t_stop = speed / decel if decel > 0 else 0.0                  # a standing ego stays
    t = np.minimum(np.arange(1, len(plan) + 1) * STEP_S, t_stop)
    s = np.minimum(arc[1:], speed * t - 0.5 * decel * t ** 2)
    return np.stack([np.interp(s, arc, path[:, 0]), np.interp(s, arc, path[:, 1])], axis=-1)


def safety_stop(samples: Mapping[str, np.ndarray], plans: np.ndarray,
                config: SafetyStop = SafetyStop()) -> tuple[np.ndarray, np.ndarray]:
    """(plans (B, T, 2), stopped (B,) bool): each plan that comes into contact with an agent
    ahead within the horizon re-timed to stop `buffer_m` before its last point short of the
    contact (the module docstring); the others unchanged."""
    steps = min(int(round(config.horizon_s / STEP_S)), plans.shape[1])
    contact = first_contact(plans, samples["agents"], samples["agents_valid"], steps, config)
    speed = np.linalg.norm(samples["ego_history"][:, -1, _EGO_V].astype(np.float64), axis=-1)
    out = plans.astype(np.float64, copy=True)
    stopped = contact < steps
    for i in np.flatnonzero(stopped):
        path = np.concatenate([np.zeros((1, 2)), plans[i]])
        # the path length to the plan's last point before the contact
        reach = np.linalg.norm(np.diff(path[:contact[i] + 1], axis=0), axis=1).sum()
        out[i] = stop_before(plans[i], float(speed[i]), reach - config.buffer_m,
                             config.max_decel)
    return out, stopped


def with_safety_stop(plan: PlanFn, config: SafetyStop = SafetyStop()) -> PlanFn:
    """`plan` whose plans go through :func:`safety_stop`."""
    def stopped(samples: Mapping[str, np.ndarray], replan: int) -> np.ndarray:
        return safety_stop(samples, plan(samples, replan), config)[0]
    return stopped
