"""Corrupt and hostile input, one test per case.

Every case is one shard (`<case>.tfrecord`, a few records around the damaged one). All cases
are curated together (``--on-error skip`` and ``fail``) and featurised once; each error case
is also curated alone with ``--on-error fail``. For every case:

- ``--on-error fail``: a corrupt record stops the run with one line naming the file, the
  record and its byte offset, and the cause (exit 1); data that is only unusable (no tracks,
  a bad ego, ...) is not an error: it is a rejected row with its reason (exit 0);
- ``--on-error skip``: the corrupt record is a row with reason ``corrupt: <cause>``;
- no intact record is lost (every intact record is a row with its scenario_id, also the ones
  behind a corrupt header or a corrupt stretch of the file);
- accounting: kept + rejected + corrupt = records read, in the report and in the manifest;
- the features stage runs on the result and never writes NaN or inf.
"""

from __future__ import annotations

import math
import shutil
from pathlib import Path

import numpy as np
import polars as pl
import pytest
import zarr

from _corrupt_cases import Case, framing_cases, kept_scenarios, scenario_cases
from _reliability import dask_cluster, only, run_stage
from womd_curation.tfrecord import frame_record


@pytest.fixture(scope="module")
def matrix(tmp_path_factory):
    root = tmp_path_factory.mktemp("corrupt")
    good = kept_scenarios()
    cases = framing_cases(good)
    base = good[3]
    for name, (scenario, row) in scenario_cases(base).items():
        records = [good[0], scenario, good[1]]
        if name == "headings_outside_pi":
            records = [base, scenario, good[1]]  # the same scene with wrapped headings first
        data = b"".join(frame_record(r.SerializeToString()) for r in records)
        cases[name] = Case(data, ["kept", row, "kept"], [r.scenario_id for r in records])
    every = root / "all" / "training"
    every.mkdir(parents=True)
    for name, case in cases.items():
        one = root / "one" / name
        one.mkdir(parents=True)
        (one / case.file_name).write_bytes(case.data)
        (every / f"{name}.{case.file_name}").write_bytes(case.data)
    sound = root / "sound" / "training"  # the cases that are not an error
    sound.mkdir(parents=True)
    for name, case in cases.items():
        if case.error is None:
            shutil.copy(every / f"{name}.{case.file_name}", sound)
    with dask_cluster(1) as address:
        skip_art, fail_art = root / "skip", root / "fail"
        skipped = run_stage("curate", skip_art, "--input", root / "all", "--scheduler", address,
                            "--on-error", "skip")
        assert skipped.rc == 0, skipped.err
        failed_all = run_stage("curate", fail_art, "--input", root / "all", "--scheduler",
                               address)
        sound_run = run_stage("curate", root / "sound-art", "--input", root / "sound",
                              "--scheduler", address)
        assert sound_run.rc == 0, sound_run.err
        feats = run_stage("features", skip_art, "--scheduler", address)
        assert feats.rc == 0, feats.err
        yield {"root": root, "cases": cases, "address": address, "skip_art": skip_art,
               "fail_all": failed_all, "fail_art": fail_art, "sound_art": root / "sound-art"}


def _report(art: Path) -> pl.DataFrame:
    m = only(art, "curate")
    return pl.read_parquet(art / "curate" / m.fingerprint / "curation.parquet")


def _rows_of(report: pl.DataFrame, name: str, case: Case) -> pl.DataFrame:
    return report.filter(pl.col("shard") == f"training/{name}.{case.file_name}") \
        .sort("record_index")


def _samples(art: Path) -> tuple[pl.DataFrame, zarr.Group]:
    m = only(art, "features")
    path = art / "features" / m.fingerprint
    return pl.read_parquet(path / "index.parquet"), zarr.open_group(path / "samples.zarr",
                                                                    mode="r")


def _verdict(row: dict) -> str:
    if row["kept"]:
        return "kept"
    reason = row["reject_reason"]
    return "corrupt" if reason.startswith("corrupt: ") else reason


def _case_names() -> list[str]:
    framing = ["truncated_mid_length", "truncated_mid_data", "flipped_bit_in_length",
               "flipped_bit_in_length_crc", "flipped_bit_in_data", "flipped_bit_in_data_crc",
               "zero_filled_record", "garbage_between_records", "garbage_file",
               "zero_length_record", "garbage_bytes_record", "other_protobuf_record",
               "gzip_truncated"]
    scenario = ["no_tracks", "sdc_index_out_of_range", "sdc_index_negative",
                "ego_fewer_than_91_states", "ego_more_than_91_states",
                "others_fewer_than_91_states", "others_more_than_91_states", "ego_nan_position",
                "ego_inf_position", "ego_huge_finite_position", "ego_nan_heading",
                "ego_nan_in_invalid_states_only", "others_nan_inf_states",
                "headings_outside_pi", "duplicate_object_ids", "zero_map_features",
                "lanes_with_a_single_point", "nan_inf_and_huge_map_points",
                "ego_not_valid_at_current"]
    return framing + scenario


def test_the_case_list_is_the_matrix(matrix):
    assert sorted(matrix["cases"]) == sorted(_case_names())


@pytest.mark.parametrize("name", _case_names())
def test_case(matrix, name):
    case = matrix["cases"][name]
    rows = _rows_of(_report(matrix["skip_art"]), name, case)

    # --on-error skip: one row per record read, each with its verdict; nothing intact lost.
    assert rows.height == len(case.rows)
    assert [_verdict(r) for r in rows.iter_rows(named=True)] == case.rows
    assert rows["record_index"].to_list() == list(range(len(case.rows)))
    for row, sid in zip(rows.iter_rows(named=True), case.ids):
        assert row["scenario_id"] == sid
    corrupt = rows.filter(pl.col("reject_reason").str.starts_with("corrupt: "))
    if case.error is not None:
        index, offset, cause = case.error
        first = corrupt.row(0, named=True)
        assert (first["record_index"], first["byte_offset"]) == (index, offset)
        assert cause in first["reject_reason"] and "\n" not in first["reject_reason"]
        if "cause" in case.notes:
            assert case.notes["cause"] in first["reject_reason"]

    # --on-error fail: the case alone.
    one = matrix["root"] / "one" / name
    art = matrix["root"] / "fail-one" / name
    r = run_stage("curate", art, "--input", one, "--scheduler", matrix["address"])
    if case.error is None:  # not an error: the same rows as with skip
        assert r.rc == 0, r.err
        alone = _report(art).sort("record_index")
        assert alone.drop("split", "shard").equals(rows.drop("split", "shard"))
        assert _rows_of(_report(matrix["sound_art"]), name, case).equals(rows)
    else:
        index, offset, cause = case.error
        path = one / case.file_name
        r.assert_one_line_error(1, f"{path} record {index} at byte {offset}: ", cause)
        assert not (art / "curate").exists() or not list((art / "curate").glob("[!.]*"))


def test_accounting_kept_rejected_corrupt_is_records_read(matrix):
    report = _report(matrix["skip_art"])
    read = sum(len(c.rows) for c in matrix["cases"].values())
    counts = only(matrix["skip_art"], "curate").counts
    kept = report["kept"].sum()
    corrupt = report.filter(pl.col("reject_reason").str.starts_with("corrupt: ")).height
    rejected = report.height - kept - corrupt
    assert report.height == read == counts["records"] == counts["rows"]
    assert (counts["kept"], counts["rejected"], counts["corrupt"]) == (kept, rejected, corrupt)
    assert kept + rejected + corrupt == read
    assert sum(counts["rejected_by_reason"].values()) == rejected
    expected_corrupt = sum(c.rows.count("corrupt") for c in matrix["cases"].values())
    assert corrupt == expected_corrupt
    # Records lost: every intact record the test wrote is a non-corrupt row.
    written = {sid for c in matrix["cases"].values() for sid in c.ids if sid is not None}
    present = set(report.filter(~pl.col("reject_reason").str.starts_with("corrupt: ")
                                .fill_null(False))["scenario_id"].to_list())
    assert written == present


def test_fail_mode_on_everything_stops_at_the_first_corrupt_shard(matrix):
    r = matrix["fail_all"]
    r.assert_one_line_error(1, "record ", " at byte ")
    assert not list((matrix["fail_art"] / "curate").glob("[!.]*"))


def test_features_never_write_nan_or_inf_and_cover_every_kept_row(matrix):
    index, group = _samples(matrix["skip_art"])
    report = _report(matrix["skip_art"])
    assert index.height == report["kept"].sum()
    for split in group.group_keys():
        for name, arr in group[split].arrays():
            a = arr[:]
            if a.dtype.kind == "f":
                assert np.isfinite(a).all(), (split, name)
    counts = only(matrix["skip_art"], "features").counts
    assert counts["samples"] == index.height


def _sample(matrix, name: str, record: int) -> dict[str, np.ndarray]:
    index, group = _samples(matrix["skip_art"])
    case = matrix["cases"][name]
    row = index.filter((pl.col("shard") == f"training/{name}.{case.file_name}")
                       & (pl.col("record_index") == record)).row(0, named=True)
    g = group[row["split"]]
    return {k: a[row["sample_index"]] for k, a in g.arrays()} | {"row": row}


def test_hostile_content_gives_the_expected_samples(matrix):
    # Agents with NaN/inf states are left out; the ego's sample is still whole.
    s = _sample(matrix, "others_nan_inf_states", 1)
    assert s["row"]["num_agents"] == 0 and not s["agents_valid"].any()
    assert s["future_valid"].any()
    # No map features: no map polylines.
    s = _sample(matrix, "zero_map_features", 1)
    assert s["row"]["num_map_polylines"] == 0 and not s["map_valid"].any()
    # Corrupt map points drop their features only.
    s = _sample(matrix, "nan_inf_and_huge_map_points", 1)
    assert 0 < s["row"]["num_map_polylines"] and np.abs(s["map"]).max() < 1e4
    # Unwrapped headings (2 pi k added) give the features of the wrapped ones.
    plain = _sample(matrix, "headings_outside_pi", 0)
    shifted = _sample(matrix, "headings_outside_pi", 1)
    for key in ("ego_history", "agents", "map", "future", "future_heading", "goal_route"):
        np.testing.assert_allclose(shifted[key], plain[key], atol=2e-3, err_msg=key)
    assert (np.abs(shifted["future_heading"]) <= math.pi).all()


def _first_corrupt(matrix) -> tuple[str, int, int]:
    report = _report(matrix["skip_art"])
    row = report.filter(pl.col("reject_reason").str.starts_with("corrupt: ")).row(0, named=True)
    return row["shard"], row["record_index"], row["byte_offset"]


def test_fail_mode_does_not_accept_what_a_skip_run_recorded(matrix):
    """A cache hit on (or a resume from) a --on-error skip run fails as a fresh run would."""
    shard, index, offset = _first_corrupt(matrix)
    path = matrix["root"] / "all" / shard
    r = run_stage("curate", matrix["skip_art"], "--input", matrix["root"] / "all",
                  "--scheduler", matrix["address"])
    r.assert_one_line_error(1, f"{path} record {index} at byte {offset}: ", "--on-error skip")
    assert only(matrix["skip_art"], "curate").counts["corrupt"]  # the skip artifact stays


def test_fail_mode_does_not_commit_partials_a_skip_run_left(matrix, tmp_path, monkeypatch):
    import errno
    import os

    art = tmp_path / "art"
    real_rename = os.rename

    def rename(src, dst, *a, **k):  # the skip run dies at its final commit
        if str(src).endswith("/out"):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return real_rename(src, dst, *a, **k)

    with monkeypatch.context() as m:
        m.setattr(os, "rename", rename)
        r = run_stage("curate", art, "--input", matrix["root"] / "all", "--scheduler",
                      matrix["address"], "--on-error", "skip")
    r.assert_one_line_error(1, "No space left on device")
    shard, index, offset = _first_corrupt(matrix)
    r = run_stage("curate", art, "--input", matrix["root"] / "all", "--scheduler",
                  matrix["address"])
    r.assert_one_line_error(1, f"record {index} at byte {offset}: ", "--on-error skip")
    assert "resuming" in r.err and not list((art / "curate").glob("[!.]*"))
    r = run_stage("curate", art, "--input", matrix["root"] / "all", "--scheduler",
                  matrix["address"], "--on-error", "skip")
    assert r.rc == 0 and _report(art).equals(_report(matrix["skip_art"]))


def test_per_record_accounting_with_every_track_to_predict_as_ego(matrix, tmp_path):
    art = tmp_path / "ttp"
    r = run_stage("curate", art, "--input", matrix["root"] / "all", "--scheduler",
                  matrix["address"], "--on-error", "skip", "--set", "curate.ego=tracks_to_predict")
    assert r.rc == 0, r.err
    report = _report(art)
    counts = only(art, "curate").counts
    read = sum(len(c.rows) for c in matrix["cases"].values())
    records = report.select("shard", "record_index").unique()
    assert records.height == counts["records"] == read  # every record has a row
    assert report.height == counts["rows"] > read  # several candidates per scenario
    corrupt = report.filter(pl.col("reject_reason").str.starts_with("corrupt: ")).height
    assert counts["kept"] + counts["rejected"] + counts["corrupt"] == report.height
    assert counts["corrupt"] == corrupt == sum(c.rows.count("corrupt")
                                               for c in matrix["cases"].values())
    r = run_stage("features", art, "--scheduler", matrix["address"])
    assert r.rc == 0, r.err
    index, group = _samples(art)
    assert index.height == report["kept"].sum()
    assert index.select("split", "sample_index").is_unique().all()
    for split in group.group_keys():
        for name, arr in group[split].arrays():
            if arr.dtype.kind == "f":
                assert np.isfinite(arr[:]).all(), (split, name)


def test_the_error_is_one_line_on_the_default_cluster_too(matrix):
    """Through `--workers` (a LocalCluster of this run): the workers' own logs of the failed
    task are not printed, only the one line (checked on the process's real stderr, which
    the worker processes share)."""
    import subprocess
    import sys

    name = "flipped_bit_in_data"
    index, offset, cause = matrix["cases"][name].error
    path = matrix["root"] / "one" / name / matrix["cases"][name].file_name
    r = subprocess.run([sys.executable, "-m", "pipelines.cli", "run", "curate", "--input",
                        str(path.parent), "--artifacts", str(matrix["root"] / "default-cluster"),
                        "--workers", "1", "--no-progress"], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 1
    lines = [ln for ln in r.stderr.splitlines() if not ln.startswith("pipelines: ")]
    assert lines == [], r.stderr
    errors = [ln for ln in r.stderr.splitlines() if ln.startswith("pipelines: error:")]
    assert errors == [f"pipelines: error: {path} record {index} at byte {offset}: "
                      f"data CRC mismatch (corrupt record)"]


@pytest.mark.parametrize("stretch", ["zeros", "random", "doubles"])
def test_resynchronisation_crosses_any_corrupt_stretch(tmp_path, stretch):
    """Every intact record behind a stretch of damage (a few MB) is found again."""
    from womd_curation.tfrecord import read_records

    rng = np.random.default_rng(3)
    junk = {"zeros": bytes(3 << 20), "random": rng.bytes(3 << 20),
            "doubles": rng.integers(0, 4, (3 << 20) // 8).astype(np.float64).tobytes()}[stretch]
    payloads = [rng.bytes(n) for n in (10, 0, 70000, 5)]
    frames = [frame_record(p) for p in payloads]
    path = tmp_path / "s.tfrecord"
    path.write_bytes(frames[0] + frames[1][:7] + junk + frames[1] + frames[2] + junk[:999]
                     + frames[3])
    got = list(read_records(path, skip_corrupt=True))
    assert [r.error is None for r in got] == [True, False, True, True, False, True]
    assert [r.data for r in got if r.error is None] == payloads
    assert [r.index for r in got] == list(range(6))
    assert "bytes skipped to the next intact record" in got[1].error.cause
