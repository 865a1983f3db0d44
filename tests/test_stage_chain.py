"""The chain curate -> features -> stats -> pca -> latents on synthetic shards: values, not shapes."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import polars as pl
import pytest
import zarr
from sklearn.decomposition import PCA

from features.dataset import SampleDataset, load_split
from features.schema import sample_arrays
from latent.codec import TrajectoryCodec
from pipelines.cli import main
from womd_curation.synthetic import SyntheticConfig, generate_shards


@pytest.fixture(scope="module")
def chain(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("chain")
    generate_shards(root / "in" / "training", SyntheticConfig(num_scenarios=240, num_shards=3, seed=11))
    generate_shards(root / "in" / "validation", SyntheticConfig(num_scenarios=40, num_shards=1, seed=12))
    assert main(["run", "data", "--input", str(root / "in"), "--artifacts", str(root / "art"),
                 "--workers", "2", "--no-progress"]) == 0
    return root / "art"


def _dir(art: Path, stage: str) -> Path:
    (d,) = [p for p in (art / stage).iterdir() if not p.name.startswith(".")]
    return d


def _manifest(art: Path, stage: str) -> dict:
    return json.loads((_dir(art, stage) / "manifest.json").read_text())


def test_one_sample_per_kept_row_in_report_order(chain):
    report = pl.read_parquet(_dir(chain, "curate") / "curation.parquet")
    index = pl.read_parquet(_dir(chain, "features") / "index.parquet")
    kept = report.filter(pl.col("kept"))
    assert index.height == kept.height == _manifest(chain, "features")["counts"]["samples"]
    assert index.select("split", "shard", "record_index", "ego_track_index").rows() == \
        kept.select("split", "shard", "record_index", "ego_track_index").rows()
    for split, n in index["split"].value_counts().iter_rows():
        rows = index.filter(pl.col("split") == split)
        assert rows["sample_index"].to_list() == list(range(n))
    assert index["sample_id"].n_unique() == index.height


def test_store_arrays_match_the_schema_and_are_finite(chain):
    store = _dir(chain, "features") / "samples.zarr"
    for split in ("training", "validation"):
        group = zarr.open_group(store / split, mode="r")
        n = group.attrs["num_samples"]
        for spec in sample_arrays():
            arr = group[spec.name]
            assert arr.shape == (n, *spec.shape) and arr.dtype == spec.dtype
            raw = arr.chunks[0] * int(np.prod(spec.shape)) * spec.dtype.itemsize
            assert raw <= 4 * 2**20 or arr.chunks[0] == 64
            if spec.dtype.kind == "f":
                assert np.isfinite(arr[:]).all(), spec.name
    data = load_split(store / "training")
    # the ego is at the origin heading along +x at the current step
    np.testing.assert_allclose(data["ego_history"][:, -1, :4], np.tile([0, 0, 1, 0], (len(data["future"]), 1)), atol=1e-5)
    # masks zero their padding
    assert not data["agents"][~data["agents_valid"]].any()
    assert not data["map"][~data["map_valid"]].any()
    # the index's scalars agree with the arrays
    index = pl.read_parquet(_dir(chain, "features") / "index.parquet").filter(pl.col("split") == "training")
    speed = np.hypot(data["ego_history"][:, -1, 4], data["ego_history"][:, -1, 5])
    np.testing.assert_allclose(index["ego_speed_mps"].to_numpy(), speed, rtol=1e-5, atol=1e-5)
    assert (index["num_agents"].to_numpy() == data["agents_valid"].sum(1)).all()
    # the Dataset returns the same values as the store
    ds = SampleDataset(store / "training")
    item = ds[len(ds) - 1]
    np.testing.assert_array_equal(item["future"].numpy(), data["future"][-1])


def test_stats_are_the_isotropic_min_max_of_training_futures(chain):
    data = load_split(_dir(chain, "features") / "samples.zarr" / "training")
    fut = data["future"].astype(np.float64)[data["future_valid"]]
    stats = json.loads((_dir(chain, "stats") / "isotropic.json").read_text())
    counts = _manifest(chain, "stats")["counts"]
    assert counts["min_m"] == pytest.approx(fut.min()) and counts["max_m"] == pytest.approx(fut.max())
    assert stats["min"] == counts["min_m"] and counts["n_waypoints"] == len(fut)


def test_pca_codec_matches_sklearn_and_latents_match_the_codec(chain):
    data = load_split(_dir(chain, "features") / "samples.zarr" / "training")
    codec = TrajectoryCodec.load(_dir(chain, "pca") / "codec")
    complete = data["future_valid"].all(1)
    fut = data["future"][complete].astype(np.float64)
    s = codec.isotropic
    flat = (2 * (fut - s.min) / (s.max - s.min) - 1).reshape(len(fut), -1)
    ref = PCA(n_components=16, whiten=True, svd_solver="full").fit(flat)
    rec_ref = (ref.inverse_transform(ref.transform(flat)).reshape(fut.shape) + 1) / 2 * (s.max - s.min) + s.min
    np.testing.assert_allclose(codec.decode(codec.encode(fut)), rec_ref, atol=1e-6)
    z_train = codec.encode(fut)
    assert np.abs(z_train).max() <= 1 + 1e-9  # latent range fitted on exactly these
    counts = _manifest(chain, "pca")["counts"]
    assert counts["fit_samples"] == len(fut) and counts["variance_kept"] > 0.999
    err = np.linalg.norm(codec.decode(z_train) - fut, axis=-1).mean()
    assert counts["training_mean_error_m"] == pytest.approx(err, rel=1e-6)
    analysis = pl.read_parquet(_dir(chain, "pca") / "analysis.parquet")
    assert analysis["n_components"].unique().sort().to_list() == [1, 2, 4, 6, 8, 12, 16, 24, 32]
    assert (analysis.filter(pl.col("split") == "training").sort("n_components")["mean_error_m"].diff().drop_nulls() <= 1e-9).all()
    for name in ("reconstruction.png", "latent_anatomy.png"):
        assert (_dir(chain, "pca") / name).stat().st_size > 10_000
    # every split is encoded with the training codec
    latents = _dir(chain, "latents") / "latents.zarr"
    for split in ("training", "validation"):
        split_data = load_split(_dir(chain, "features") / "samples.zarr" / split)
        z = zarr.open_group(latents / split, mode="r")["z_norm"][:]
        np.testing.assert_allclose(z, codec.encode(split_data["future"].astype(np.float64)), atol=1e-6)
        assert (zarr.open_group(latents / split, mode="r")["complete"][:] == split_data["future_valid"].all(1)).all()


def test_rerun_is_all_cache_hits(chain, capsys):
    in_dir = chain.parent / "in"
    assert main(["run", "data", "--input", str(in_dir), "--artifacts", str(chain), "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert out.count("cache hit") == 5
    assert main(["verify", "--artifacts", str(chain)]) == 0
