"""The trajectory codec: the three steps, their inverses, numpy vs torch, storage."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from sklearn.decomposition import PCA

from latent.codec import TrajectoryCodec
from latent.fit import fit_codec_arrays
from latent.latent_range import LatentRange, LatentRangeAccumulator
from latent.synthetic import smooth_trajectories, truncated_valid
from latent.torch_codec import TorchTrajectoryCodec

N = 12000


@pytest.fixture(scope="module")
def train() -> tuple[np.ndarray, np.ndarray]:
    return smooth_trajectories(N, seed=21, noise_m=0.02), truncated_valid(N, seed=22, share=0.05)


@pytest.fixture(scope="module")
def codec(train) -> TrajectoryCodec:
    x, v = train
    return fit_codec_arrays(x, v, chunk_size=4096)


@pytest.fixture(scope="module")
def test_set() -> np.ndarray:
    return smooth_trajectories(2000, seed=23, noise_m=0.02)


def test_round_trip_is_the_sklearn_pca_reconstruction(codec, train, test_set):
    x, v = train
    keep = v.all(1)
    # Independent reference: numpy min/max over valid values, sklearn PCA on complete rows.
    lo, hi = x[v].min(), x[v].max()
    sk = PCA(16, whiten=True, svd_solver="full").fit((2 * (x[keep] - lo) / (hi - lo) - 1).reshape(-1, 160))
    xn = (2 * (test_set - lo) / (hi - lo) - 1).reshape(-1, 160)
    ref = ((sk.inverse_transform(sk.transform(xn)) + 1) / 2 * (hi - lo) + lo).reshape(-1, 80, 2)
    np.testing.assert_allclose(codec.decode(codec.encode(test_set)), ref, rtol=0, atol=1e-7)
    np.testing.assert_allclose(codec.reconstruct(test_set), ref, rtol=0, atol=1e-7)


def test_encode_decode_is_identity_on_latents(codec):
    z = np.random.default_rng(0).uniform(-1, 1, (500, 16))
    np.testing.assert_allclose(codec.encode(codec.decode(z)), z, rtol=0, atol=1e-9)


def test_training_latents_span_minus_one_to_one(codec, train):
    x, v = train
    z = codec.encode(x[v.all(1)])
    np.testing.assert_allclose(z.min(0), -1.0, atol=1e-12)
    np.testing.assert_allclose(z.max(0), 1.0, atol=1e-12)
    assert codec.latent_range.n_samples == v.all(1).sum()


def test_decode_applies_the_inverse_steps_in_order(codec):
    z_norm = np.random.default_rng(1).uniform(-1, 1, (3, 16))
    lr, pca, iso = codec.latent_range, codec.pca, codec.isotropic
    z = (z_norm + 1) / 2 * (lr.max - lr.min) + lr.min
    x_norm = (z * np.sqrt(pca.explained_variance)) @ pca.components + pca.mean
    metres = ((x_norm + 1) / 2 * (iso.max - iso.min) + iso.min).reshape(3, 80, 2)
    np.testing.assert_allclose(codec.decode(z_norm), metres, rtol=0, atol=1e-12)
    # Skipping the latent un-normalisation (the reference's bug) gives a different trajectory.
    wrong = ((z_norm * np.sqrt(pca.explained_variance)) @ pca.components + pca.mean + 1) / 2 * iso.scale + iso.min
    assert np.abs(wrong.reshape(3, 80, 2) - metres).max() > 1.0


def test_batch_shapes(codec, test_set):
    x = test_set[:24].reshape(2, 3, 4, 80, 2)
    z = codec.encode(x)
    assert z.shape == (2, 3, 4, 16)
    np.testing.assert_allclose(z.reshape(24, 16), codec.encode(test_set[:24]), atol=1e-13)
    assert codec.decode(z).shape == (2, 3, 4, 80, 2)
    assert codec.encode(test_set[0]).shape == (16,)


def test_round_trip_error_in_metres(codec, test_set):
    err = np.linalg.norm(codec.reconstruct(test_set) - test_set, axis=-1)
    print(f"\nsynthetic round trip (k=16, noise 2 cm): mean {err.mean():.4f} m, max {err.max():.3f} m")
    # Noise of 2 cm per axis is ~2.5 cm per waypoint; 16 components keep the signal.
    assert err.mean() < 0.03 and err.max() < 0.5
    clean = smooth_trajectories(2000, seed=24)
    err_clean = np.linalg.norm(codec.reconstruct(clean) - clean, axis=-1)
    print(f"synthetic round trip (k=16, no noise): mean {err_clean.mean():.4f} m, max {err_clean.max():.3f} m")
    assert err_clean.mean() < 0.01


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_torch_matches_numpy(codec, test_set, dtype):
    m = TorchTrajectoryCodec.from_codec(codec, dtype=dtype)
    assert {b for b, _ in m.named_buffers()} == {"enc_shift", "enc_matrix", "enc_offset", "dec_matrix", "dec_offset"}
    x = torch.as_tensor(test_set, dtype=dtype)
    x64 = x.double().numpy()  # the same (rounded) input on both sides
    z_np = codec.encode(x64)
    z_t = m.encode(x)
    assert z_t.dtype == dtype and z_t.shape == (2000, 16)
    zq = torch.as_tensor(z_np, dtype=dtype)
    x_np = codec.decode(zq.double().numpy())
    x_t = m.decode(zq)
    enc_err = np.abs(z_t.double().numpy() - z_np)
    dec_err = np.abs(x_t.double().numpy() - x_np)
    scale = np.abs(x_np).max()
    print(f"\n{dtype}: encode max {enc_err.max():.2e} rms {np.sqrt((enc_err**2).mean()):.2e} (z_norm); "
          f"decode max {dec_err.max():.2e} m on |x| <= {scale:.0f} m")
    if dtype == torch.float64:
        assert enc_err.max() < 1e-10 and dec_err.max() < 1e-10
    else:
        # float32's own floor: see latent.torch_codec (whitening amplifies input rounding).
        assert np.sqrt((enc_err**2).mean()) < 1e-5 and enc_err.max() < 1e-4
        assert dec_err.max() < 1e-5 * scale


def test_torch_is_differentiable_and_movable(codec, test_set):
    m = TorchTrajectoryCodec.from_codec(codec, dtype=torch.float64)
    z = torch.tensor(np.random.default_rng(3).uniform(-1, 1, (8, 16)), requires_grad=True)
    loss = (m.decode(z) - torch.as_tensor(test_set[:8])).pow(2).sum()
    loss.backward()
    # d loss / d z_norm = 2 (decode(z) - x) @ dec_matrix^T, checked against numpy.
    resid = (codec.decode(z.detach().numpy()) - test_set[:8]).reshape(8, 160)
    np.testing.assert_allclose(z.grad.numpy(), 2 * resid @ m.dec_matrix.numpy().T, rtol=1e-8, atol=1e-10)
    x = torch.tensor(test_set[:4], requires_grad=True)
    m.encode(x).sum().backward()
    assert x.grad is not None and torch.isfinite(x.grad).all() and x.grad.abs().sum() > 0
    assert torch.autograd.gradcheck(m.decode, (z[:2].detach().clone().requires_grad_(),))
    m32 = m.to(torch.float32)  # buffers follow .to()
    assert m32.dec_matrix.dtype == torch.float32 and m32.decode(z.detach().float()).dtype == torch.float32
    state = m.state_dict()
    assert set(state) == {"enc_shift", "enc_matrix", "enc_offset", "dec_matrix", "dec_offset"}
    if torch.cuda.is_available():
        mc = TorchTrajectoryCodec.from_codec(codec, device="cuda")
        zc = mc.encode(torch.as_tensor(test_set[:4], dtype=torch.float32, device="cuda"))
        assert zc.device.type == "cuda"


def test_save_load(tmp_path, codec, test_set):
    written = codec.save(tmp_path / "codec")
    names = sorted(p.name for p in written)
    assert names == ["codec.json", "isotropic.json", "latent_range.json", "pca.json", "pca.npz"]
    loaded = TrajectoryCodec.load(tmp_path / "codec")
    assert loaded.isotropic == codec.isotropic
    np.testing.assert_array_equal(loaded.encode(test_set), codec.encode(test_set))
    np.testing.assert_array_equal(loaded.latent_range.min, codec.latent_range.min)
    codec.save(tmp_path / "again")
    for name in names:
        assert (tmp_path / "codec" / name).read_bytes() == (tmp_path / "again" / name).read_bytes()
    index = json.loads((tmp_path / "codec" / "codec.json").read_text())
    assert index["n_components"] == 16 and index["future_steps"] == 80
    with pytest.raises(FileNotFoundError):
        TrajectoryCodec.load(tmp_path / "nothing")


def test_latent_range_streaming_and_checks():
    z = np.random.default_rng(2).normal(size=(1000, 16))
    acc = LatentRangeAccumulator(16)
    for part in np.array_split(z, 9):
        acc.update(part)
    r = acc.result()
    np.testing.assert_array_equal(r.min, z.min(0))
    np.testing.assert_array_equal(r.max, z.max(0))
    np.testing.assert_allclose(r.denormalise(r.normalise(z)), z, atol=1e-14)
    assert LatentRange.from_dict(json.loads(json.dumps(r.to_dict()))).to_dict() == r.to_dict()
    with pytest.raises(ValueError):
        LatentRange(np.zeros(3), np.zeros(3), 1)
    with pytest.raises(ValueError):
        LatentRangeAccumulator(16).result()
