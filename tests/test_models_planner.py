"""The Planner: metres through the codec's full inverse, seeding, equality with the unfolded
sampling loop, one scene per row, goal modes and DDPM.

CPU only, small models, seeded: every check is deterministic."""

from __future__ import annotations


import numpy as np
import pytest
import torch

from latent.fit import fit_codec_arrays
from latent.synthetic import smooth_trajectories
from latent.torch_codec import TorchTrajectoryCodec
from models.inputs import input_statistics, scene_batch
from models.networks import LatentDiffusion
from models.planner import Planner
from models.samplers import DDIMConfig, DDIMSampler

from _models import SHAPES, TINY, store_arrays

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def codec():
    return fit_codec_arrays(smooth_trajectories(2000, seed=1, noise_m=0.02))


@pytest.fixture(scope="module")
def planner_parts(codec):
    arrays = store_arrays(3, seed=5)
    torch.manual_seed(0)
    model = LatentDiffusion(TINY, SHAPES, input_statistics(arrays, "route")).eval()
    tcodec = TorchTrajectoryCodec.from_codec(codec, dtype=torch.float64)
    return model, tcodec, scene_batch(arrays, slice(None), "route")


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
            eps = model.predict(z, t.expand(b * k), scene)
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
