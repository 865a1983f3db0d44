"""The trainable models: the latent diffusion planner and the BC-MLP baseline.

Both share the StateEncoder. :class:`LatentDiffusion` learns to predict the noise added to a
trajectory's 16-d z_norm latent (loss: MSE between true and predicted noise; or v, or z0:
``ModelConfig.prediction``);
:class:`BCMLP` regresses the isotropically normalised future (80 x 2 in [-1, 1]) directly.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from models.config import ModelConfig
from models.denoiser import MLPDenoiser, SinusoidalTimeEmbedding
from models.encoder import StateEncoder
from models.schedule import NoiseSchedule

FUTURE_STEPS = 80


@dataclass(frozen=True)
class InputShapes:
    """Per-sample input sizes the encoder is built for (from the sample store)."""

    map_points: int = 10
    map_channels: int = 17
    agent_channels: int = 11
    ego_channels: int = 6

    def goal_points(self, goal: str) -> int:
        return 5 if goal == "route" else 1


def _encoder(config: ModelConfig, shapes: InputShapes,
             stats: Mapping[str, np.ndarray] | None) -> StateEncoder:
    return StateEncoder(config, shapes.map_points, shapes.map_channels, shapes.agent_channels,
                        shapes.ego_channels, shapes.goal_points(config.goal), stats)


class LatentDiffusion(nn.Module):
    """StateEncoder + sinusoidal time embedding + MLP denoiser + cosine schedule buffers.

    ``metres_per_unit`` (k,): the codec's metres per unit of each z_norm component; with
    ``config.metre_weighting`` p > 0 the loss weighs component k by its (2p)-th power
    (normalised to mean 1). A training-time buffer, not saved: the codec travels with every
    checkpoint and the train stage rebuilds the weights from it.
    """

    loss_weights: Tensor

    def __init__(self, config: ModelConfig, shapes: InputShapes = InputShapes(),
                 stats: Mapping[str, np.ndarray] | None = None,
                 metres_per_unit: np.ndarray | None = None) -> None:
        super().__init__()
        self.config = config
        self.encoder = _encoder(config, shapes, stats)
        self.time_embedding = SinusoidalTimeEmbedding(config.time_dim)
        self.denoiser = MLPDenoiser(config.latent_dim, config.time_dim, config.d_model,
                                    config.denoiser_hidden, config.denoiser_layers)
        self.schedule = NoiseSchedule(config.num_train_timesteps, config.schedule_s,
                                      config.beta_min, config.beta_max)
        scale = (np.ones(config.latent_dim) if metres_per_unit is None
                 else np.asarray(metres_per_unit, np.float64))
        w = scale ** (2 * config.metre_weighting)
        self.register_buffer("loss_weights", torch.from_numpy(w / w.mean()).float(),
                             persistent=False)

    def predict(self, z_t: Tensor, t: Tensor, scene: Tensor) -> Tensor:
        """z_t (B, 16), t (B,) int, scene (B, d_model) -> the denoiser's output (B, 16): the
        noise, v or z0, as config.prediction says."""
        return self.denoiser(z_t, self.time_embedding(t), scene)

    def target(self, z0: Tensor, noise: Tensor, t: Tensor) -> Tensor:
        """What the denoiser learns to output for (z0, noise, t); all (B, 16) but t (B,)."""
        p = self.config.prediction
        if p == "epsilon":
            return noise
        if p == "x0":
            return z0
        a = self.schedule.sqrt_alphas_cumprod[t].unsqueeze(-1)
        b = self.schedule.sqrt_one_minus_alphas_cumprod[t].unsqueeze(-1)
        return a * noise - b * z0

    def loss(self, batch: Mapping[str, Tensor], z0: Tensor, t: Tensor | None = None,
             noise: Tensor | None = None, drop_goal: Tensor | None = None,
             noise_draws: int = 1) -> Tensor:
        """MSE between the target (config.prediction) and its prediction; t and noise are
        drawn when not given.

        Args:
            batch: scene batch; z0: (B, 16) z_norm latents of the futures.
            t: (B * M,) timesteps in [0, T); noise: (B * M, 16); row i * M + j is sample i's
                j-th draw.
            drop_goal: (B,) bool, samples trained with the no-goal embedding.
            noise_draws: M, (t, noise) draws per sample: the scene is encoded once.
        """
        scene = self.encoder(batch, drop_goal=drop_goal)
        z0 = z0 * self.config.latent_scale
        if noise_draws > 1:
            scene = scene.repeat_interleave(noise_draws, dim=0)
            z0 = z0.repeat_interleave(noise_draws, dim=0)
        b = z0.shape[0]
        if t is None:
            t = torch.randint(0, self.schedule.num_timesteps, (b,), device=z0.device)
        if noise is None:
            noise = torch.randn_like(z0)
        z_t = self.schedule.add_noise(z0, noise, t)
        err = (self.predict(z_t, t, scene) - self.target(z0, noise, t)) ** 2
        return (err * self.loss_weights).mean()


class BCMLP(nn.Module):
    """StateEncoder + MLP head -> the isotropically normalised future (B, 80, 2).

    Buffers iso_min / iso_max (the isotropic bounds, metres) turn the output into metres.
    """

    iso_min: Tensor
    iso_max: Tensor

    def __init__(self, config: ModelConfig, shapes: InputShapes = InputShapes(),
                 stats: Mapping[str, np.ndarray] | None = None,
                 isotropic_bounds: tuple[float, float] = (-1.0, 1.0)) -> None:
        super().__init__()
        self.config = config
        self.encoder = _encoder(config, shapes, stats)
        h = config.bc_hidden
        self.head = nn.Sequential(nn.Linear(config.d_model, h), nn.Mish(), nn.Linear(h, h),
                                  nn.Mish(), nn.Linear(h, FUTURE_STEPS * 2))
        self.register_buffer("iso_min", torch.tensor(float(isotropic_bounds[0])))
        self.register_buffer("iso_max", torch.tensor(float(isotropic_bounds[1])))

    def forward(self, batch: Mapping[str, Tensor], goal_mode: str = "use",
                drop_goal: Tensor | None = None) -> Tensor:
        """Normalised future (B, 80, 2)."""
        scene = self.encoder(batch, goal_mode=goal_mode, drop_goal=drop_goal)
        return self.head(scene).reshape(-1, FUTURE_STEPS, 2)

    def normalise(self, future_m: Tensor) -> Tensor:
        return 2 * (future_m - self.iso_min) / (self.iso_max - self.iso_min) - 1

    def predict(self, batch: Mapping[str, Tensor], goal_mode: str = "use") -> Tensor:
        """Future in metres (B, 80, 2)."""
        x = self.forward(batch, goal_mode)
        return (x + 1) / 2 * (self.iso_max - self.iso_min) + self.iso_min

    def loss(self, batch: Mapping[str, Tensor], future_m: Tensor, valid: Tensor,
             drop_goal: Tensor | None = None) -> Tensor:
        """MSE in the normalised space over valid steps; future_m (B, 80, 2), valid (B, 80)."""
        err = (self.forward(batch, drop_goal=drop_goal) - self.normalise(future_m)) ** 2
        w = valid.unsqueeze(-1).to(err.dtype).expand_as(err)
        return (err * w).sum() / w.sum().clamp_min(1.0)


def build_model(config: ModelConfig, shapes: InputShapes = InputShapes(),
                stats: Mapping[str, np.ndarray] | None = None,
                isotropic_bounds: tuple[float, float] = (-1.0, 1.0),
                metres_per_unit: np.ndarray | None = None) -> nn.Module:
    """The model named by config.model, with the input statistics as buffers (and, for
    diffusion, the codec's metres per latent unit for the loss weights)."""
    if config.model == "diffusion":
        return LatentDiffusion(config, shapes, stats, metres_per_unit)
    return BCMLP(config, shapes, stats, isotropic_bounds)


def parameter_count(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())
