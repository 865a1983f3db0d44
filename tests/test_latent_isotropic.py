"""Isotropic stats: values, streaming = one-shot, robust quantile bounds, JSON round trip."""

from __future__ import annotations

import json

import numpy as np
import pytest

from latent.arrays import iter_chunks
from latent.isotropic import IsotropicAccumulator, IsotropicConfig, IsotropicStats, fit_isotropic, isotropic_stats
from latent.quantile_sketch import QuantileSketch
from latent.synthetic import smooth_trajectories, truncated_valid


@pytest.fixture(scope="module")
def data() -> tuple[np.ndarray, np.ndarray]:
    x = smooth_trajectories(5000, seed=3, noise_m=0.02)
    v = truncated_valid(5000, seed=4, share=0.3)
    # Invalid waypoints hold garbage that must be ignored.
    x[~v] = np.where(np.arange((~v).sum())[:, None] % 2 == 0, 1e6, np.nan)
    return x, v


def test_values_are_min_max_of_valid_waypoints(data):
    x, v = data
    s = isotropic_stats(x, v)
    vals = x[v]  # (n_valid, 2): x and y pooled
    assert s.min == vals.min() and s.max == vals.max()
    assert s.data_min == s.min and s.data_max == s.max
    assert s.n_waypoints == v.sum() and s.n_samples == len(x) and s.n_samples_with_valid == len(x)
    assert s.method == "minmax"
    # One scalar for both axes: the min is the min over x and y together.
    assert s.min == min(x[..., 0][v].min(), x[..., 1][v].min())


def test_normalise_formula_and_round_trip(data):
    x, v = data
    s = isotropic_stats(x, v)
    xn = s.normalise(x[v])
    np.testing.assert_allclose(xn, 2 * (x[v] - s.min) / (s.max - s.min) - 1, rtol=0, atol=0)
    assert xn.min() == -1.0 and xn.max() == 1.0
    np.testing.assert_allclose(s.denormalise(xn), x[v], rtol=0, atol=1e-12)


@pytest.mark.parametrize("chunk_size", [1, 7, 999, 5000])
def test_streaming_identical_to_one_shot(data, chunk_size):
    x, v = data
    assert fit_isotropic(iter_chunks(x, v, chunk_size)) == isotropic_stats(x, v)


def test_merge_of_shards_identical(data):
    x, v = data
    cfg = IsotropicConfig(0.001, 0.999)
    parts = []
    for fut, val in iter_chunks(x, v, 1234):
        acc = IsotropicAccumulator(cfg)
        acc.update(fut, val)
        parts.append(acc)
    total = IsotropicAccumulator(cfg)
    for p in reversed(parts):  # any merge order
        total.merge(p)
    assert total.result() == isotropic_stats(x, v, cfg)


def test_robust_quantile_bounds(data):
    x, v = data
    cfg = IsotropicConfig(lower_quantile=0.01, upper_quantile=0.99)
    s = isotropic_stats(x, v, cfg)
    vals = x[v].ravel()
    for got, q in ((s.min, 0.01), (s.max, 0.99)):
        exact = np.quantile(vals, q, method="lower")
        assert abs(got - exact) <= 1e-4 * abs(exact) + 1e-12
    assert s.data_min == vals.min() and s.data_max == vals.max()
    assert s.data_min < s.min < s.max < s.data_max
    assert fit_isotropic(iter_chunks(x, v, 321), cfg) == s  # chunking-independent, exactly


def test_sketch_accuracy_on_mixed_signs():
    rng = np.random.default_rng(0)
    vals = np.concatenate([rng.normal(0, 30, 20000), np.zeros(50), rng.uniform(-1e-8, 1e-8, 50)])
    sk = QuantileSketch(1e-3)
    for part in np.array_split(vals, 13):
        sk.add(part)
    for q in (0.0, 0.001, 0.1, 0.37, 0.5, 0.9, 0.999, 1.0):
        exact = np.quantile(vals, q, method="lower")
        assert abs(sk.quantile(q) - exact) <= 1e-3 * abs(exact) + sk.min_abs


def test_json_round_trip(tmp_path, data):
    x, v = data
    s = isotropic_stats(x, v, IsotropicConfig(0.001, 0.999))
    d = json.loads(json.dumps(s.to_dict()))
    assert IsotropicStats.from_dict(d) == s
    s.save_json(tmp_path / "iso.json")
    assert IsotropicStats.load_json(tmp_path / "iso.json") == s


def test_all_invalid_chunks_and_errors(data):
    x, v = data
    acc = IsotropicAccumulator()
    acc.update(x[:10], np.zeros((10, 80), bool))
    with pytest.raises(ValueError, match="no valid waypoint"):
        acc.result()
    acc.update(x[:100], v[:100])
    assert acc.result().n_samples == 110 and acc.result().n_samples_with_valid == 100
    with pytest.raises(ValueError, match="shape"):
        isotropic_stats(x[:, :79], None)
    with pytest.raises(ValueError, match="non-finite"):
        isotropic_stats(x, None)  # garbage at the (now valid) invalid waypoints
    with pytest.raises(ValueError):
        IsotropicConfig(lower_quantile=0.1)
    with pytest.raises(ValueError):
        IsotropicStats(1.0, 1.0, 1.0, 1.0, 1, 1, 1)
