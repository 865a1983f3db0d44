"""The model's building blocks, by value: the cosine schedule, the timestep embedding, the
denoiser's folded first layer, the StateEncoder's masks and goal modes, the paper's parameter
count, the DDIM / DDPM samplers against an analytic Gaussian target, and the Planner.

CPU only, small models, seeded: every check is deterministic."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
import torch

from latent.fit import fit_codec_arrays
from latent.synthetic import smooth_trajectories
from latent.torch_codec import TorchTrajectoryCodec
from models.config import ModelConfig
from models.denoiser import MLPDenoiser, SinusoidalTimeEmbedding
from models.encoder import StateEncoder
from models.inputs import input_statistics, scene_batch
from models.networks import InputShapes, LatentDiffusion, parameter_count
from models.planner import Planner
from models.samplers import DDIMConfig, DDIMSampler, DDPMConfig, DDPMSampler
from models.schedule import NoiseSchedule

TINY = ModelConfig(d_model=32, num_layers=2, num_heads=4, ff_dim=64, time_dim=16,
                   denoiser_hidden=64, bc_hidden=64)
A, P, K = 5, 6, 4          # agents, map polylines, points per polyline
SHAPES = InputShapes(map_points=K)


pytestmark = pytest.mark.usefixtures("one_torch_thread")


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


def test_paper_denoiser_input_dim():
    cfg = ModelConfig()
    assert cfg.denoiser_input_dim == 16 + 128 + 256 == 400
    den = MLPDenoiser(cfg.latent_dim, cfg.time_dim, cfg.d_model, cfg.denoiser_hidden,
                      cfg.denoiser_layers)
    linears = [m for m in den.net if isinstance(m, torch.nn.Linear)]
    assert [(m.in_features, m.out_features) for m in linears] == [
        (400, 512), (512, 512), (512, 512), (512, 16)]
    assert sum(isinstance(m, torch.nn.Mish) for m in den.net) == 3


@pytest.mark.parametrize("config", [TINY, ModelConfig()], ids=["tiny", "paper"])
def test_forward_conditioned_equals_forward(config):
    torch.manual_seed(0)
    den = MLPDenoiser(config.latent_dim, config.time_dim, config.d_model,
                      config.denoiser_hidden, config.denoiser_layers)
    emb = SinusoidalTimeEmbedding(config.time_dim)
    z, scene = torch.randn(6, config.latent_dim), torch.randn(6, config.d_model)
    t = torch.tensor([0, 1, 17, 250, 498, 499])
    with torch.no_grad():
        ref = den(z, emb(t), scene)
        folded = den.forward_conditioned(z, den.condition(scene) + den.time_bias(emb(t)))
        # one t for the whole batch, as the Planner does: a (1, hidden) time bias
        t1 = torch.tensor([123])
        ref1 = den(z, emb(t1).expand(6, -1), scene)
        folded1 = den.forward_conditioned(z, den.condition(scene) + den.time_bias(emb(t1)))
    np.testing.assert_allclose(folded, ref, atol=1e-5, rtol=1e-5)
    np.testing.assert_allclose(folded1, ref1, atol=1e-5, rtol=1e-5)
    assert float((ref - ref1).abs().max()) > 1e-4                  # t matters


# -- the paper's parameter count -------------------------------------------------------------

def _linear(i: int, o: int) -> int:
    return i * o + o


def test_paper_parameter_count():
    cfg = ModelConfig()
    model = LatentDiffusion(cfg)                                  # InputShapes(): 10 points
    d, ff = cfg.d_model, cfg.ff_dim
    denoiser = _linear(400, 512) + 2 * _linear(512, 512) + _linear(512, 16)
    assert parameter_count(model.denoiser) == denoiser == 738_832
    mlp = lambda i: _linear(i, d) + _linear(d, d)                 # noqa: E731
    layer = (3 * d * d + 3 * d) + _linear(d, d) + _linear(d, ff) + _linear(ff, d) + 4 * d
    encoder = ((7 * d * 3 + d) + (d * d * 3 + d) + _linear(d, d)  # ego CNN + projection
               + mlp(11) + mlp(10 * 17) + mlp(5 * 3)              # agents, map, goal
               + d + 4 * d + d                                    # no-goal, types, [CLS]
               + cfg.num_layers * layer + 2 * d)                  # transformer + final norm
    assert parameter_count(model.encoder) == encoder
    assert parameter_count(model) == encoder + denoiser
    assert parameter_count(model.time_embedding) == 0 and parameter_count(model.schedule) == 0


# -- the encoder's masks and goal modes ------------------------------------------------------

@pytest.fixture(scope="module")
def arrays() -> dict[str, np.ndarray]:
    return store_arrays(12, seed=3)


@pytest.fixture(scope="module")
def enc(arrays) -> StateEncoder:
    return encoder_for(TINY, arrays)


def _changed(arrays, name, where, value_seed=9):
    """A copy of `arrays` with arrays[name][where] replaced by large random values."""
    out = {k: v.copy() for k, v in arrays.items()}
    x = out[name]
    x[where] = np.random.default_rng(value_seed).normal(size=x[where].shape) * 1e3 + 77
    return out


def test_invalid_entities_do_not_change_the_output(arrays, enc):
    ref = encode(enc, arrays)
    assert ref.shape == (12, TINY.d_model) and bool(torch.isfinite(ref).all())
    cases = {
        "agents": ~arrays["agents_valid"],
        "map": ~arrays["map_valid"],
        "ego_history": ~arrays["ego_history_valid"],
        "goal_route": ~arrays["goal_route_valid"],
    }
    for name, invalid in cases.items():
        assert invalid.any() and not invalid.all()
        out = encode(enc, _changed(arrays, name, invalid))
        np.testing.assert_allclose(out, ref, atol=1e-6, rtol=0, err_msg=name)
    # ... while a valid entity's values do change it (only in its own sample)
    for name, valid in (("agents", arrays["agents_valid"]), ("map", arrays["map_valid"]),
                        ("ego_history", arrays["ego_history_valid"]),
                        ("goal_route", arrays["goal_route_valid"])):
        where = np.zeros_like(valid)
        where[4] = valid[4]
        out = encode(enc, _changed(arrays, name, where))
        diff = (out - ref).abs().amax(dim=1)
        assert float(diff[4]) > 1e-3, name
        np.testing.assert_allclose(np.delete(out.numpy(), 4, 0), np.delete(ref.numpy(), 4, 0),
                                   atol=1e-5, err_msg=name)


def test_padding_slots_are_not_attended(arrays, enc):
    """An extra invalid agent / polyline slot in front (not trimmed: valid slots follow it)
    leaves the output as it was: invalid tokens are masked out of attention, not only
    zeroed."""
    ref = encode(enc, arrays)
    padded = {k: v.copy() for k, v in arrays.items()}
    for name in ("agents", "map"):
        x, v = padded[name], padded[f"{name}_valid"]
        pad = np.full((x.shape[0], 1) + x.shape[2:], 5.0, x.dtype)
        padded[name] = np.concatenate([pad, x], axis=1)
        padded[f"{name}_valid"] = np.concatenate([np.zeros((len(v), 1), bool), v], axis=1)
    np.testing.assert_allclose(encode(enc, padded), ref, atol=1e-5, rtol=0)


def test_validity_flags_matter(arrays, enc):
    ref = encode(enc, arrays)
    for name in ("agents_valid", "map_valid"):
        for slot in (0, 2):                      # turn a valid slot off, any slot on
            flipped = {k: v.copy() for k, v in arrays.items()}
            flipped[name][2, slot] = not flipped[name][2, slot]
            assert float((encode(enc, flipped)[2] - ref[2]).abs().max()) > 1e-3, (name, slot)


def test_entities_are_a_set(arrays, enc):
    """No positional encoding over agents or polylines: their order does not matter."""
    ref = encode(enc, arrays)
    perm = {k: v.copy() for k, v in arrays.items()}
    pa, pm = np.array([3, 0, 2, 1, 4]), np.array([2, 4, 0, 3, 1, 5])
    perm["agents"], perm["agents_valid"] = perm["agents"][:, pa], perm["agents_valid"][:, pa]
    perm["map"], perm["map_valid"] = perm["map"][:, pm], perm["map_valid"][:, pm]
    np.testing.assert_allclose(encode(enc, perm), ref, atol=1e-5)


def test_goal_modes(arrays, enc):
    other = _changed(arrays, "goal_route", np.ones(arrays["goal_route_valid"].shape, bool))
    use, use2 = encode(enc, arrays), encode(enc, other)
    assert float((use - use2).abs().amax(1).min()) > 1e-3         # "use" reads the goal
    drop, drop2 = encode(enc, arrays, goal_mode="drop"), encode(enc, other, goal_mode="drop")
    zero, zero2 = encode(enc, arrays, goal_mode="zero"), encode(enc, other, goal_mode="zero")
    np.testing.assert_allclose(drop, drop2, atol=1e-6, rtol=0)    # independent of the goal
    np.testing.assert_allclose(zero, zero2, atol=1e-6, rtol=0)
    assert float((zero - use).abs().amax(1).min()) > 1e-3
    assert float((zero - drop).abs().amax(1).min()) > 1e-4        # zeros != learned no-goal
    # per-sample goal dropout = "drop" for those samples, "use" for the others
    mask = torch.zeros(12, dtype=torch.bool)
    mask[[0, 3, 4, 9]] = True
    mixed = encode(enc, arrays, drop_goal=mask)
    np.testing.assert_allclose(mixed[mask], drop[mask], atol=1e-6, rtol=0)
    np.testing.assert_allclose(mixed[~mask], use[~mask], atol=1e-6, rtol=0)
    with pytest.raises(ValueError):
        encode(enc, arrays, goal_mode="ignore")


def test_endpoint_goal(arrays):
    enc = encoder_for(replace(TINY, goal="endpoint"), arrays)
    assert scene_batch(arrays, slice(None), "endpoint")["goal"].shape == (12, 1, 2)
    ref = encode(enc, arrays)
    np.testing.assert_allclose(encode(enc, _changed(arrays, "goal_route", slice(None))), ref,
                               atol=1e-6, rtol=0)                 # reads the endpoint only
    assert float((encode(enc, _changed(arrays, "goal_endpoint", slice(None))) - ref)
                 .abs().amax(1).min()) > 1e-3


def test_goal_none_model_ignores_the_goal(arrays):
    enc = encoder_for(replace(TINY, goal="none"), arrays)
    ref = encode(enc, arrays)
    for name in ("goal_endpoint", "goal_route"):
        np.testing.assert_allclose(encode(enc, _changed(arrays, name, slice(None))), ref,
                                   atol=1e-6, rtol=0)
    np.testing.assert_allclose(encode(enc, arrays, goal_mode="drop"), ref, atol=1e-6, rtol=0)
    np.testing.assert_allclose(encode(enc, arrays, drop_goal=torch.ones(12, dtype=torch.bool)),
                               ref, atol=1e-6, rtol=0)


def test_input_statistics_ignore_invalid_entries(arrays):
    stats = input_statistics(arrays, "route")
    noisy = input_statistics(_changed(arrays, "agents", ~arrays["agents_valid"]), "route")
    for k in stats:
        np.testing.assert_array_equal(stats[k], noisy[k], err_msg=k)
    v = arrays["agents"][arrays["agents_valid"]].astype(np.float64)
    np.testing.assert_allclose(stats["agents_mean"], v.mean(0), rtol=1e-5)
    np.testing.assert_allclose(stats["agents_std"], v.std(0), rtol=1e-5)
    m = arrays["map"][arrays["map_valid"]].reshape(-1, 17).astype(np.float64)
    np.testing.assert_allclose(stats["map_mean"], m.mean(0), rtol=1e-5, atol=1e-6)


# -- the samplers ----------------------------------------------------------------------------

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


def run_sampler(sampler, eps, n: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    x = torch.randn((n, 2), generator=g, dtype=torch.float64)
    for t in sampler.timesteps:
        x = sampler.step(eps(x, int(t)), int(t), x, g)
    return x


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

@pytest.fixture(scope="module")
def codec():
    return fit_codec_arrays(smooth_trajectories(2000, seed=1, noise_m=0.02))


@pytest.fixture(scope="module")
def planner_parts(codec):
    arrays = store_arrays(3, seed=5)
    torch.manual_seed(0)
    model = LatentDiffusion(TINY, SHAPES, input_statistics(arrays, "route")).eval()
    return model, TorchTrajectoryCodec.from_codec(codec, dtype=torch.float64), scene_batch(arrays, slice(None), "route")


def _rel(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a - b).abs().max() / b.abs().max())


def test_planner_samples_metres_through_the_full_inverse(planner_parts, codec):
    model, tcodec, batch = planner_parts
    planner = Planner(model, tcodec)
    out = planner.sample(batch, k=8, num_steps=20, seed=0)
    assert out.shape == (3, 8, 80, 2) and bool(torch.isfinite(out).all())
    z = planner.sample_latents(batch, k=8, num_steps=20, seed=0)
    assert z.shape == (3, 8, 16)
    assert float(z.abs().max()) <= 1.0 + 1e-6                    # clip_sample: z0 in [-1, 1]
    # metres = the numpy codec's step-by-step inverse (latent range, PCA, isotropic)
    np.testing.assert_allclose(out.numpy(), codec.decode(z.double().numpy()), atol=1e-9)
    # the K samples of a scene differ (by metres, not rounding)
    spread = out.std(dim=1).amax(dim=(1, 2))
    assert bool((spread > 0.1).all()), spread


def test_planner_is_seeded(planner_parts):
    model, tcodec, batch = planner_parts
    for eta in (0.0, 1.0):
        planner = Planner(model, tcodec, eta=eta, clip_sample=False)
        a = planner.sample_latents(batch, k=4, num_steps=10, seed=0)
        np.testing.assert_array_equal(planner.sample_latents(batch, k=4, num_steps=10, seed=0), a)
        assert _rel(planner.sample_latents(batch, k=4, num_steps=10, seed=1), a) > 1e-2
    noisy = Planner(model, tcodec, eta=1.0, clip_sample=False)
    quiet = Planner(model, tcodec, eta=0.0, clip_sample=False)
    assert _rel(noisy.sample_latents(batch, k=4, num_steps=10, seed=0),
                quiet.sample_latents(batch, k=4, num_steps=10, seed=0)) > 1e-3   # eta: noise


@pytest.mark.parametrize("eta, goal_mode", [(0.0, "use"), (1.0, "use"), (0.0, "drop"),
                                            (0.5, "zero")])
def test_planner_equals_the_unfolded_loop(planner_parts, eta, goal_mode):
    """The folded first layer and the (B*K) batching are the plain denoiser over
    repeat_interleave'd scenes, step for step, with the same generator."""
    model, tcodec, batch = planner_parts
    b, k, steps = 3, 5, 10
    planner = Planner(model, tcodec, eta=eta, clip_sample=False)
    got = planner.sample_latents(batch, k=k, num_steps=steps, seed=7, goal_mode=goal_mode)
    sampler = DDIMSampler(model.schedule.alphas_cumprod, DDIMConfig(eta=eta, clip_sample=False))
    sampler.set_timesteps(steps)
    g = torch.Generator().manual_seed(7)
    with torch.no_grad():
        scene = model.encoder(batch, goal_mode=goal_mode).repeat_interleave(k, dim=0)
        z = torch.randn((b * k, 16), generator=g)
        for t in sampler.timesteps:
            eps = model.predict_noise(z, t.expand(b * k), scene)
            z = sampler.step(eps, int(t), z, g)
    assert _rel(got.reshape(b * k, 16), z) < 1e-5


def test_planner_rows_follow_their_scene(planner_parts):
    """Scene b's samples are rows b*K .. b*K+K-1 of the noise batch: sampling [s0, s1] with
    K gives scene 0 the first K rows of sampling [s0] with 2K (eta = 0: no later noise)."""
    model, tcodec, batch = planner_parts
    planner = Planner(model, tcodec, clip_sample=False)
    pair = {n: v[:2] for n, v in batch.items()}
    first = {n: v[:1] for n, v in batch.items()}
    two = planner.sample_latents(pair, k=4, num_steps=10, seed=3)
    one = planner.sample_latents(first, k=8, num_steps=10, seed=3)
    assert _rel(two[0], one[0, :4]) < 1e-5
    assert _rel(two[1], one[0, 4:]) > 1e-4                      # another scene, not a copy


def test_planner_goal_modes_and_ddpm(planner_parts):
    model, tcodec, batch = planner_parts
    planner = Planner(model, tcodec, clip_sample=False)
    use = planner.sample_latents(batch, k=2, num_steps=10, seed=0)
    for mode in ("drop", "zero"):
        assert _rel(planner.sample_latents(batch, k=2, num_steps=10, seed=0, goal_mode=mode),
                    use) > 1e-5, mode
    ddpm = Planner(model, tcodec, sampler="ddpm")
    z = ddpm.sample_latents(batch, k=2, num_steps=None, seed=0)
    assert z.shape == (3, 2, 16) and bool(torch.isfinite(z).all())
    assert float(z.abs().max()) <= 1.0 + 1e-6
    with pytest.raises(ValueError):
        ddpm.sample_latents(batch, k=2, num_steps=100, seed=0)
