"""The timestep embedding and the conditional MLP denoiser.

    eps_hat = MLP(concat(z_t (16), t_emb (128), scene (256)))      400 -> 512 -> 512 -> 512 -> 16

with Mish between the layers. (The paper's text gives the input as 390; 16 + 128 + 256 = 400.)
At sampling time the scene does not change across denoising steps, and t is the same for the
whole batch, so :meth:`MLPDenoiser.condition` folds the scene and time parts of the first
layer into one bias per row, computed once per scene (and once per step for t).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn


class SinusoidalTimeEmbedding(nn.Module):
    """Integer timesteps (B,) -> (B, dim): [sin(t w_i), cos(t w_i)], w_i = 10000^(-i/(dim/2))."""

    freqs: Tensor

    def __init__(self, dim: int = 128) -> None:
        super().__init__()
        if dim % 2:
            raise ValueError(f"dim must be even, got {dim}")
        half = dim // 2
        freqs = torch.exp(-math.log(10000.0) * torch.arange(half, dtype=torch.float32) / half)
        self.register_buffer("freqs", freqs, persistent=False)
        self.dim = dim

    def forward(self, t: Tensor) -> Tensor:
        angles = t.float().unsqueeze(-1) * self.freqs
        return torch.cat([angles.sin(), angles.cos()], dim=-1)


class MLPDenoiser(nn.Module):
    """(z_t (B, D), t_emb (B, T_e), scene (B, S)) -> predicted noise (B, D)."""

    def __init__(self, latent_dim: int = 16, time_dim: int = 128, cond_dim: int = 256,
                 hidden: int = 512, num_layers: int = 3) -> None:
        super().__init__()
        self.dims = (latent_dim, time_dim, cond_dim)
        layers: list[nn.Module] = [nn.Linear(sum(self.dims), hidden), nn.Mish()]
        for _ in range(num_layers - 1):
            layers += [nn.Linear(hidden, hidden), nn.Mish()]
        layers.append(nn.Linear(hidden, latent_dim))
        self.net = nn.Sequential(*layers)

    def forward(self, z_t: Tensor, t_emb: Tensor, scene: Tensor) -> Tensor:
        return self.net(torch.cat([z_t, t_emb, scene], dim=-1))

    def condition(self, scene: Tensor) -> Tensor:
        """The scene's share of the first layer, (B, hidden): computed once per scene."""
        first: nn.Linear = self.net[0]
        d, te, _ = self.dims
        return scene @ first.weight[:, d + te:].T + first.bias

    def time_bias(self, t_emb: Tensor) -> Tensor:
        """The timestep's share of the first layer, (B or 1, hidden)."""
        d, te, _ = self.dims
        return t_emb @ self.net[0].weight[:, d:d + te].T

    def forward_conditioned(self, z_t: Tensor, bias: Tensor) -> Tensor:
        """Same as forward, given bias = condition(scene) + time_bias(t_emb).

        Mish is computed as x tanh(softplus(x)): the same function, about 2x faster on CPU
        than the fused F.mish kernel at these sizes (measured, torch 2.13).
        """
        d = self.dims[0]
        h = z_t @ self.net[0].weight[:, :d].T + bias
        for layer in self.net[1:]:
            h = h * torch.tanh(F.softplus(h)) if isinstance(layer, nn.Mish) else layer(h)
        return h
