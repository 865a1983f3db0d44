"""The planner-quality levers, by value: v / x0 prediction in the samplers (exact on an
analytic Gaussian target, well-posed at t = T - 1), the training targets and the M noise
draws per encoded scene, the latent scale, classifier-free goal guidance and the initial
noise scale, the EMA update, and the spread metrics.

CPU only, tiny models, seeded."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from latent.fit import fit_codec_arrays
from latent.synthetic import smooth_trajectories
from latent.torch_codec import TorchTrajectoryCodec
from models.config import ModelConfig, TrainConfig, preset
from models.inputs import input_statistics, scene_batch
from models.metrics import spread_metrics
from models.networks import LatentDiffusion
from models.planner import Planner
from models.samplers import DDIMConfig, DDIMSampler, DDPMConfig, DDPMSampler
from models.schedule import NoiseSchedule
from models.train import ema_update

from _models import SHAPES, TINY, run_sampler, store_arrays

pytestmark = pytest.mark.usefixtures("one_torch_thread")

ALPHAS = NoiseSchedule(500).alphas_cumprod
MU = torch.tensor([0.3, -0.5], dtype=torch.float64)
S = torch.tensor([0.5, 0.8], dtype=torch.float64)


def exact_output(prediction: str, alphas: torch.Tensor):
    """The exact model output for data x0 ~ N(MU, diag(S^2)) under each parameterisation,
    built from E[x0 | x_t] (no division by sqrt(alpha_bar))."""
    def output(x: torch.Tensor, t: int) -> torch.Tensor:
        ab = float(alphas[t])
        a, b = ab ** 0.5, (1 - ab) ** 0.5
        z0 = MU + a * S ** 2 * (x - a * MU) / (ab * S ** 2 + 1 - ab)
        if prediction == "x0":
            return z0
        if prediction == "v":
            return (a * x - z0) / b
        return (x - a * z0) / b
    return output


@pytest.mark.parametrize("prediction", ["v", "x0"])
@pytest.mark.parametrize("steps, eta", [(10, 0.0), (100, 0.0), (50, 1.0)])
def test_ddim_parameterisations_give_the_same_samples(prediction, steps, eta):
    samplers = {}
    for p in ("epsilon", prediction):
        samplers[p] = DDIMSampler(ALPHAS, DDIMConfig(eta=eta, clip_sample=False, prediction=p))
        samplers[p].set_timesteps(steps)
    ref = run_sampler(samplers["epsilon"], exact_output("epsilon", ALPHAS.double()), 2000, seed=4)
    got = run_sampler(samplers[prediction], exact_output(prediction, ALPHAS.double()), 2000, seed=4)
    np.testing.assert_allclose(got.numpy(), ref.numpy(), atol=1e-8)
    n = 2000
    assert bool(((got.mean(0) - MU).abs() < 5 * S / n ** 0.5).all()), got.mean(0)


@pytest.mark.parametrize("prediction", ["v", "x0"])
def test_ddpm_parameterisations_give_the_same_samples(prediction):
    ref = run_sampler(DDPMSampler(ALPHAS, DDPMConfig(clip_sample=False)),
              exact_output("epsilon", ALPHAS.double()), 500, seed=1)
    got = run_sampler(DDPMSampler(ALPHAS, DDPMConfig(clip_sample=False, prediction=prediction)),
              exact_output(prediction, ALPHAS.double()), 500, seed=1)
    np.testing.assert_allclose(got.numpy(), ref.numpy(), atol=1e-8)


def test_first_step_is_well_posed_with_v_not_with_epsilon():
    """An output error of 1e-3 at t = T - 1 moves the predicted z0 by 1e-3 / sqrt(alpha_bar)
    ~ 10 with epsilon (the next sample by ~1.6), and the next sample by ~1e-3 with v
    (unclipped)."""
    x = torch.randn((64, 2), generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    t = 499
    moved = {}
    for p in ("epsilon", "v"):
        sampler = DDIMSampler(ALPHAS, DDIMConfig(clip_sample=False, prediction=p))
        sampler.set_timesteps(10)
        out = exact_output(p, ALPHAS.double())(x, t)
        a = sampler.step(out, t, x)
        b = sampler.step(out + 1e-3, t, x)
        moved[p] = float((a - b).abs().max())
    assert moved["v"] <= 1.5e-3
    assert moved["epsilon"] > 1.0


def test_training_targets_and_noise_draws():
    torch.manual_seed(0)
    arrays = store_arrays(3, seed=2)
    batch = scene_batch(arrays, slice(None), "route")
    z0 = torch.randn(3, 16, generator=torch.Generator().manual_seed(1)) * 0.3
    m = 4
    t = torch.randint(0, 500, (3 * m,), generator=torch.Generator().manual_seed(2))
    noise = torch.randn(3 * m, 16, generator=torch.Generator().manual_seed(3))
    for prediction in ("epsilon", "v", "x0"):
        cfg = replace(TINY, prediction=prediction, latent_scale=2.0)
        torch.manual_seed(0)
        model = LatentDiffusion(cfg, SHAPES, input_statistics(arrays, "route")).eval()
        s = model.schedule
        x0 = 2.0 * z0.repeat_interleave(m, dim=0)
        a = s.sqrt_alphas_cumprod[t].unsqueeze(-1)
        b = s.sqrt_one_minus_alphas_cumprod[t].unsqueeze(-1)
        want = {"epsilon": noise, "x0": x0, "v": a * noise - b * x0}[prediction]
        torch.testing.assert_close(model.target(x0, noise, t), want)
        with torch.no_grad():
            loss = model.loss(batch, z0, t=t, noise=noise, noise_draws=m)
            scene = model.encoder(batch).repeat_interleave(m, dim=0)
            pred = model.predict(a * x0 + b * noise, t, scene)
            # the M draws of one encoded scene: the mean of the per-draw squared errors
            by_draw = [float(((pred[j::m] - want[j::m]) ** 2).mean()) for j in range(m)]
        assert float(loss) == pytest.approx(float(np.mean(by_draw)), rel=1e-5)


@pytest.fixture(scope="module")
def tcodec():
    codec = fit_codec_arrays(smooth_trajectories(2000, seed=1, noise_m=0.02))
    return TorchTrajectoryCodec.from_codec(codec, dtype=torch.float64)


def _model(cfg: ModelConfig, arrays) -> LatentDiffusion:
    torch.manual_seed(0)
    return LatentDiffusion(cfg, SHAPES, input_statistics(arrays, "route")).eval()


def test_latent_scale_clips_in_z_norm_units(tcodec):
    """An x0 model whose output is 100 everywhere: clipped to +-latent_scale, returned in
    z_norm units, so every sample is exactly 1."""
    arrays = store_arrays(2, seed=3)
    model = _model(replace(TINY, prediction="x0", latent_scale=3.0), arrays)
    last = model.denoiser.net[-1]
    with torch.no_grad():
        last.weight.zero_()
        last.bias.fill_(100.0)
    z = Planner(model, tcodec).sample_latents(scene_batch(arrays, slice(None), "route"), k=3,
                                              num_steps=5)
    torch.testing.assert_close(z, torch.ones_like(z))


def test_cfg_weight_and_noise_scale_are_the_formulas(tcodec):
    arrays = store_arrays(2, seed=4)
    model = _model(replace(TINY, prediction="v"), arrays)
    batch = scene_batch(arrays, slice(None), "route")
    planner = Planner(model, tcodec, clip_sample=False)
    k, steps, w, scale = 3, 6, 1.5, 0.7
    got = planner.sample_latents(batch, k=k, num_steps=steps, seed=9, cfg_weight=w,
                                 noise_scale=scale)
    sampler = DDIMSampler(model.schedule.alphas_cumprod,
                          DDIMConfig(clip_sample=False, prediction="v"))
    sampler.set_timesteps(steps)
    g = torch.Generator().manual_seed(9)
    with torch.no_grad():
        use = model.encoder(batch).repeat_interleave(k, dim=0)
        drop = model.encoder(batch, goal_mode="drop").repeat_interleave(k, dim=0)
        z = torch.randn((2 * k, 16), generator=g) * scale
        for t in sampler.timesteps:
            tt = t.expand(2 * k)
            out = (1 + w) * model.predict(z, tt, use) - w * model.predict(z, tt, drop)
            z = sampler.step(out, int(t), z, g)
    torch.testing.assert_close(got.reshape(2 * k, 16), z, rtol=1e-4, atol=1e-5)
    plain = planner.sample_latents(batch, k=k, num_steps=steps, seed=9)
    zero_w = planner.sample_latents(batch, k=k, num_steps=steps, seed=9, cfg_weight=0.0)
    torch.testing.assert_close(plain, zero_w, rtol=0, atol=0)


def test_ema_update_warms_up_then_follows_the_decay():
    avg, cur = [torch.zeros(3)], [torch.ones(3)]
    ema_update(0.9)(avg, cur, torch.tensor(1))        # d = min(0.9, 2 / 11)
    torch.testing.assert_close(avg[0], torch.full((3,), 1 - 2 / 11))
    avg = [torch.zeros(3)]
    ema_update(0.9)(avg, cur, torch.tensor(10_000))   # d = 0.9
    torch.testing.assert_close(avg[0], torch.full((3,), 0.1))


def test_presets_keep_the_paper_method_and_name_the_tuned_one():
    paper_m, paper_t = preset("paper")
    assert (paper_m.prediction, paper_t.ema_decay, paper_t.noise_draws) == ("epsilon", 0.0, 1)
    assert paper_m == ModelConfig() and paper_t == TrainConfig()
    demo_paper_m, demo_paper_t = preset("demo_paper")
    assert demo_paper_m.prediction == "epsilon" and demo_paper_t.ema_decay == 0.0
    tuned_m, tuned_t = preset("tuned")
    assert replace(tuned_m, prediction="epsilon", latent_scale=1.0) == paper_m
    demo_m, demo_t = preset("demo")
    assert (demo_m.prediction, demo_t.ema_decay, demo_t.noise_draws) == (
        tuned_m.prediction, tuned_t.ema_decay, tuned_t.noise_draws)
    assert replace(demo_m, prediction="epsilon", latent_scale=1.0) == demo_paper_m
    bc_m, bc_t = preset("demo", model="bc_mlp")        # the diffusion-only levers stay off
    assert (bc_m.prediction, bc_m.latent_scale, bc_t.ema_decay) == ("epsilon", 1.0, 0.999)


def test_spread_metrics_values():
    gt = np.zeros((1, 80, 2))
    gt[0, :, 0] = np.arange(80)
    pred = np.repeat(gt[:, None], 2, axis=1)
    pred[0, 0, :, 1] += 1.0
    pred[0, 1, :, 1] -= 1.0
    valid = np.ones((1, 80), bool)
    m = spread_metrics(pred, gt, valid)
    np.testing.assert_allclose([m["mean_ade"][0], m["sample_ade"][0], m["spread"][0]],
                               [0.0, 1.0, 1.0], atol=1e-12)
    valid[0, 40:] = False
    pred[0, :, 40:, 0] += 5.0        # invalid steps: not in the ADEs
    m = spread_metrics(pred, gt, valid)
    np.testing.assert_allclose([m["mean_ade"][0], m["sample_ade"][0]], [0.0, 1.0], atol=1e-12)


def test_metres_per_unit_measures_latent_errors_in_metres():
    codec = fit_codec_arrays(smooth_trajectories(2000, seed=1, noise_m=0.02))
    m = codec.metres_per_unit()
    assert m.shape == (16,) and m[:2].min() > 10 * m[-2:].max()     # leading components: most
    e = np.random.default_rng(0).normal(size=(50, 16)) * 0.1
    z = codec.encode(smooth_trajectories(50, seed=2, noise_m=0.02))
    moved = codec.decode(z + e) - codec.decode(z)                      # (50, 80, 2)
    rms = np.sqrt((moved ** 2).sum(-1).mean(-1))
    np.testing.assert_allclose(rms, np.sqrt(((e * m) ** 2).sum(-1)), rtol=1e-9)


@pytest.mark.parametrize("p", [0.0, 0.5, 1.0])
def test_metre_weighting_weighs_the_loss_per_component(p):
    arrays = store_arrays(3, seed=2)
    batch = scene_batch(arrays, slice(None), "route")
    scale = np.geomspace(40.0, 0.04, 16)
    torch.manual_seed(0)
    model = LatentDiffusion(replace(TINY, metre_weighting=p), SHAPES,
                            input_statistics(arrays, "route"), scale).eval()
    w = scale ** (2 * p)
    np.testing.assert_allclose(model.loss_weights.numpy(), w / w.mean(), rtol=1e-6)
    z0 = torch.randn(3, 16, generator=torch.Generator().manual_seed(1)) * 0.3
    t = torch.tensor([3, 250, 499])
    noise = torch.randn(3, 16, generator=torch.Generator().manual_seed(3))
    with torch.no_grad():
        loss = model.loss(batch, z0, t=t, noise=noise)
        z_t = model.schedule.add_noise(z0, noise, t)
        err = (model.predict(z_t, t, model.encoder(batch)) - noise) ** 2
    want = float((err * torch.from_numpy(w / w.mean()).float()).mean())
    assert float(loss) == pytest.approx(want, rel=1e-5)
