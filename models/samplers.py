"""DDIM and DDPM samplers with a diffusers-like interface: a typed config, ``set_timesteps``
and ``step``.

    sampler = DDIMSampler(model.schedule.alphas_cumprod, DDIMConfig(eta=0.0))
    sampler.set_timesteps(100)
    for t in sampler.timesteps:                 # descending, e.g. 499, 494, ..., 4
        z = sampler.step(eps_model(z, t), int(t), z, generator)

Timestep spacing "trailing" (the default): N steps evenly spaced from T - 1 down, i.e.
round(T - i T / N) - 1 for i = 0 .. N-1, so the first step starts at the fully noised end and
N = T visits every timestep (the DDPM order). "leading" is diffusers' older default,
i * (T // N) reversed. The coefficients are computed in float64 from alphas_cumprod.

``prediction`` says what the model outputs: "epsilon" (the noise), "v" (sqrt(alpha_bar) eps -
sqrt(1 - alpha_bar) z0) or "x0"; every step turns it into the pair (z0, eps) first. With
epsilon, z0 = (z_t - sqrt(1 - alpha_bar) eps) / sqrt(alpha_bar) divides the model's error by
sqrt(alpha_bar) ~ 1e-4 at t = T - 1 of the cosine schedule (T = 500): only clipping keeps it
finite. With v or x0, z0 is a bounded function of the output at every t.

``step(..., guide=f)`` replaces the predicted z0 by f(z0) (after clipping, clipped again) and
makes eps consistent with it, so the step goes from z_t towards the guided z0 (cost guidance,
see `models.guidance`); without `guide` the step is unchanged.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from models.config import PREDICTIONS

SPACINGS = ("trailing", "leading")
Guide = Callable[[Tensor], Tensor]


@dataclass(frozen=True)
class DDIMConfig:
    """eta: 0 = deterministic DDIM, 1 = DDPM-like stochasticity. clip_sample: clip the
    predicted z0 to [-clip_range, clip_range] (z_norm lies in [-1, 1] on training data)."""

    eta: float = 0.0
    clip_sample: bool = True
    clip_range: float = 1.0
    timestep_spacing: str = "trailing"
    prediction: str = "epsilon"

    def __post_init__(self) -> None:
        if self.prediction not in PREDICTIONS:
            raise ValueError(f"prediction must be one of {PREDICTIONS}")
        if self.timestep_spacing not in SPACINGS:
            raise ValueError(f"timestep_spacing must be one of {SPACINGS}")
        if self.eta < 0:
            raise ValueError(f"eta must be >= 0, got {self.eta}")


@dataclass(frozen=True)
class DDPMConfig:
    clip_sample: bool = True
    clip_range: float = 1.0
    prediction: str = "epsilon"

    def __post_init__(self) -> None:
        if self.prediction not in PREDICTIONS:
            raise ValueError(f"prediction must be one of {PREDICTIONS}")


def _noise(sample: Tensor, generator: torch.Generator | None) -> Tensor:
    return torch.randn(sample.shape, generator=generator, dtype=sample.dtype,
                       device=sample.device)


class _Sampler:
    def __init__(self, alphas_cumprod: Tensor) -> None:
        self.alphas_cumprod = alphas_cumprod.detach().double().cpu()
        self.num_train_timesteps = len(self.alphas_cumprod)
        self.timesteps = torch.arange(self.num_train_timesteps - 1, -1, -1)
        self._prev: dict[int, int] = {}

    def _alpha_bars(self, timestep: int) -> tuple[float, float]:
        prev = self._prev[int(timestep)]
        ab_prev = float(self.alphas_cumprod[prev]) if prev >= 0 else 1.0
        return float(self.alphas_cumprod[int(timestep)]), ab_prev

    def _set(self, timesteps: np.ndarray) -> None:
        self.timesteps = torch.from_numpy(timesteps.astype(np.int64))
        ts = [int(t) for t in timesteps]
        self._prev = dict(zip(ts, ts[1:] + [-1]))

    def _predict_z0(self, output: Tensor, t_ab: float, sample: Tensor, prediction: str,
                    clip: bool, clip_range: float, guide: Guide | None = None
                    ) -> tuple[Tensor, Tensor]:
        """(z0, eps) from the model output; eps is made consistent with a clipped or guided
        z0."""
        a, b = t_ab ** 0.5, (1 - t_ab) ** 0.5
        if prediction == "epsilon":
            z0, eps = (sample - b * output) / a, output
        elif prediction == "v":
            z0, eps = a * sample - b * output, b * sample + a * output
        else:
            z0 = output
            eps = (sample - a * z0) / b
        if clip:
            z0 = z0.clamp(-clip_range, clip_range)
            eps = (sample - a * z0) / b
        if guide is not None:
            z0 = guide(z0)
            if clip:
                z0 = z0.clamp(-clip_range, clip_range)
            eps = (sample - a * z0) / b
        return z0, eps


class DDIMSampler(_Sampler):
    """DDIM (Song et al. 2021) over a subset of N of the T training timesteps."""

    def __init__(self, alphas_cumprod: Tensor, config: DDIMConfig = DDIMConfig()) -> None:
        super().__init__(alphas_cumprod)
        self.config = config
        self.set_timesteps(self.num_train_timesteps)

    def set_timesteps(self, num_inference_steps: int | None = None) -> None:
        """N evenly spaced timesteps (None: all T)."""
        t = self.num_train_timesteps
        n = t if num_inference_steps is None else int(num_inference_steps)
        if not 1 <= n <= t:
            raise ValueError(f"num_inference_steps must be in [1, {t}], got {n}")
        if self.config.timestep_spacing == "trailing":
            # [:n]: with a float step, arange can return an (n+1)-th value near 0
            steps = np.round(np.arange(t, 0, -t / n)[:n]).astype(np.int64) - 1
        else:
            steps = (np.arange(n) * (t // n))[::-1]
        self._set(steps)

    def step(self, model_output: Tensor, timestep: int, sample: Tensor,
             generator: torch.Generator | None = None, guide: Guide | None = None) -> Tensor:
        """z_{t_prev} from z_t = sample and the model's output (noise, v or z0); `guide`
        maps the predicted z0 to the guided one."""
        c = self.config
        ab, ab_prev = self._alpha_bars(timestep)
        z0, eps = self._predict_z0(model_output, ab, sample, c.prediction, c.clip_sample,
                                   c.clip_range, guide)
        sigma = c.eta * ((1 - ab_prev) / (1 - ab) * (1 - ab / ab_prev)) ** 0.5
        direction = max(1 - ab_prev - sigma ** 2, 0.0) ** 0.5 * eps
        prev = ab_prev ** 0.5 * z0 + direction
        if sigma > 0:
            prev = prev + sigma * _noise(sample, generator)
        return prev


class DDPMSampler(_Sampler):
    """Ancestral DDPM sampling (Ho et al. 2020) over all T timesteps, posterior variance
    beta_tilde_t = (1 - alpha_bar_{t-1}) / (1 - alpha_bar_t) beta_t."""

    def __init__(self, alphas_cumprod: Tensor, config: DDPMConfig = DDPMConfig()) -> None:
        super().__init__(alphas_cumprod)
        self.config = config
        self.set_timesteps(self.num_train_timesteps)

    def set_timesteps(self, num_inference_steps: int | None = None) -> None:
        t = self.num_train_timesteps
        if num_inference_steps not in (None, t):
            raise ValueError(f"DDPM runs all {t} timesteps, got {num_inference_steps}")
        self._set(np.arange(t - 1, -1, -1))

    def step(self, model_output: Tensor, timestep: int, sample: Tensor,
             generator: torch.Generator | None = None, guide: Guide | None = None) -> Tensor:
        c = self.config
        ab, ab_prev = self._alpha_bars(timestep)
        beta = 1 - ab / ab_prev
        z0, _ = self._predict_z0(model_output, ab, sample, c.prediction, c.clip_sample,
                                 c.clip_range, guide)
        mean = (ab_prev ** 0.5 * beta / (1 - ab)) * z0 \
            + ((1 - beta) ** 0.5 * (1 - ab_prev) / (1 - ab)) * sample
        if int(timestep) == 0:
            return mean
        variance = (1 - ab_prev) / (1 - ab) * beta
        return mean + variance ** 0.5 * _noise(sample, generator)


def make_sampler(name: str, alphas_cumprod: Tensor, eta: float = 0.0,
                 clip_sample: bool = True, prediction: str = "epsilon",
                 clip_range: float = 1.0) -> DDIMSampler | DDPMSampler:
    """"ddim" or "ddpm", for a model that outputs `prediction`."""
    if name == "ddim":
        return DDIMSampler(alphas_cumprod, DDIMConfig(eta=eta, clip_sample=clip_sample,
                                                      clip_range=clip_range,
                                                      prediction=prediction))
    if name == "ddpm":
        return DDPMSampler(alphas_cumprod, DDPMConfig(clip_sample=clip_sample,
                                                      clip_range=clip_range,
                                                      prediction=prediction))
    raise ValueError(f"sampler must be 'ddim' or 'ddpm', got {name!r}")
