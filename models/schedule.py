"""The cosine noise schedule (Nichol & Dhariwal 2021) as a module of buffers.

    alpha_bar(t) = f(t) / f(0),  f(t) = cos^2(((t / T) + s) / (1 + s) * pi / 2)
    beta_t = clip(1 - alpha_bar(t + 1) / alpha_bar(t), beta_min, beta_max),  t = 0 .. T-1

and alphas_cumprod is recomputed from the clipped betas, so that the two always agree.
Timestep t = 0 is the least noisy. Registered as buffers: they follow `.to(device)` and are
saved in the state dict.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn


def cosine_betas(num_timesteps: int, s: float = 0.008, beta_min: float = 0.0,
                 beta_max: float = 0.999) -> Tensor:
    """(T,) float64 betas of the cosine schedule, clipped to [beta_min, beta_max]."""
    steps = torch.arange(num_timesteps + 1, dtype=torch.float64) / num_timesteps
    f = torch.cos((steps + s) / (1 + s) * math.pi / 2) ** 2
    alpha_bar = f / f[0]
    betas = 1 - alpha_bar[1:] / alpha_bar[:-1]
    return betas.clamp(beta_min, beta_max)


class NoiseSchedule(nn.Module):
    """Buffers (T,) float32: betas, alphas_cumprod, sqrt_alphas_cumprod,
    sqrt_one_minus_alphas_cumprod."""

    betas: Tensor
    alphas_cumprod: Tensor
    sqrt_alphas_cumprod: Tensor
    sqrt_one_minus_alphas_cumprod: Tensor

    def __init__(self, num_timesteps: int = 500, s: float = 0.008, beta_min: float = 0.0,
                 beta_max: float = 0.999) -> None:
        super().__init__()
        betas = cosine_betas(num_timesteps, s, beta_min, beta_max)
        alphas_cumprod = torch.cumprod(1 - betas, dim=0)
        self.num_timesteps = num_timesteps
        self.register_buffer("betas", betas.float())
        self.register_buffer("alphas_cumprod", alphas_cumprod.float())
        self.register_buffer("sqrt_alphas_cumprod", alphas_cumprod.sqrt().float())
        self.register_buffer("sqrt_one_minus_alphas_cumprod", (1 - alphas_cumprod).sqrt().float())

    def add_noise(self, z0: Tensor, noise: Tensor, t: Tensor) -> Tensor:
        """q(z_t | z_0): sqrt(alpha_bar_t) z0 + sqrt(1 - alpha_bar_t) noise; z0 (B, D), t (B,)."""
        a = self.sqrt_alphas_cumprod[t].unsqueeze(-1)
        b = self.sqrt_one_minus_alphas_cumprod[t].unsqueeze(-1)
        return a * z0 + b * noise
