"""Model and training configurations: the dataclass defaults are the paper's; the named presets
("tuned", the pipeline's default, "paper", "demo", "demo_paper") are built by :func:`preset`.

Everything is a frozen dataclass of plain values, so a configuration round-trips through
JSON (``to_dict`` / ``from_dict``), travels inside every checkpoint and enters the train
artifact's fingerprint.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields, replace
from typing import Any

MODELS = ("diffusion", "bc_mlp")
GOALS = ("route", "endpoint", "none")
PREDICTIONS = ("epsilon", "v", "x0")
PRECISIONS = ("auto", "fp32", "bf16")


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
        prediction: what the denoiser predicts: "epsilon" (the noise: the paper's), "v"
            (v = sqrt(alpha_bar) eps - sqrt(1 - alpha_bar) z0, Salimans & Ho 2022: z0 stays
            finite at t = T - 1, where alpha_bar ~ 1e-8) or "x0" (z0 itself).
        latent_scale: the model diffuses latent_scale * z_norm (and the sampler clips to
            +-latent_scale; LDM's scale factor): z_norm's per-component min/max scaling
            leaves a std of ~0.15-0.46, so at 1 the signal-to-noise ratio of every t is 5-45x
            below the schedule's design (unit-variance data).
        metre_weighting: p in [0, 1]: the loss weighs latent component k by
            metres_per_unit_k ** (2 p) (normalised to mean 1; the codec's metres_per_unit).
            0 = uniform (the paper); 1 = the squared error in metres of the decoded
            trajectory: z_norm is whitened, so a unit of its first component is worth tens of
            metres and of its last centimetres.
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
    prediction: str = "epsilon"
    latent_scale: float = 1.0
    metre_weighting: float = 0.0

    def __post_init__(self) -> None:
        if not 0.0 <= self.metre_weighting <= 1.0:
            raise ValueError(f"metre_weighting must be in [0, 1], got {self.metre_weighting}")
        if not self.latent_scale > 0:
            raise ValueError(f"latent_scale must be > 0, got {self.latent_scale}")
        if self.prediction not in PREDICTIONS:
            raise ValueError(f"prediction must be one of {PREDICTIONS}, got {self.prediction!r}")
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
        precision: "auto" (bf16 on a CUDA device that supports it, else fp32), "fp32", or
            "bf16" (forward and loss under torch.autocast with bfloat16: about 2x faster on
            CPUs with AMX / AVX512-BF16 and on recent GPUs; slower where bfloat16 is
            emulated).
        ema_decay: decay of the exponential moving average of the weights (0 = no EMA);
            warmed up as min(ema_decay, (1 + n) / (10 + n)) after n updates. With EMA the
            validation loss, best.pt and every inference use the averaged weights.
        noise_draws: (t, noise) draws per encoded scene and step: the encoder (most of a
            step's cost) runs once per scene, the denoiser on M draws.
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
    precision: str = "auto"
    ema_decay: float = 0.0
    noise_draws: int = 1

    def __post_init__(self) -> None:
        if self.precision not in PRECISIONS:
            raise ValueError(f"precision must be one of {PRECISIONS}, got {self.precision!r}")
        if not 0.0 <= self.ema_decay < 1.0:
            raise ValueError(f"ema_decay must be in [0, 1), got {self.ema_decay}")
        if self.noise_draws < 1:
            raise ValueError(f"noise_draws must be >= 1, got {self.noise_draws}")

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


PRESETS = ("tuned", "paper", "demo", "demo_paper")

# The method levers picked on the validation split of the demo chain (README, "The planner
# study"); "paper" and "demo_paper" keep the paper's method: epsilon, no EMA, one draw.
TUNED_METHOD = {"prediction": "v", "latent_scale": 5.0, "metre_weighting": 0.0,
                "ema_decay": 0.999, "noise_draws": 4}
PAPER_METHOD = {"prediction": "epsilon", "latent_scale": 1.0, "metre_weighting": 0.0,
                "ema_decay": 0.0, "noise_draws": 1}


def preset(name: str, model: str = "diffusion", goal: str = "route",
           goal_dropout: float = 0.1) -> tuple[ModelConfig, TrainConfig]:
    """The named configuration.

    "paper": the paper's architecture and optimisation, its method exactly (epsilon
    prediction, no EMA). "tuned": the same architecture and optimisation with the method
    levers validation picked (TUNED_METHOD). "demo": a small encoder, 16 map tokens, a
    256-wide denoiser, lr 1e-3 in one cosine cycle and the tuned levers: learns the demo's
    synthetic data in minutes on 2 CPU cores. "demo_paper": the demo's size with the paper's
    method.
    """
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; known: {', '.join(PRESETS)}")
    method = PAPER_METHOD if name in ("paper", "demo_paper") else TUNED_METHOD
    diffusion_only = ("prediction", "latent_scale", "metre_weighting")
    base = ModelConfig(model=model, goal=goal, goal_dropout=goal_dropout,
                       **({k: method[k] for k in diffusion_only} if model == "diffusion" else {}))
    train = TrainConfig(ema_decay=method["ema_decay"], noise_draws=method["noise_draws"])
    if name in ("paper", "tuned"):
        return base, train
    m = replace(base, d_model=64, num_heads=4, ff_dim=256, num_map_polylines=16,
                time_dim=64, denoiser_hidden=256, bc_hidden=256)
    t = replace(train, steps=DEMO_STEPS, batch_size=128, lr=1e-3, restart_period=DEMO_STEPS,
                eta_min=1e-5, checkpoint_every=500, val_every=500, val_samples=1024,
                log_every=100)
    return m, t


DEMO_STEPS = 3000
