"""The denoiser's folded first layer, the paper's parameter count, and the StateEncoder's
masks, entity sets, validity flags, goal modes and input statistics.

CPU only, small models, seeded: every check is deterministic."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from models.config import ModelConfig
from models.denoiser import MLPDenoiser, SinusoidalTimeEmbedding
from models.encoder import StateEncoder
from models.inputs import input_statistics, scene_batch
from models.networks import LatentDiffusion, parameter_count

from _models import TINY, encode, encoder_for, store_arrays

pytestmark = pytest.mark.usefixtures("one_torch_thread")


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
