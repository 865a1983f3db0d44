"""Determinism of the whole chain (`pipelines run data`: curate, features, stats, pca,
latents): identical fingerprints, counts and file bytes for two runs, for 1, 2 and 4
LocalCluster workers, for an external `dask scheduler` with `dask worker` processes, and for
different listings of the same shards (a folder or a glob, files created in another order,
the input moved elsewhere)."""

from __future__ import annotations

import os
import shutil
import time
from pathlib import Path

import pytest

from _reliability import cli, chain_content, dask_cluster, dask_processes, only

CHAIN = ("curate", "features", "stats", "pca", "latents")


def _run_all(art: Path, input_spec: str | Path, *execution: str) -> dict:
    r = cli("run", "data", "--input", input_spec, "--artifacts", art, "--no-progress", *execution)
    assert r.rc == 0, r.err
    assert all(f"{stage}@" in r.out for stage in CHAIN)
    return chain_content(art, CHAIN)


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> Path:
    from womd_curation.synthetic import SyntheticConfig, generate_shards

    root = tmp_path_factory.mktemp("determinism")
    generate_shards(root / "in" / "training", SyntheticConfig(num_scenarios=24, num_shards=4,
                                                              seed=11))
    generate_shards(root / "in" / "validation", SyntheticConfig(num_scenarios=6, num_shards=2,
                                                                seed=12))
    return root


@pytest.fixture(scope="module")
def reference(data) -> dict:
    return _run_all(data / "one-worker", data / "in", "--workers", "1")


def test_two_runs_give_identical_bytes(data, reference):
    assert _run_all(data / "again", data / "in", "--workers", "1") == reference
    # and a third run in the same store is a cache hit for every stage
    r = cli("run", "data", "--input", data / "in", "--artifacts", data / "again",
            "--no-progress", "--workers", "1")
    assert r.rc == 0 and r.out.count("cache hit") == len(CHAIN)


@pytest.mark.parametrize("workers", ["2", "4"])
def test_any_number_of_workers_gives_identical_bytes(data, reference, workers):
    assert _run_all(data / f"w{workers}", data / "in", "--workers", workers) == reference


def test_an_external_dask_scheduler_gives_identical_bytes(data, reference, tmp_path):
    with dask_processes(2, tmp_path) as address:
        assert _run_all(data / "external", data / "in", "--scheduler", address) == reference


@pytest.fixture(scope="module")
def training_only(data) -> dict:
    """One split, three listings of it; runs on one shared cluster (the listing is what
    varies here, not the execution)."""
    src = data / "in" / "training"
    shards = sorted(p for p in src.iterdir() if ".tfrecord" in p.name)
    # The same files, created in reverse order with other mtimes, in a folder elsewhere.
    moved = data / "elsewhere" / "deeper" / "training"
    moved.mkdir(parents=True)
    for i, p in enumerate(reversed(shards)):
        shutil.copyfile(p, moved / p.name)
        os.utime(moved / p.name, (time.time() - 1000 * i,) * 2)
    with dask_cluster(2) as address:
        yield {
            "folder": _run_all(data / "folder", src, "--scheduler", address),
            "glob": _run_all(data / "glob", f"{src}/*.tfrecord*", "--scheduler", address),
            "moved": _run_all(data / "moved", moved, "--scheduler", address),
        }


def test_a_glob_gives_the_bytes_of_the_folder(training_only):
    assert training_only["glob"] == training_only["folder"]


def test_files_created_in_another_order_elsewhere_give_identical_bytes(data, training_only):
    assert training_only["moved"] == training_only["folder"]
    # The report names shards relative to the input, not by where the input lives.
    assert only(data / "moved", "curate").extra["input_root"] != \
        only(data / "folder", "curate").extra["input_root"]


def test_the_split_is_part_of_the_identity(reference, training_only):
    assert training_only["folder"]["curate"][0] != reference["curate"][0]
