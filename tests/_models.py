"""Small model configs and sample-store arrays shared by the models tests."""

from __future__ import annotations


import numpy as np
import torch

from models.config import ModelConfig
from models.encoder import StateEncoder
from models.inputs import input_statistics, scene_batch
from models.networks import InputShapes

TINY = ModelConfig(d_model=32, num_layers=2, num_heads=4, ff_dim=64, time_dim=16,
                   denoiser_hidden=64, bc_hidden=64)
A, P, K = 5, 6, 4          # agents, map polylines, points per polyline
SHAPES = InputShapes(map_points=K)


def store_arrays(n: int, seed: int = 0) -> dict[str, np.ndarray]:
    """Sample-store arrays (numpy, the store's names) with some invalid entries; the last
    agent and map slots are invalid in every sample (the encoder trims them)."""
    r = np.random.default_rng(seed)
    ego_valid = np.ones((n, 11), bool)
    ego_valid[::2, :3] = False                                   # a short history
    agents_valid = r.random((n, A)) < 0.6
    agents_valid[:, 0] = True
    agents_valid[:, -1] = False
    map_valid = r.random((n, P)) < 0.6
    map_valid[:, 0] = True
    map_valid[:, -1] = False
    route_valid = np.ones((n, 5), bool)
    route_valid[1::3, 3:] = False
    return {
        "ego_history": (r.normal(size=(n, 11, 6)) * [5, 2, 1, 1, 3, 0.5]).astype(np.float32),
        "ego_history_valid": ego_valid,
        "agents": (r.normal(size=(n, A, 11)) * 4 + 1).astype(np.float32),
        "agents_valid": agents_valid,
        "map": (r.normal(size=(n, P, K, 17)) * 3 - 1).astype(np.float32),
        "map_valid": map_valid,
        "goal_route": (r.normal(size=(n, 5, 2)) * 10 + 5).astype(np.float32),
        "goal_route_valid": route_valid,
        "goal_endpoint": (r.normal(size=(n, 2)) * 20).astype(np.float32),
        "goal_endpoint_valid": np.ones(n, bool),
    }


def encoder_for(config: ModelConfig, arrays: dict[str, np.ndarray], seed: int = 0
                ) -> StateEncoder:
    torch.manual_seed(seed)
    stats = input_statistics(arrays, config.goal)
    enc = StateEncoder(config, K, goal_points=SHAPES.goal_points(config.goal), stats=stats)
    return enc.eval()


@torch.no_grad()
def encode(enc: StateEncoder, arrays: dict[str, np.ndarray], **kw) -> torch.Tensor:
    return enc(scene_batch(arrays, slice(None), enc.config.goal), **kw)


# -- the cosine schedule ---------------------------------------------------------------------


def run_sampler(sampler, output, n: int, seed: int) -> torch.Tensor:
    """Sample n 2-d points with `sampler` from seeded float64 noise; output(x, t) is the
    model's output (noise, v or z0, as the sampler's config says)."""
    g = torch.Generator().manual_seed(seed)
    x = torch.randn((n, 2), generator=g, dtype=torch.float64)
    for t in sampler.timesteps:
        x = sampler.step(output(x, int(t)), int(t), x, g)
    return x
