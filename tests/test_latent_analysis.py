"""Analysis table (variance, metre-space error vs k) and the two figures."""

from __future__ import annotations

import numpy as np
import pytest

from latent.analysis import DEFAULT_KS, format_table, reconstruction_table, records_to_columns
from latent.figures import plot_latent_anatomy, plot_reconstruction, select_straight_and_turning
from latent.fit import fit_codec_arrays
from latent.synthetic import smooth_trajectories, truncated_valid


@pytest.fixture(scope="module")
def fitted():
    x = smooth_trajectories(8000, seed=31, noise_m=0.02)
    v = truncated_valid(8000, seed=32, share=0.1)
    return x, v, fit_codec_arrays(x, v)


def test_table_values(fitted):
    x, v, codec = fitted
    recs = reconstruction_table(x, v, codec.isotropic, codec.pca, chunk_size=3000)
    assert [r.n_components for r in recs] == list(DEFAULT_KS)
    r16 = recs[DEFAULT_KS.index(16)]
    err = np.linalg.norm(codec.reconstruct(x) - x, axis=-1)  # via the full codec, incl. latent range
    assert r16.mean_error_m == pytest.approx(err[v].mean(), rel=1e-9)
    assert r16.max_error_m == pytest.approx(err[v].max(), rel=1e-9)
    assert r16.final_mean_error_m == pytest.approx(err[v[:, -1], -1].mean(), rel=1e-9)
    assert r16.n_waypoints == v.sum() and r16.n_samples == len(x)
    for r in recs:
        assert r.explained_variance_ratio == pytest.approx(codec.pca.cumulative_explained_variance_ratio(r.n_components))
    mean = [r.mean_error_m for r in recs]
    assert all(b <= a * (1 + 1e-9) for a, b in zip(mean, mean[1:]))
    assert recs[0].mean_error_m > 1.0 and r16.mean_error_m < 0.03  # 1 component: metres; 16: ~noise
    assert r16.explained_variance_ratio > 0.999
    full = reconstruction_table(x, v, codec.isotropic, codec.pca, ks=[160])[0]
    assert full.max_error_m < 1e-9 and full.explained_variance_ratio == pytest.approx(1.0)
    cols = records_to_columns(recs)
    assert cols["n_components"] == list(DEFAULT_KS) and len(cols["mean_error_m"]) == len(DEFAULT_KS)
    assert format_table(recs).count("\n") == len(recs) + 1
    with pytest.raises(ValueError):
        reconstruction_table(x, v, codec.isotropic, codec.pca, ks=[161])


def test_valid_mask_is_respected(fitted):
    x, v, codec = fitted
    corrupted = x.copy()
    corrupted[~v] = 1e4
    keep = v.all(1)
    a = reconstruction_table(corrupted, v, codec.isotropic, codec.pca, ks=[4, 16], complete_only=True)
    b = reconstruction_table(x[keep], None, codec.isotropic, codec.pca, ks=[4, 16])
    assert a == b
    # All rows: errors only at valid waypoints (here the invalid ones hold the true values).
    c = reconstruction_table(x, v, codec.isotropic, codec.pca, ks=[16])[0]
    err = np.linalg.norm(codec.reconstruct(x) - x, axis=-1)
    assert c.mean_error_m == pytest.approx(err[v].mean(), rel=1e-9) != pytest.approx(err.mean(), rel=1e-6)
    with pytest.raises(ValueError, match="invalid waypoints"):
        reconstruction_table(np.where(v[..., None], x, np.nan), v, codec.isotropic, codec.pca)


def test_polars_friendly(fitted):
    pl = pytest.importorskip("polars")
    x, v, codec = fitted
    df = pl.DataFrame(records_to_columns(reconstruction_table(x[:500], v[:500], codec.isotropic, codec.pca)))
    assert df.shape == (len(DEFAULT_KS), 7) and df["n_components"].to_list() == list(DEFAULT_KS)


def test_figures(tmp_path, fitted):
    x, v, codec = fitted
    recs = reconstruction_table(x[:2000], v[:2000], codec.isotropic, codec.pca)
    p1 = plot_reconstruction(recs, tmp_path / "fig" / "reconstruction.png")
    p2 = plot_latent_anatomy(codec, x, tmp_path / "fig" / "anatomy.png", future_valid=v)
    for p in (p1, p2):
        data = p.read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 20_000


def test_select_straight_and_turning():
    t = np.arange(1, 81) * 0.1
    straight = np.stack([10 * t, 0.01 * t], -1)
    heading = np.clip(t - 3, 0, 1.6) * (np.pi / 2) / 1.6  # a 90 degree left turn between 3 and 4.6 s
    step = 8 * 0.1
    turn = np.stack([np.cumsum(step * np.cos(heading)), np.cumsum(step * np.sin(heading))], -1)
    wiggle = np.stack([10 * t, 2 * np.sin(t)], -1)
    stopped = np.zeros((80, 2))
    futures = np.stack([wiggle, turn, stopped, straight])
    assert select_straight_and_turning(futures) == (3, 1)
