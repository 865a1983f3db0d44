"""`pipelines run curate` end to end: artifacts, cache hits, Dask, bad input."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import polars as pl
import pytest

from pipelines.cli import main
from womd_curation.synthetic import SyntheticConfig, generate_shards


@pytest.fixture(scope="module")
def shards(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("shards")
    generate_shards(root / "training", SyntheticConfig(num_scenarios=24, num_shards=3, seed=7))
    generate_shards(root / "validation", SyntheticConfig(num_scenarios=8, num_shards=1, seed=8))
    return root


def _run(*args: str) -> int:
    return main(["run", "curate", "--no-progress", *args])


def _report(art: Path) -> tuple[Path, pl.DataFrame]:
    (path,) = list(art.glob("curate/*/curation.parquet"))
    return path, pl.read_parquet(path)


def test_report_accounts_for_every_record(shards, tmp_path, capsys):
    art = tmp_path / "art"
    assert _run("--input", str(shards), "--artifacts", str(art), "--workers", "1") == 0
    _, df = _report(art)
    assert df.height == 32  # one row per record with ego = sdc
    assert df["split"].value_counts().sort("split").rows() == [("training", 24), ("validation", 8)]
    assert df.select(pl.col("shard").n_unique()).item() == 4
    assert df.filter(pl.col("kept"))["reject_reason"].null_count() == df["kept"].sum()
    assert df.filter(~pl.col("kept"))["reject_reason"].null_count() == 0
    # the measured values are there and agree with the verdicts
    static = df.filter(pl.col("reject_reason") == "static")
    assert (static["ego_displacement_m"] < 1.0).all()
    assert (df.filter(pl.col("kept"))["max_consecutive_invalid"] <= 4).all()
    manifest = json.loads((next(art.glob("curate/*/manifest.json"))).read_text())
    assert manifest["counts"]["records"] == 32
    assert manifest["counts"]["kept"] + manifest["counts"]["rejected"] == 32
    assert manifest["config"]["min_displacement_m"] == 1.0
    assert len(manifest["inputs"]["shards"]) == 4
    assert {"path", "size", "digest", "split"} <= set(manifest["inputs"]["shards"][0])


def test_cache_hit_and_new_version_on_threshold_change(shards, tmp_path, capsys):
    art = str(tmp_path / "art")
    assert _run("--input", str(shards), "--artifacts", art, "--workers", "1") == 0
    capsys.readouterr()
    t = time.monotonic()
    assert _run("--input", str(shards), "--artifacts", art) == 0
    assert time.monotonic() - t < 1.0
    assert "cache hit" in capsys.readouterr().out
    assert _run("--input", str(shards), "--artifacts", art, "--workers", "1",
                "--set", "curate.min_displacement_m=5.0") == 0
    versions = sorted(p.name for p in (tmp_path / "art" / "curate").iterdir()
                      if not p.name.startswith("."))
    assert len(versions) == 2
    assert main(["ls", "--artifacts", art]) == 0
    listing = capsys.readouterr().out
    assert all(v in listing for v in versions)


def test_same_bytes_for_one_or_two_workers(shards, tmp_path):
    outs = []
    for workers in ("1", "2"):
        art = tmp_path / f"w{workers}"
        assert _run("--input", str(shards), "--artifacts", str(art), "--workers", workers) == 0
        path, _ = _report(art)
        outs.append((path.parent.name, path.read_bytes()))
    assert outs[0] == outs[1]


def test_external_dask_scheduler_gives_the_same_artifact(shards, tmp_path):
    bindir = Path(sys.executable).parent
    sched_file = tmp_path / "scheduler.json"
    env = os.environ | {"PYTHONUNBUFFERED": "1"}
    procs = [subprocess.Popen([str(bindir / "dask"), "scheduler", "--host", "127.0.0.1",
                               "--port", "0", "--no-dashboard", "--scheduler-file",
                               str(sched_file)], env=env, stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL)]
    try:
        for _ in range(200):
            if sched_file.exists() and sched_file.stat().st_size:
                break
            time.sleep(0.1)
        address = json.loads(sched_file.read_text())["address"]
        for _ in range(2):
            procs.append(subprocess.Popen(
                [str(bindir / "dask"), "worker", address, "--nworkers", "1", "--nthreads", "1",
                 "--no-dashboard", "--host", "127.0.0.1"], env=env, stdout=subprocess.DEVNULL,
                stderr=subprocess.DEVNULL))
        from distributed import Client

        with Client(address, timeout="30s") as client:
            client.wait_for_workers(2, timeout=60)
        ext, local = tmp_path / "ext", tmp_path / "local"
        assert _run("--input", str(shards), "--artifacts", str(ext), "--scheduler", address) == 0
        assert _run("--input", str(shards), "--artifacts", str(local), "--workers", "2") == 0
        (a, _), (b, _) = _report(ext), _report(local)
        assert a.parent.name == b.parent.name and a.read_bytes() == b.read_bytes()
    finally:
        for p in procs[::-1]:
            p.terminate()
        for p in procs:
            p.wait(timeout=30)


def _corrupt_copy(shards: Path, dest: Path) -> Path:
    shutil.copytree(shards / "training", dest)
    victim = sorted(dest.glob("*.tfrecord*"))[1]
    data = bytearray(victim.read_bytes())
    data[40] ^= 0xFF  # inside the first record's data: a data CRC error
    victim.write_bytes(bytes(data))
    return victim


def test_corrupt_record_fails_with_file_and_offset_and_commits_nothing(shards, tmp_path, capsys):
    victim = _corrupt_copy(shards, tmp_path / "in")
    art = tmp_path / "art"
    assert _run("--input", str(tmp_path / "in"), "--artifacts", str(art), "--workers", "1") == 1
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert str(victim) in err and "record 0 at byte 0" in err and "CRC" in err
    assert not list(art.glob("curate/*/manifest.json"))


def test_skip_records_corrupt_rows_and_keeps_the_accounting(shards, tmp_path):
    victim = _corrupt_copy(shards, tmp_path / "in")
    art = tmp_path / "art"
    assert _run("--input", str(tmp_path / "in"), "--artifacts", str(art), "--workers", "1",
                "--on-error", "skip") == 0
    _, df = _report(art)
    assert df.height == 24
    bad = df.filter(pl.col("reject_reason").str.starts_with("corrupt"))
    assert bad.height == 1 and bad["shard"].item() == victim.name
    assert bad["byte_offset"].item() == 0 and not bad["kept"].item()


def test_a_killed_run_resumes_from_finished_shards(tmp_path, capsys):
    data = tmp_path / "in"
    generate_shards(data, SyntheticConfig(num_scenarios=600, num_shards=3, seed=3))
    art = tmp_path / "art"
    cmd = [sys.executable, "-m", "pipelines.cli", "run", "curate", "--input", str(data),
           "--artifacts", str(art), "--workers", "1", "--no-progress"]
    proc = subprocess.Popen(cmd, start_new_session=True, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 120
        while not list(art.glob("curate/.*.partial/parts/[!.]*")) and time.monotonic() < deadline:
            assert proc.poll() is None, "the run finished before it could be killed"
            time.sleep(0.005)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    done = len(list(art.glob("curate/.*.partial/parts/[!.]*")))
    assert 1 <= done <= 2
    assert not list(art.glob("curate/*/manifest.json"))  # nothing looks committed
    assert main(["ls", "--artifacts", str(art)]) == 0
    assert "no artifacts" in capsys.readouterr().out
    assert _run("--input", str(data), "--artifacts", str(art), "--workers", "1") == 0
    assert f"resuming, {done} of 3 shards already done" in capsys.readouterr().err
    clean = tmp_path / "clean"
    assert _run("--input", str(data), "--artifacts", str(clean), "--workers", "2") == 0
    (a, _), (b, _) = _report(art), _report(clean)
    assert a.parent.name == b.parent.name and a.read_bytes() == b.read_bytes()


@pytest.mark.parametrize("args, message", [
    (["--input", "/no/such/folder"], "no such file or folder"),
    ([], "curate needs --input"),
])
def test_bad_input_is_one_line(tmp_path, capsys, args, message):
    assert _run(*args, "--artifacts", str(tmp_path)) == 1
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1


def test_bad_config_exits_2(shards, tmp_path, capsys):
    assert _run("--input", str(shards), "--artifacts", str(tmp_path),
                "--set", "curate.min_displacement_m=-1") == 2
    assert "curate.min_displacement_m" in capsys.readouterr().err


def test_a_heldout_folder_is_its_own_split(shards, tmp_path):
    """`heldout/` beside the WOMD splits is discovered as the split `heldout`; every other
    split keeps its rows."""
    root = tmp_path / "in"
    shutil.copytree(shards, root)
    generate_shards(root / "heldout", SyntheticConfig(num_scenarios=5, num_shards=1, seed=9))
    assert _run("--input", str(root), "--artifacts", str(tmp_path / "art"), "--workers", "1") == 0
    _, df = _report(tmp_path / "art")
    assert df["split"].value_counts().sort("split").rows() == [
        ("heldout", 5), ("training", 24), ("validation", 8)]
    assert df.filter(pl.col("split") == "heldout")["shard"].str.starts_with("heldout/").all()
