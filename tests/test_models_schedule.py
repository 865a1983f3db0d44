"""The cosine noise schedule, the timestep embedding and the DDIM / DDPM samplers (timestep
spacing; against an analytic Gaussian target).

CPU only, small models, seeded: every check is deterministic."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from models.denoiser import SinusoidalTimeEmbedding
from models.networks import LatentDiffusion
from models.samplers import DDIMConfig, DDIMSampler, DDPMConfig, DDPMSampler
from models.schedule import NoiseSchedule

from _models import SHAPES, TINY, run_sampler

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _f(t: float, T: int, s: float = 0.008) -> float:
    return math.cos((t / T + s) / (1 + s) * math.pi / 2) ** 2


def test_schedule_matches_the_closed_form_cosine():
    T = 500
    sch = NoiseSchedule(T)
    ac = sch.alphas_cumprod.double()
    # alphas_cumprod[t] = prod_{i<=t} (1 - beta_i) = alpha_bar(t + 1) while no beta is clipped
    betas = sch.betas.double()
    assert bool((betas[:-1] < 0.999).all()) and float(betas[-1]) == pytest.approx(0.999)
    for t in (0, 1, 10, 100, 250, 400, 490, 498):
        assert float(ac[t]) == pytest.approx(_f(t + 1, T) / _f(0, T), rel=1e-6, abs=1e-12)
        beta = 1 - _f(t + 1, T) / _f(t, T)
        assert float(betas[t]) == pytest.approx(beta, rel=1e-5)
    # the last beta (1 - 0 / alpha_bar) is clipped to beta_max
    assert float(ac[-1]) == pytest.approx(_f(T - 1, T) / _f(0, T) * (1 - 0.999), rel=1e-5)
    assert float(ac[0]) > 0.999 and float(ac[-1]) < 1e-7
    assert bool((ac[1:] < ac[:-1]).all())                         # strictly decreasing
    assert float(sch.betas.min()) >= 0.0 and float(sch.betas.max()) <= 0.999 + 1e-7  # float32
    np.testing.assert_allclose(sch.sqrt_alphas_cumprod.double() ** 2, ac, rtol=1e-6)
    np.testing.assert_allclose(sch.sqrt_one_minus_alphas_cumprod.double() ** 2 + ac, 1.0,
                               rtol=1e-6)


def test_schedule_clipping_and_alphas_cumprod_agree():
    sch = NoiseSchedule(100, beta_min=1e-3, beta_max=0.05)
    b = sch.betas.double()
    assert float(b.min()) == pytest.approx(1e-3) and float(b.max()) == pytest.approx(0.05)
    assert float(b[0]) == pytest.approx(1e-3)                     # the first betas are < 1e-3
    np.testing.assert_allclose(sch.alphas_cumprod.double(), torch.cumprod(1 - b, 0), rtol=1e-6)


def test_schedule_buffers_follow_to_and_state_dict():
    sch = NoiseSchedule(50)
    names = {"betas", "alphas_cumprod", "sqrt_alphas_cumprod", "sqrt_one_minus_alphas_cumprod"}
    assert set(sch.state_dict()) == names
    assert sch.alphas_cumprod.dtype == torch.float32
    d = sch.to(torch.float64)
    assert all(getattr(d, n).dtype == torch.float64 for n in names)
    model = LatentDiffusion(TINY, SHAPES)
    assert {f"schedule.{n}" for n in names} <= set(model.state_dict())


def test_add_noise_values():
    sch = NoiseSchedule(500)
    z0 = torch.tensor([[0.5, -1.0], [2.0, 0.25]])
    noise = torch.tensor([[1.0, 2.0], [-0.5, 0.0]])
    t = torch.tensor([0, 300])
    out = sch.add_noise(z0, noise, t)
    for i in range(2):
        ab = _f(int(t[i]) + 1, 500) / _f(0, 500)
        expected = math.sqrt(ab) * z0[i] + math.sqrt(1 - ab) * noise[i]
        np.testing.assert_allclose(out[i], expected, rtol=1e-5)


# -- the timestep embedding and the denoiser -------------------------------------------------

def test_time_embedding_values():
    emb = SinusoidalTimeEmbedding(16)
    e0 = emb(torch.tensor([0]))
    np.testing.assert_array_equal(e0[0, :8], 0.0)
    np.testing.assert_array_equal(e0[0, 8:], 1.0)
    e7 = emb(torch.tensor([7]))[0].double()
    w = 10000.0 ** (-np.arange(8) / 8)
    np.testing.assert_allclose(e7, np.concatenate([np.sin(7 * w), np.cos(7 * w)]), atol=1e-6)
    all_t = emb(torch.arange(500))
    d = torch.cdist(all_t, all_t) + torch.eye(500) * 10
    assert float(d.min()) > 1e-3                                  # every t has its own code
    with pytest.raises(ValueError):
        SinusoidalTimeEmbedding(15)




ALPHAS = NoiseSchedule(500).alphas_cumprod


def test_trailing_timesteps():
    s = DDIMSampler(ALPHAS)
    assert s.timesteps.tolist() == list(range(499, -1, -1))       # default: all T (N = T)
    s.set_timesteps(100)
    assert s.timesteps.tolist() == list(range(499, -1, -5))       # 499, 494, ..., 4
    for n in (1, 2, 3, 7, 10, 20, 50, 60, 100, 200, 250, 498, 500):
        s.set_timesteps(n)
        ts = s.timesteps.numpy()
        assert len(ts) == n and len(set(ts.tolist())) == n, n
        assert ts[0] == 499 and bool((np.diff(ts) < 0).all()), n
        assert 0 <= ts[-1] < 500 / n, n                           # ends near 0
    s.set_timesteps(500)
    assert s.timesteps.tolist() == list(range(499, -1, -1))
    for bad in (0, 501):
        with pytest.raises(ValueError):
            s.set_timesteps(bad)


def test_trailing_timesteps_every_n():
    s = DDIMSampler(ALPHAS)
    for n in range(1, 501):
        s.set_timesteps(n)
        ts = s.timesteps.numpy()
        assert len(ts) == n and ts.min() >= 0 and len(set(ts.tolist())) == n, n


def test_leading_timesteps():
    s = DDIMSampler(ALPHAS, DDIMConfig(timestep_spacing="leading"))
    s.set_timesteps(100)
    assert s.timesteps.tolist() == list(range(495, -1, -5))
    d = DDPMSampler(ALPHAS)
    assert d.timesteps.tolist() == list(range(499, -1, -1))
    with pytest.raises(ValueError):
        d.set_timesteps(100)


MU = torch.tensor([0.3, -0.5], dtype=torch.float64)


def gaussian_eps(alphas: torch.Tensor, mu: torch.Tensor, s: torch.Tensor):
    """The exact noise prediction E[eps | x_t] for data x0 ~ N(mu, diag(s^2))."""
    def eps(x: torch.Tensor, t: int) -> torch.Tensor:
        ab = float(alphas[t])
        return (x - ab ** 0.5 * mu) * (1 - ab) ** 0.5 / (ab * s ** 2 + 1 - ab)
    return eps


def test_ddim_eta1_is_ddpm_on_a_gaussian_target():
    n, s = 20000, torch.tensor([0.5, 0.8], dtype=torch.float64)
    eps = gaussian_eps(ALPHAS.double(), MU, s)
    ddim = DDIMSampler(ALPHAS, DDIMConfig(eta=1.0, clip_sample=False))
    ddpm = DDPMSampler(ALPHAS, DDPMConfig(clip_sample=False))
    a, b = run_sampler(ddim, eps, n, seed=0), run_sampler(ddpm, eps, n, seed=1)
    se_mean, se_std = s / n ** 0.5, s / (2 * n) ** 0.5
    for x in (a, b):
        assert bool(((x.mean(0) - MU).abs() < 4 * se_mean).all()), x.mean(0)
        # + 1 %: DDPM's posterior variance at T = 500 shrinks the std by ~0.6-0.8 % here
        assert bool(((x.std(0) - s).abs() < 4 * se_std + 0.01 * s).all()), x.std(0)
    assert bool(((a.mean(0) - b.mean(0)).abs() < 4 * 2 ** 0.5 * se_mean).all())
    assert bool(((a.std(0) - b.std(0)).abs() < 4 * 2 ** 0.5 * se_std).all())
    # N = T, eta = 1 is the DDPM update itself: the same noise gives the same samples
    b0 = run_sampler(ddpm, eps, 2000, seed=0)
    np.testing.assert_allclose(run_sampler(ddim, eps, 2000, seed=0), b0, atol=1e-9)


@pytest.mark.parametrize("steps", [500, 50, 10])
def test_ddim_eta0_recovers_a_point_mass(steps):
    mu = torch.tensor([0.7, -2.5], dtype=torch.float64)          # outside [-1, 1]: no clip
    s = torch.full((2,), 1e-3, dtype=torch.float64)
    sampler = DDIMSampler(ALPHAS, DDIMConfig(eta=0.0, clip_sample=False))
    sampler.set_timesteps(steps)
    x = run_sampler(sampler, gaussian_eps(ALPHAS.double(), mu, s), 1000, seed=2)
    assert float((x - mu).abs().max()) < 6e-3
    # deterministic: the seed only picks the starting noise, and eta = 0 adds none
    np.testing.assert_array_equal(run_sampler(sampler, gaussian_eps(ALPHAS.double(), mu, s),
                                              1000, seed=2), x)
    # with clipping, the predicted z0 and so the sample are clipped to [-1, 1]
    clipped = DDIMSampler(ALPHAS, DDIMConfig(eta=0.0, clip_sample=True))
    clipped.set_timesteps(steps)
    xc = run_sampler(clipped, gaussian_eps(ALPHAS.double(), mu, s), 1000, seed=2)
    np.testing.assert_allclose(xc, mu.clamp(-1, 1).expand_as(xc), atol=6e-3)


def test_ddim_eta0_matches_the_gaussian_target():
    n, s = 20000, torch.tensor([0.5, 0.8], dtype=torch.float64)
    sampler = DDIMSampler(ALPHAS, DDIMConfig(eta=0.0, clip_sample=False))
    sampler.set_timesteps(100)
    x = run_sampler(sampler, gaussian_eps(ALPHAS.double(), MU, s), n, seed=3)
    assert bool(((x.mean(0) - MU).abs() < 4 * s / n ** 0.5).all()), x.mean(0)
    assert bool(((x.std(0) - s).abs() < 4 * s / (2 * n) ** 0.5 + 0.01 * s).all()), x.std(0)


# -- the planner -----------------------------------------------------------------------------
# An untrained denoiser's z0 prediction at t = T-1 is divided by sqrt(alpha_bar) ~ 1e-4: with
# clip_sample it saturates at +-1, without it the latents reach ~1e4. Comparisons are
# therefore made without clipping and relative to the magnitude (`_rel`).
