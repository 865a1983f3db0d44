"""From sample-store arrays to the model's input tensors, and the input normaliser's statistics.

A scene batch is a dict of tensors (B = batch):

    ego_history (B, 11, 6)    ego_history_valid (B, 11)
    agents      (B, A, 11)    agents_valid      (B, A)
    map         (B, P, K, 17) map_valid         (B, P)
    goal        (B, G, 2)     goal_valid        (B, G)    G = 5 (route), 1 (endpoint, none)

The goal is the stored `goal_route` or `goal_endpoint` (the "none" goal keeps the endpoint's
shape; the model never reads it). Map polylines are stored nearest first, so keeping P map
tokens keeps the P nearest.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import torch
from torch import Tensor

SCENE_ARRAYS = ("ego_history", "ego_history_valid", "agents", "agents_valid", "map",
                "map_valid", "goal_route", "goal_route_valid", "goal_endpoint",
                "goal_endpoint_valid")
"""Arrays of the sample store the model reads (besides the target)."""

NORMALISED = ("ego_history", "agents", "map", "goal")


def goal_arrays(arrays: Mapping[str, np.ndarray], goal: str) -> tuple[np.ndarray, np.ndarray]:
    """(goal (N, G, 2), goal_valid (N, G)) for a goal kind, from store arrays."""
    if goal == "route":
        return arrays["goal_route"], arrays["goal_route_valid"]
    return arrays["goal_endpoint"][:, None, :], arrays["goal_endpoint_valid"][:, None]


def scene_batch(arrays: Mapping[str, np.ndarray], index: np.ndarray | slice, goal: str,
                num_map_polylines: int = 0, device: torch.device | str = "cpu"
                ) -> dict[str, Tensor]:
    """The scene batch of rows `index` of in-memory store arrays (see the module docstring).

    Args:
        arrays: store arrays (N, ...) as numpy (at least SCENE_ARRAYS).
        index: rows to take.
        goal: "route", "endpoint" or "none".
        num_map_polylines: keep the P nearest polylines (0 = all).
    """
    p = num_map_polylines or arrays["map"].shape[1]
    g, gv = goal_arrays(arrays, goal)
    out = {
        "ego_history": arrays["ego_history"][index],
        "ego_history_valid": arrays["ego_history_valid"][index],
        "agents": arrays["agents"][index],
        "agents_valid": arrays["agents_valid"][index],
        "map": arrays["map"][index, :p],
        "map_valid": arrays["map_valid"][index, :p],
        "goal": g[index],
        "goal_valid": gv[index],
    }
    return {k: torch.from_numpy(np.ascontiguousarray(v)).to(device) for k, v in out.items()}


def _masked_moments(values: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-channel mean and std (floored at 1e-3) of `values` (..., C) where `valid` (...)."""
    rows = values[valid].reshape(-1, values.shape[-1]).astype(np.float64)
    if len(rows) == 0:
        c = values.shape[-1]
        return np.zeros(c), np.ones(c)
    return rows.mean(axis=0), np.maximum(rows.std(axis=0), 1e-3)


def input_statistics(arrays: Mapping[str, np.ndarray], goal: str, num_map_polylines: int = 0,
                     max_samples: int = 50_000) -> dict[str, np.ndarray]:
    """Per-channel mean / std of the valid entries of each model input (training split).

    Uses the first `max_samples` samples. Returns "<name>_mean" / "<name>_std" (C,) float32
    for name in NORMALISED. Stored in the model (buffers), so they travel with checkpoints.
    """
    n = min(max_samples, arrays["ego_history"].shape[0])
    b = scene_batch(arrays, slice(0, n), goal, num_map_polylines)
    b = {k: v.numpy() for k, v in b.items()}
    pairs = {
        "ego_history": (b["ego_history"], b["ego_history_valid"]),
        "agents": (b["agents"], b["agents_valid"]),
        "map": (b["map"], np.broadcast_to(b["map_valid"][..., None], b["map"].shape[:-1])),
        "goal": (b["goal"], b["goal_valid"]),
    }
    stats = {}
    for name, (values, valid) in pairs.items():
        mean, std = _masked_moments(values, valid)
        stats[f"{name}_mean"] = mean.astype(np.float32)
        stats[f"{name}_std"] = std.astype(np.float32)
    return stats
