"""The planners the simulator runs, each a :data:`PlanFn`.

A planner maps the inputs of B scenes at one replan (samples as the store holds them, built
from the simulated state by ``sim.world``, stacked (B, ...)) to one plan per scene, (B, 80, 2)
positions at the next 80 steps in each sample's ego frame. Diffusion draws K plans and must
execute one, chosen without the logged future (:data:`SELECTION_RULES`):

- ``cost``: the plan of lowest no-oracle guidance cost (collision with the agents extrapolated
  at constant velocity, off-road, comfort: ``models.guidance``, the costs that read no logged
  future), as Diffusion-ES selects by its reward;
- ``medoid``: the plan of smallest mean distance to the other K - 1 (the mode of the draw).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import replace

import numpy as np
import torch

from features.config import FeatureConfig
from models.baselines import constant_velocity_from_history
from models.guidance import GuidanceConfig, goal_steps, total_cost
from models.inputs import scene_batch
from models.networks import BCMLP
from models.planner import Planner

PlanFn = Callable[[Mapping[str, np.ndarray], int], np.ndarray]
"""(samples (B, ...), replan index) -> plans (B, 80, 2), ego frame of each sample."""

SELECTION_RULES = ("cost", "medoid")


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
