"""PCA from streamed moments against scikit-learn; storage without pickle."""

from __future__ import annotations

import json
import zipfile

import numpy as np
import pytest
from sklearn.decomposition import PCA

from latent.arrays import iter_chunks
from latent.fit import fit_pca_stream
from latent.isotropic import isotropic_stats
from latent.moments import Moments
from latent.pca import PCABasis, PCAConfig, fit_pca_array, flip_signs, pca_from_moments
from latent.synthetic import smooth_trajectories, truncated_valid

N = 12000


@pytest.fixture(scope="module")
def xn() -> np.ndarray:
    """(N, 160) isotropically normalised futures."""
    x = smooth_trajectories(N, seed=11, noise_m=0.02)
    return isotropic_stats(x).normalise(x).reshape(N, 160)


@pytest.fixture(scope="module")
def sk(xn) -> PCA:
    return PCA(n_components=16, whiten=True, svd_solver="full").fit(xn)


@pytest.fixture(scope="module")
def streamed(xn) -> PCABasis:
    m = Moments.empty(160)
    for part in np.array_split(xn, 7):
        m = m.merge(Moments.of(part))
    return pca_from_moments(m, PCAConfig(16, whiten=True))


def test_matches_sklearn(streamed, sk, xn):
    b = streamed
    # Same sign convention as sklearn's svd_flip(u_based_decision=False): equal, not only up to sign.
    np.testing.assert_allclose(b.components, sk.components_, rtol=0, atol=1e-6)
    np.testing.assert_allclose(b.mean, sk.mean_, rtol=0, atol=1e-12)
    np.testing.assert_allclose(b.explained_variance, sk.explained_variance_, rtol=1e-9)
    np.testing.assert_allclose(b.explained_variance_ratio, sk.explained_variance_ratio_, rtol=1e-9)
    np.testing.assert_allclose(b.singular_values, sk.singular_values_, rtol=1e-9)
    np.testing.assert_allclose(b.transform(xn), sk.transform(xn), rtol=0, atol=1e-6)
    y = sk.transform(xn[:100])
    np.testing.assert_allclose(b.inverse_transform(y), sk.inverse_transform(y), rtol=0, atol=1e-9)
    assert b.n_samples == N and b.whiten and b.n_components == 16
    # Whitened latents have unit variance (ddof=1) and are uncorrelated on the training data.
    np.testing.assert_allclose(np.cov(b.transform(xn), rowvar=False), np.eye(16), atol=1e-8)


def test_streamed_equals_one_shot_and_any_chunking(streamed, xn):
    one = fit_pca_array(xn)
    for b in (streamed, pca_from_moments(Moments.of(xn[:5]).merge(Moments.of(xn[5:])))):
        np.testing.assert_allclose(b.components, one.components, atol=1e-9)
        # eigh is accurate relative to the largest eigenvalue.
        atol = 1e-14 * one.explained_variance_all[0]
        np.testing.assert_allclose(b.explained_variance_all, one.explained_variance_all, rtol=1e-10, atol=atol)


def test_moments_against_numpy(xn):
    m = Moments.empty(160)
    for part in np.array_split(xn, 5):
        m = m.merge(Moments.of(part))
    np.testing.assert_allclose(m.mean, xn.mean(0), atol=1e-14)
    np.testing.assert_allclose(m.covariance(), np.cov(xn, rowvar=False), rtol=1e-10, atol=1e-16)
    with pytest.raises(ValueError):
        m.merge(Moments.empty(3))


def test_moments_save_load(tmp_path, xn):
    m = Moments.of(xn[:100])
    m.save(tmp_path / "part.npz")
    back = Moments.load(tmp_path / "part.npz")
    assert back.n == 100
    np.testing.assert_array_equal(back.mean, m.mean)
    np.testing.assert_array_equal(back.scatter, m.scatter)


def test_full_spectrum_and_truncation(streamed):
    b = streamed
    assert b.components_all.shape == (160, 160) and b.explained_variance_all.shape == (160,)
    np.testing.assert_allclose(b.components_all @ b.components_all.T, np.eye(160), atol=1e-10)
    assert np.all(np.diff(b.explained_variance_all) <= 0)
    curve = b.explained_variance_ratio_curve()
    assert curve[-1] == pytest.approx(1.0) and b.cumulative_explained_variance_ratio(16) == pytest.approx(curve[15])
    assert b.cumulative_explained_variance_ratio(0) == 0.0
    b32 = b.with_n_components(32)
    assert b32.components.shape == (32, 160) and b32.transform(np.zeros(160)).shape == (32,)
    # Largest-|entry| positive for every component.
    rows = np.arange(160)
    assert (b.components_all[rows, np.abs(b.components_all).argmax(1)] > 0).all()
    np.testing.assert_array_equal(flip_signs(-b.components_all), b.components_all)


def test_save_load_no_pickle_and_reproducible(tmp_path, streamed):
    files = streamed.save(tmp_path / "a")
    assert sorted(p.name for p in files) == ["pca.json", "pca.npz"]
    loaded = PCABasis.load(tmp_path / "a")
    for name in ("mean", "components_all", "explained_variance_all"):
        np.testing.assert_array_equal(getattr(loaded, name), getattr(streamed, name))
    assert (loaded.n_components, loaded.whiten, loaded.n_samples) == (16, True, N)
    with np.load(tmp_path / "a" / "pca.npz", allow_pickle=False) as z:
        assert set(z.files) >= {"mean", "components", "explained_variance", "explained_variance_ratio"}
        assert z["components"].shape == (16, 160) and z["components"].dtype == np.float64
    meta = json.loads((tmp_path / "a" / "pca.json").read_text())
    assert meta["total_variance"] == pytest.approx(streamed.total_variance)
    # Same basis -> same bytes (fixed zip timestamps, sorted members).
    streamed.save(tmp_path / "b")
    for name in ("pca.npz", "pca.json"):
        assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes()
    with zipfile.ZipFile(tmp_path / "a" / "pca.npz") as zf:
        assert all(i.date_time == (1980, 1, 1, 0, 0, 0) for i in zf.infolist())


def test_fit_uses_only_complete_rows():
    x = smooth_trajectories(3000, seed=5, noise_m=0.02)
    v = truncated_valid(3000, seed=6, share=0.2)
    x[~v] = 0.0  # a typical fill; must not leak into the basis
    stats = isotropic_stats(x, v)
    b = fit_pca_stream(iter_chunks(x, v, 500), stats, PCAConfig(16))
    keep = v.all(1)
    ref = PCA(16, whiten=True, svd_solver="full").fit(stats.normalise(x[keep]).reshape(-1, 160))
    assert b.n_samples == keep.sum() < 3000
    np.testing.assert_allclose(b.components, ref.components_, atol=1e-6)
    np.testing.assert_allclose(b.explained_variance, ref.explained_variance_, rtol=1e-9)


def test_rank_deficient_whitening_refused():
    x = np.random.default_rng(0).normal(size=(10, 160))
    with pytest.raises(ValueError, match="rank"):
        fit_pca_array(x, PCAConfig(16, whiten=True))
    assert fit_pca_array(x, PCAConfig(9, whiten=True)).n_components == 9
