"""Metrics are in metres on the raw ground truth: the codec's full inverse, never the
reference implementation's missing latent de-normalisation."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from latent.fit import fit_codec_arrays
from latent.synthetic import smooth_trajectories
from latent.torch_codec import TorchTrajectoryCodec
from models.evaluation import score
from models.metrics import displacement_metrics


@pytest.fixture(scope="module")
def codec():
    return fit_codec_arrays(smooth_trajectories(4000, seed=3, noise_m=0.02))


@pytest.fixture(scope="module")
def truth():
    return smooth_trajectories(64, seed=9, noise_m=0.02)


def _arrays(future: np.ndarray) -> dict[str, np.ndarray]:
    n = len(future)
    heading = np.arctan2(np.gradient(future[..., 1], axis=1), np.gradient(future[..., 0], axis=1))
    history = np.zeros((n, 11, 6))
    history[:, -1, 4] = 10.0
    return {"future": future, "future_valid": np.ones((n, 80), bool),
            "future_heading": heading, "ego_history": history}


def test_encode_decode_scores_the_pca_reconstruction_error(codec, truth):
    decoded = TorchTrajectoryCodec.from_codec(codec, dtype=torch.float64).decode(
        torch.from_numpy(codec.encode(truth))).numpy()
    m = score(decoded[:, None], _arrays(truth), slice(None), ks=[1])[1]
    reconstruction = np.linalg.norm(codec.reconstruct(truth) - truth, axis=-1).mean(axis=1)
    np.testing.assert_allclose(m["min_ade"], reconstruction, rtol=1e-6, atol=1e-9)
    assert m["min_ade"].mean() < 0.05          # metres: the 16-d PCA keeps these trajectories


def test_a_one_metre_offset_scores_one_metre(codec, truth):
    shifted = truth + np.array([0.6, 0.8])      # |(0.6, 0.8)| = 1 m at every step
    m = displacement_metrics(shifted[:, None], truth, np.ones((len(truth), 80), bool))
    np.testing.assert_allclose(m["min_ade"], 1.0, rtol=1e-12)
    np.testing.assert_allclose(m["min_fde"], 1.0, rtol=1e-12)
    z = codec.encode(shifted)
    decoded = TorchTrajectoryCodec.from_codec(codec, dtype=torch.float64).decode(torch.from_numpy(z)).numpy()
    m = score(decoded[:, None], _arrays(truth), slice(None), ks=[1])[1]
    assert abs(m["min_ade"].mean() - 1.0) < 0.05


def test_skipping_the_latent_denormalisation_is_not_metres(codec, truth):
    """What the reference implementation did: inverse PCA of z_norm directly. Its 'error'
    differs from the real one, so a metric computed that way cannot pass for ours."""
    z_norm = codec.encode(truth)
    wrong = codec.isotropic.denormalise(codec.pca.inverse_transform(z_norm)).reshape(-1, 80, 2)
    right = codec.decode(z_norm)
    e_wrong = np.linalg.norm(wrong - truth, axis=-1).mean()
    e_right = np.linalg.norm(right - truth, axis=-1).mean()
    assert e_right < 0.05 < e_wrong
