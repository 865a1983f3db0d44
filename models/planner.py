"""The Planner: a trained latent diffusion model + a sampler + the trajectory codec.

    planner = Planner.from_checkpoint("artifacts/train/<fp>/best.pt")
    futures = planner.sample(batch, k=20, num_steps=100, seed=0)     # (B, 20, 80, 2) metres

Each scene is encoded once; its share of the denoiser's first layer is computed once; then
all K samples of all B scenes are denoised together as one (B*K, 16) batch. The output is in
metres in the ego frame (the codec's full inverse: latent de-normalisation, inverse PCA,
isotropic de-normalisation).

Two kinds of guidance: `cfg_weight` is classifier-free guidance on the goal; `guidance` is a
list of (cost, weight) of `models.guidance` whose gradient steers each guided step's predicted
z0 (the plan in metres through the codec's differentiable inverse).
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from functools import partial

import torch
from torch import Tensor

from latent.torch_codec import TorchTrajectoryCodec
from models.checkpoint import CheckpointError, load_checkpoint, restore_model
from models.guidance import GuidanceSchedule, Terms, total_cost
from models.networks import LatentDiffusion
from models.samplers import make_sampler


class Planner:
    """Samples K futures per scene from a LatentDiffusion model."""

    def __init__(self, model: LatentDiffusion, codec: TorchTrajectoryCodec,
                 sampler: str = "ddim", eta: float = 0.0, clip_sample: bool = True) -> None:
        self.model = model.eval()
        self.codec = codec
        self.sampler = make_sampler(sampler, model.schedule.alphas_cumprod, eta, clip_sample,
                                    model.config.prediction, model.config.latent_scale)

    @classmethod
    def from_checkpoint(cls, path: str | os.PathLike, device: torch.device | str = "cpu",
                        **sampler_options) -> Planner:
        payload = load_checkpoint(path)
        model, codec = restore_model(payload, device)
        if not isinstance(model, LatentDiffusion):
            raise CheckpointError(f"{path}: a {payload['model_config']['model']} checkpoint, "
                                  f"not a diffusion model")
        return cls(model, codec, **sampler_options)

    @property
    def device(self) -> torch.device:
        return self.model.schedule.betas.device

    @torch.no_grad()
    def sample_latents(self, batch: Mapping[str, Tensor], k: int = 20,
                       num_steps: int | None = 100, seed: int = 0, goal_mode: str = "use",
                       noise_scale: float = 1.0, cfg_weight: float = 0.0,
                       guidance: Terms = (), guidance_schedule: GuidanceSchedule | None = None
                       ) -> Tensor:
        """z_norm samples (B, K, 16); `goal_mode` "use", "drop" (the no-goal embedding) or
        "zero" (the goal embedding zeroed); num_steps None: all T (DDPM). Seeded: same batch and
        seed, same samples.

        noise_scale multiplies the initial noise z_T (a sampling temperature; 1 = the model's
        distribution). cfg_weight w > 0 is classifier-free guidance on the goal: the output is
        (1 + w) out(goal) - w out(no-goal embedding), which doubles the denoiser's cost.

        guidance: [(cost, weight)] (models.guidance, costs bound to these B scenes): on the
        guided steps of `guidance_schedule` the predicted z0 is moved down the gradient of
        sum_j w_j J_j(decode(z0)) before the sampler's step (see :meth:`_guide`). No terms, or
        all weights 0: exactly the unguided samples.
        """
        model = self.model
        scene = model.encoder(batch, goal_mode=goal_mode)                    # (B, d)
        b = scene.shape[0]
        cond = model.denoiser.condition(scene).repeat_interleave(k, dim=0)   # (B*K, hidden)
        if cfg_weight:
            free = model.encoder(batch, goal_mode="drop")
            cond = torch.cat([cond, model.denoiser.condition(free).repeat_interleave(k, dim=0)])
        terms = [(cost, w) for cost, w in guidance if w != 0]
        schedule = guidance_schedule or GuidanceSchedule()
        generator = torch.Generator(device=self.device).manual_seed(int(seed))
        z = torch.randn((b * k, model.config.latent_dim), generator=generator,
                        device=self.device) * noise_scale
        self.sampler.set_timesteps(num_steps)
        n = len(self.sampler.timesteps)
        for i, t in enumerate(self.sampler.timesteps):
            t_emb = model.time_embedding(t.reshape(1).to(self.device))          # (1, time_dim)
            bias = cond + model.denoiser.time_bias(t_emb)
            if cfg_weight:
                out_goal, out_free = model.denoiser.forward_conditioned(
                    torch.cat([z, z]), bias).chunk(2)
                out = (1 + cfg_weight) * out_goal - cfg_weight * out_free
            else:
                out = model.denoiser.forward_conditioned(z, bias)
            guide = (partial(self._guide, terms=terms, schedule=schedule, b=b, k=k)
                     if terms and schedule.active(i, n) else None)
            z = self.sampler.step(out, int(t), z, generator, guide)
        return (z / model.config.latent_scale).reshape(b, k, -1)

    def _guide(self, z0: Tensor, terms: Terms, schedule: GuidanceSchedule, b: int, k: int
               ) -> Tensor:
        """The guided z0 (B*K, 16), model units (latent_scale x z_norm).

        `inner_steps` times: g = grad_z0 sum_j w_j J_j(decode(z0 / latent_scale)), the step
        -step_size * g, scaled down per plan where it would move a waypoint farther than
        max_step_m (a trust region in metres).
        """
        scale = self.model.config.latent_scale
        with torch.enable_grad():
            for _ in range(schedule.inner_steps):
                z0 = z0.detach().requires_grad_(True)
                plans = self.codec.decode((z0 / scale).reshape(b, k, -1))   # (B, K, 80, 2)
                cost = total_cost(terms, plans).sum()
                (grad,) = torch.autograd.grad(cost, z0)
                step = -schedule.step_size * grad
                move = self.codec.decode_delta(step / scale).norm(dim=-1).amax(dim=-1)
                cap = (schedule.max_step_m / move.clamp(min=1e-12)).clamp(max=1.0)
                z0 = z0.detach() + step * cap[:, None].to(step.dtype)
        return z0.detach()

    @torch.no_grad()
    def sample(self, batch: Mapping[str, Tensor], k: int = 20, num_steps: int | None = 100,
               seed: int = 0, goal_mode: str = "use", noise_scale: float = 1.0,
               cfg_weight: float = 0.0, guidance: Terms = (),
               guidance_schedule: GuidanceSchedule | None = None) -> Tensor:
        """Futures in metres, ego frame, (B, K, 80, 2); arguments as :meth:`sample_latents`."""
        return self.codec.decode(self.sample_latents(batch, k, num_steps, seed, goal_mode,
                                                     noise_scale, cfg_weight, guidance,
                                                     guidance_schedule))
