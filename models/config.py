"""Model and training configurations: the paper's (the default) and a named demo preset.

Everything is a frozen dataclass of plain values, so a configuration round-trips through
JSON (``to_dict`` / ``from_dict``), travels inside every checkpoint and enters the train
artifact's fingerprint.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields, replace
from typing import Any

MODELS = ("diffusion", "bc_mlp")
GOALS = ("route", "endpoint", "none")


@dataclass(frozen=True)
class ModelConfig:
    """The planner's architecture (defaults: the paper).

    Attributes:
        model: "diffusion" (latent diffusion, the paper's model) or "bc_mlp" (the
            deterministic behaviour-cloning baseline on the same StateEncoder).
        goal: the goal the model is conditioned on: "route" (5 points at +1..+5 s),
            "endpoint" (the +8 s position) or "none".
        goal_dropout: probability, per training sample, of replacing the goal token by the
            learned "no goal" embedding (so one model also runs without its goal).
        d_model, num_layers, num_heads, ff_dim, dropout: the StateEncoder's transformer.
        num_map_polylines: map tokens used, nearest first (0 = every polyline in the store).
        time_dim: sinusoidal timestep embedding size.
        denoiser_hidden, denoiser_layers: the MLP denoiser (Mish between layers).
        latent_dim: PCA latent size (must match the codec).
        num_train_timesteps: diffusion steps T of the cosine schedule.
        schedule_s: the cosine schedule's offset s (Nichol & Dhariwal).
        beta_min, beta_max: betas are clipped to [beta_min, beta_max].
        bc_hidden: hidden width of the BC-MLP head.
    """

    model: str = "diffusion"
    goal: str = "route"
    goal_dropout: float = 0.1
    d_model: int = 256
    num_layers: int = 2
    num_heads: int = 8
    ff_dim: int = 1024
    dropout: float = 0.1
    num_map_polylines: int = 0
    time_dim: int = 128
    denoiser_hidden: int = 512
    denoiser_layers: int = 3
    latent_dim: int = 16
    num_train_timesteps: int = 500
    schedule_s: float = 0.008
    beta_min: float = 0.0
    beta_max: float = 0.999
    bc_hidden: int = 512

    def __post_init__(self) -> None:
        if self.model not in MODELS:
            raise ValueError(f"model must be one of {MODELS}, got {self.model!r}")
        if self.goal not in GOALS:
            raise ValueError(f"goal must be one of {GOALS}, got {self.goal!r}")
        if not 0.0 <= self.goal_dropout <= 1.0:
            raise ValueError(f"goal_dropout must be in [0, 1], got {self.goal_dropout}")
        if self.d_model % self.num_heads:
            raise ValueError(f"d_model {self.d_model} is not a multiple of num_heads "
                             f"{self.num_heads}")

    @property
    def denoiser_input_dim(self) -> int:
        """z_t + t_emb + scene: 16 + 128 + 256 = 400 for the paper (its text says 390)."""
        return self.latent_dim + self.time_dim + self.d_model

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ModelConfig:
        return cls(**_known(cls, d))


@dataclass(frozen=True)
class TrainConfig:
    """The optimisation (defaults: the paper).

    Attributes:
        steps: optimiser steps.
        batch_size: samples per step.
        lr, weight_decay: AdamW.
        restart_period: T_0 of CosineAnnealingWarmRestarts (steps); eta_min its floor.
        grad_clip_norm: gradients are clipped to this global L2 norm.
        checkpoint_every: steps between full-state checkpoints (resume points).
        val_every: steps between validation losses (also at the last step).
        val_samples: validation samples in the fixed validation set (0 = the whole split).
        log_every: steps between metric lines.
        seed: model initialisation, data order, noise, dropout.
        precision: "fp32", or "bf16" (forward and loss under torch.autocast with bfloat16:
            about 2x faster on CPUs with AMX / AVX512-BF16 and on recent GPUs; slower where
            bfloat16 is emulated).
    """

    steps: int = 300_000
    batch_size: int = 256
    lr: float = 1e-4
    weight_decay: float = 1e-4
    restart_period: int = 100_000
    eta_min: float = 1e-7
    grad_clip_norm: float = 1.0
    checkpoint_every: int = 5_000
    val_every: int = 5_000
    val_samples: int = 2048
    log_every: int = 100
    seed: int = 0
    precision: str = "fp32"

    def __post_init__(self) -> None:
        if self.precision not in ("fp32", "bf16"):
            raise ValueError(f"precision must be 'fp32' or 'bf16', got {self.precision!r}")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TrainConfig:
        return cls(**_known(cls, d))


def _known(cls: type, d: dict[str, Any]) -> dict[str, Any]:
    names = {f.name for f in fields(cls)}
    unknown = sorted(set(d) - names)
    if unknown:
        raise ValueError(f"unknown {cls.__name__} key(s): {', '.join(unknown)}")
    return dict(d)


PRESETS = ("paper", "demo")


def preset(name: str, model: str = "diffusion", goal: str = "route",
           goal_dropout: float = 0.1) -> tuple[ModelConfig, TrainConfig]:
    """The named configuration: "paper" (the paper's architecture and optimisation) or
    "demo" (a small encoder, 16 map tokens, a 256-wide denoiser and 3000 steps at batch 128
    with lr 1e-3 in one cosine cycle: learns the demo's synthetic data in minutes on 2 CPU
    cores)."""
    base = ModelConfig(model=model, goal=goal, goal_dropout=goal_dropout)
    if name == "paper":
        return base, TrainConfig()
    if name == "demo":
        m = replace(base, d_model=64, num_heads=4, ff_dim=256, num_map_polylines=16,
                    time_dim=64, denoiser_hidden=256, bc_hidden=256)
        t = TrainConfig(steps=3000, batch_size=128, lr=1e-3, restart_period=3000,
                        eta_min=1e-5, checkpoint_every=500, val_every=500, val_samples=1024,
                        log_every=100)
        return m, t
    raise ValueError(f"unknown preset {name!r}; known: {', '.join(PRESETS)}")
