"""Metrics are in metres on the raw ground truth: the codec's full inverse, never the
reference implementation's missing latent de-normalisation."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from latent.fit import fit_codec_arrays
from latent.synthetic import smooth_trajectories
from latent.torch_codec import TorchTrajectoryCodec
from features.schema import EVAL_ALL_M
from models.evaluation import safety_columns, score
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


def _road_with_a_parked_car(agents: int = 1) -> dict[str, np.ndarray]:
    """One scene: the ego at 10 m/s along +x on a straight lane y = 0 (x from -20 to 220 m,
    road edges at |y| = 30 m), a parked car at (30, 0) m; the logged future drives through
    it (only agents_near_path reads it here)."""
    t = (np.arange(80) + 1) * 0.1
    a = {"ego_history": np.zeros((1, 11, 6), np.float32),
         "ego_history_valid": np.ones((1, 11), bool),
         "agents": np.zeros((1, agents, 11), np.float32),
         "agents_valid": np.ones((1, agents), bool),
         "eval_agents_future": np.zeros((1, agents, 80, 2), np.float32),
         "eval_agents_future_heading": np.zeros((1, agents, 80), np.float32),
         "eval_agents_future_valid": np.ones((1, agents, 80), bool),
         "eval_ego_size": np.float32([[4.5, 2.0]]),
         "eval_lanes": np.zeros((1, 12, 10, 2), np.float32),
         "eval_lanes_valid": np.ones((1, 12), bool),
         "eval_road_edges": np.zeros((1, 2, 10, 2), np.float32),
         "eval_road_edges_valid": np.ones((1, 2), bool),
         "eval_map_radius": np.full((1, 2), EVAL_ALL_M, np.float32),
         "future": np.stack([10.0 * t, 0 * t], -1)[None].astype(np.float32),
         "future_valid": np.ones((1, 80), bool)}
    a["ego_history"][0, :, 0] = 10.0 * np.arange(-10, 1) * 0.1
    a["ego_history"][0, :, 2] = 1.0
    a["ego_history"][0, :, 4] = 10.0
    for i in range(12):
        a["eval_lanes"][0, i, :, 0] = np.linspace(-20 + 20 * i, 20 * i, 10)
    for j, y in enumerate((30.0, -30.0)):
        a["eval_road_edges"][0, j] = np.stack([np.linspace(-20, 220, 10), np.full(10, y)], -1)
    a["agents"][0, 0, :2] = (30.0, 0.0)
    a["agents"][0, 0, 4:8] = (1.0, 0.0, 4.5, 2.0)
    a["eval_agents_future"][0, 0] = (30.0, 0.0)
    return a


def test_a_plan_that_collides_and_leaves_the_road_counts_once():
    """Four plans: through the car (collides), through the car then 3 m sideways (both), slow
    then sideways (off-road), slow (neither): collision 2/4, off-road 2/4, collision or
    off-road 3/4 (the sum, 4/4, would count the second plan twice)."""
    t = (np.arange(80) + 1) * 0.1
    plans = np.zeros((1, 4, 80, 2))
    plans[0, :2, :, 0] = 10.0 * t
    plans[0, 2:, :, 0] = 1.0 * t
    plans[0, [1, 2], 50:, 1] = 3.0
    arrays = _road_with_a_parked_car()
    for best, union_best in ((1, 1.0), (3, 0.0)):
        cols = safety_columns(plans, arrays, slice(None), [4, 2],
                              {4: np.array([best]), 2: np.array([0])})
        four = cols[4]
        assert (four["collision_rate"][0], four["offroad_rate"][0]) == (0.5, 0.5)
        assert four["collision_or_offroad_rate"][0] == 0.75
        assert four["collision_or_offroad_best"][0] == union_best
        assert cols[2]["collision_or_offroad_rate"][0] == 1.0     # the first two plans
        assert cols[2]["offroad_rate"][0] == 0.5
