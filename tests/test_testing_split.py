"""WOMD's testing split: the future is withheld. Every track has its 91 states, but those after
the current step (index 10) are invalid (11-byte states: center_z = -1, valid = false).

What the pipeline does with such a split, on synthetic shards whose testing records are
rewritten that way (`_strip_future`): curate measures what it sees (the 1.1 s history) and
rejects with the same filters, features writes the kept samples with no valid future and no
valid goal, stats and pca are fitted on training alone, latents encodes the testing samples
(none complete), and evaluate refuses the split with one line.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import polars as pl
import pytest
import zarr

from features.config import FeatureConfig
from features.dataset import load_split
from features.extract import extract_sample
from features.schema import sample_arrays
from latent.codec import TrajectoryCodec
from pipelines.cli import main
from womd_curation.curation import CurationConfig, curate_scenario
from womd_curation.proto.scenario_pb2 import Scenario as ScenarioProto
from womd_curation.sources import iter_shard
from womd_curation.synthetic import SyntheticConfig, generate_shards
from womd_curation.tfrecord import read_records, write_records

CURRENT = 10
N_TRAIN, N_VAL, N_TEST = 48, 16, 16
# The testing records of this seed, as curate reports them once their future is withheld.
# Four egos stand still during the history and drive off later (records 4, 5, 7, 9): with
# their future they are kept, without it they are `static` (< 1 m between the first and the
# last valid state, which are now both in the history).
TEST_SEED = 36
EXPECT_TEST_REASONS = {None: 9, "static": 6, "ego_invalid_at_current": 1}
EXPECT_STATIC_ONLY_WITHOUT_FUTURE = [4, 5, 7, 9]


def _strip_future(src: Path, dst: Path) -> int:
    """Rewrite a shard as WOMD's testing split has it: states after CURRENT invalid, with only
    center_z = -1 and valid = false set. Returns the number of records."""
    out = []
    for rec in read_records(src):
        s = ScenarioProto.FromString(rec.data)
        assert s.current_time_index == CURRENT and len(s.timestamps_seconds) == 91
        for track in s.tracks:
            for state in track.states[CURRENT + 1:]:
                state.Clear()
                state.center_z = -1.0
                state.valid = False
                assert state.ByteSize() == 9 + 2  # as real invalid states (WOMD_FORMAT.md)
        out.append(s.SerializeToString())
    return write_records(dst, out)


def _run(*args: str | Path) -> int:
    return main([str(a) for a in args])


@pytest.fixture(scope="module")
def root(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("testing_split")
    generate_shards(root / "in" / "training", SyntheticConfig(num_scenarios=N_TRAIN, num_shards=2, seed=21))
    generate_shards(root / "in" / "validation", SyntheticConfig(num_scenarios=N_VAL, num_shards=1, seed=22))
    # The same dataset without a testing split, to show that nothing fitted depends on it.
    shutil.copytree(root / "in", root / "in_no_testing")
    (full,) = generate_shards(root / "full_testing",
                              SyntheticConfig(num_scenarios=N_TEST, num_shards=1, seed=TEST_SEED))
    (root / "in" / "testing").mkdir()
    assert _strip_future(full, root / "in" / "testing" / full.name) == N_TEST
    for inp, art in (("in", "art"), ("in_no_testing", "art_no_testing")):
        assert _run("run", "data", "--input", root / inp, "--artifacts", root / art,
                    "--workers", "1", "--no-progress") == 0
    return root


def _dir(art: Path, stage: str) -> Path:
    (d,) = [p for p in (art / stage).iterdir() if not p.name.startswith(".")]
    return d


def _manifest(art: Path, stage: str) -> dict:
    return json.loads((_dir(art, stage) / "manifest.json").read_text())


def _scenarios(shard: Path) -> list:
    return [r.scenario for r in iter_shard(shard)]


def _full_and_stripped(root: Path) -> tuple[list, list]:
    (full,) = sorted((root / "full_testing").glob("*.tfrecord*"))
    (stripped,) = sorted((root / "in" / "testing").glob("*.tfrecord*"))
    return _scenarios(full), _scenarios(stripped)


def test_the_rewritten_records_have_no_future(root):
    full, stripped = _full_and_stripped(root)
    for f, s in zip(full, stripped, strict=True):
        assert s.tracks.valid.shape == f.tracks.valid.shape == (f.num_tracks, 91)
        assert not s.tracks.valid[:, CURRENT + 1:].any()
        assert f.tracks.valid[:, CURRENT + 1:].any()
        np.testing.assert_array_equal(s.tracks.valid[:, :CURRENT + 1], f.tracks.valid[:, :CURRENT + 1])
        np.testing.assert_array_equal(s.tracks.x[:, :CURRENT + 1], f.tracks.x[:, :CURRENT + 1])
        assert (s.tracks.x[:, CURRENT + 1:] == 0).all()


def test_curate_has_one_row_per_testing_record_and_its_reasons(root):
    art = root / "art"
    report = pl.read_parquet(_dir(art, "curate") / "curation.parquet")
    counts = _manifest(art, "curate")["counts"]
    assert report.height == counts["rows"] == counts["records"] == N_TRAIN + N_VAL + N_TEST
    assert counts["kept"] + counts["rejected"] + counts["corrupt"] == counts["records"]
    assert counts["corrupt"] == 0
    test = report.filter(pl.col("split") == "testing").sort("record_index")
    assert test["record_index"].to_list() == list(range(N_TEST))
    assert test["scenario_id"].null_count() == 0
    assert test["kept"].sum() == counts["kept_by_split"]["testing"]
    reasons = dict(test.group_by("reject_reason").len().iter_rows())
    assert reasons == EXPECT_TEST_REASONS
    # What curate measured is what the history holds: at most 11 valid ego states, and the
    # trailing invalid future is not a gap (a gap lies between two valid states).
    assert test["ego_num_valid"].max() <= CURRENT + 1
    assert (test.filter(pl.col("kept"))["ego_num_valid"] == CURRENT + 1).all()
    assert "gap_too_long" not in reasons

    # The same records with their future, through the same filters.
    full, stripped = _full_and_stripped(root)
    config = CurationConfig()
    with_future = [curate_scenario(s, config)[0] for s in full]
    without = [curate_scenario(s, config)[0] for s in stripped]
    assert [r["reject_reason"] for r in without] == test["reject_reason"].to_list()
    for i, (f, s, row) in enumerate(zip(full, without, test.iter_rows(named=True))):
        assert row["ego_displacement_m"] == pytest.approx(s["ego_displacement_m"], nan_ok=True)
        sdc = f.sdc_track_index
        hist = f.tracks.valid[sdc, :CURRENT + 1]
        xy = f.tracks.positions()[sdc, :CURRENT + 1][hist]
        history_displacement = float(np.linalg.norm(xy[-1] - xy[0])) if len(xy) else float("nan")
        assert row["ego_displacement_m"] == pytest.approx(history_displacement, abs=1e-6, nan_ok=True)
        assert row["max_consecutive_invalid"] <= with_future[i]["max_consecutive_invalid"]
        # `static` on testing means: the ego moved < 1 m during the history.
        assert (row["reject_reason"] == "static") == (
            row["ego_valid_at_current"] and history_displacement < 1.0)
    lost = [i for i, (f, s) in enumerate(zip(with_future, without))
            if f["kept"] and not s["kept"]]
    assert lost == EXPECT_STATIC_ONLY_WITHOUT_FUTURE
    assert all(without[i]["reject_reason"] == "static" for i in lost)
    assert all(with_future[i]["ego_displacement_m"] > 1.0 for i in lost)
    # Nothing is kept without the future that the future would have rejected.
    assert not [i for i, (f, s) in enumerate(zip(with_future, without)) if s["kept"] and not f["kept"]]


def test_features_testing_samples_have_no_future_no_goal_and_are_finite(root):
    art = root / "art"
    report = pl.read_parquet(_dir(art, "curate") / "curation.parquet")
    kept = report.filter((pl.col("split") == "testing") & pl.col("kept"))
    index = pl.read_parquet(_dir(art, "features") / "index.parquet").filter(pl.col("split") == "testing")
    n = kept.height
    assert n == EXPECT_TEST_REASONS[None]
    assert _manifest(art, "features")["counts"]["samples_by_split"]["testing"] == n
    assert index["record_index"].to_list() == kept["record_index"].to_list()
    assert index["sample_index"].to_list() == list(range(n))
    group = zarr.open_group(_dir(art, "features") / "samples.zarr" / "testing", mode="r")
    assert group.attrs["num_samples"] == n
    data = load_split(_dir(art, "features") / "samples.zarr" / "testing")
    for spec in sample_arrays():
        assert data[spec.name].shape == (n, *spec.shape) and data[spec.name].dtype == spec.dtype
        if spec.dtype.kind == "f":
            assert np.isfinite(data[spec.name]).all(), spec.name
    assert not data["future_valid"].any()
    assert not data["goal_route_valid"].any() and not data["goal_endpoint_valid"].any()
    # No future: it holds the current state (the origin of the ego frame), goals are zeros.
    assert not data["future"].any() and not data["future_heading"].any()
    assert not data["goal_route"].any() and not data["goal_endpoint"].any()
    # The context is there: the ego at the origin heading +x, its history, agents and map.
    np.testing.assert_allclose(data["ego_history"][:, -1, :4], np.tile([0, 0, 1, 0], (n, 1)), atol=1e-5)
    assert data["ego_history_valid"].all()
    assert data["agents_valid"].any(1).all() and data["map_valid"].any(1).all()
    assert (index["num_future_valid"] == 0).all() and (index["future_path_length_m"] == 0).all()
    assert (index["heading_change_rad"] == 0).all()
    # A sample with no valid future is classed "stationary" (features/summary.py), whatever
    # its speed: every testing sample, though these egos drive at several m/s.
    assert (index["maneuver"] == "stationary").all()
    assert index["ego_speed_mps"].min() > 2.0

    # The context does not depend on the withheld future: the same egos with their future
    # give the same history, agents (parked flags included) and map.
    full, _ = _full_and_stripped(root)
    config = FeatureConfig.from_mapping(_manifest(art, "features")["config"])
    for row in index.iter_rows(named=True):
        ref = extract_sample(full[row["record_index"]], row["ego_track_index"], config)
        i = row["sample_index"]
        assert ref["future_valid"].any()
        for name in ("ego_history", "ego_history_valid", "agents", "agents_valid", "map", "map_valid"):
            np.testing.assert_array_equal(data[name][i], ref[name], err_msg=name)


def test_stats_and_pca_are_fitted_on_training_alone(root):
    with_t, without = root / "art", root / "art_no_testing"
    assert _manifest(with_t, "features")["fingerprint"] != _manifest(without, "features")["fingerprint"]
    assert "testing" not in _manifest(without, "features")["counts"]["samples_by_split"]
    assert _manifest(with_t, "stats")["counts"] == _manifest(without, "stats")["counts"]
    assert (_dir(with_t, "stats") / "isotropic.json").read_bytes() == \
        (_dir(without, "stats") / "isotropic.json").read_bytes()
    a, b = _manifest(with_t, "pca")["counts"], _manifest(without, "pca")["counts"]
    assert a.pop("analysis_skipped_splits") == ["testing"] and "analysis_skipped_splits" not in b
    assert a == b and not any(k.startswith("testing") for k in a)
    codec_a, codec_b = _dir(with_t, "pca") / "codec", _dir(without, "pca") / "codec"
    names = sorted(p.name for p in codec_a.iterdir())
    assert names == sorted(p.name for p in codec_b.iterdir()) and names
    for name in names:
        assert (codec_a / name).read_bytes() == (codec_b / name).read_bytes(), name
    # The analysis covers the splits with complete futures; testing has none.
    analysis = pl.read_parquet(_dir(with_t, "pca") / "analysis.parquet")
    assert sorted(analysis["split"].unique().to_list()) == ["training", "validation"]
    assert analysis.equals(pl.read_parquet(_dir(without, "pca") / "analysis.parquet"))
    assert "nothing to analyse" in (_dir(with_t, "pca") / "analysis_testing.md").read_text()


def test_latents_testing_split_is_encoded_and_never_complete(root):
    art = root / "art"
    counts = _manifest(art, "latents")["counts"]
    n = EXPECT_TEST_REASONS[None]
    assert counts["testing"] == {"samples": n, "complete": 0, "complete_inside_unit_box": 0}
    group = zarr.open_group(_dir(art, "latents") / "latents.zarr" / "testing", mode="r")
    z, complete = group["z_norm"][:], group["complete"][:]
    assert z.shape == (n, 16) and np.isfinite(z).all()
    assert complete.shape == (n,) and not complete.any()
    # Every testing future is the held current position (zeros): one and the same latent.
    codec = TrajectoryCodec.load(_dir(art, "pca") / "codec")
    np.testing.assert_allclose(z, np.tile(codec.encode(np.zeros((80, 2))), (n, 1)), atol=1e-6)
    # The other splits are encoded exactly as without a testing split.
    other = _dir(root / "art_no_testing", "latents") / "latents.zarr"
    for split in ("training", "validation"):
        a = zarr.open_group(_dir(art, "latents") / "latents.zarr" / split, mode="r")
        b = zarr.open_group(other / split, mode="r")
        np.testing.assert_array_equal(a["z_norm"][:], b["z_norm"][:])
        np.testing.assert_array_equal(a["complete"][:], b["complete"][:])
    assert {k: v for k, v in counts.items() if k != "testing"} == \
        _manifest(root / "art_no_testing", "latents")["counts"]


def test_evaluate_refuses_the_testing_split(root, capsys):
    """Refused before any model lookup or staging: one line, exit 1, nothing written."""
    art = root / "art"
    capsys.readouterr()
    assert _run("run", "evaluate", "--artifacts", art, "--set", "train.preset=demo",
                "--set", "evaluate.split=testing") == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "testing" in err[0] and "ground-truth" in err[0]
    assert not (art / "evaluate").exists()
