"""Faults: kill -9 at seeded points of curate / features / latents, two writers at once, a full
or read-only disk. After every fault: nothing half-written looks committed, earlier artifacts
are intact, and a rerun completes with the bytes of an uninterrupted run, recomputing only
the shards (latents: blocks) that had not finished.

The runs share one Dask LocalCluster (``--scheduler``) so that a run does not pay a cluster
start; the killed runs are subprocesses (their whole process group is SIGKILLed).
"""

from __future__ import annotations

import errno
import os
import random
import re
import shutil
import signal
import subprocess
import time
from pathlib import Path

import pytest

from _reliability import (artifact_content, assert_store_consistent, cli, committed_partials,
                          dask_cluster, driver, leftovers, run_stage, store)
from womd_curation.synthetic import SyntheticConfig, generate_shards

CHAIN = ("curate", "features", "stats", "pca", "latents")
# Seeded kill points per stage (plus, always, just before and just after the final rename).
KILL_POINTS = 8
SEEDS = {"curate": 101, "features": 202, "latents": 303}
# Units of resumable work per stage and the progress word the stage logs them with.
UNITS = {"curate": "shards", "features": "shards", "latents": "blocks"}


@pytest.fixture(scope="module")
def env(tmp_path_factory):
    """Shards, a Dask cluster, the reference chain and per-stage starting stores."""
    root = tmp_path_factory.mktemp("faults")
    data = root / "shards"
    generate_shards(data / "training", SyntheticConfig(num_scenarios=24, num_shards=4, seed=5))
    generate_shards(data / "validation", SyntheticConfig(num_scenarios=6, num_shards=2, seed=6))
    with dask_cluster(1) as address:
        ref = root / "ref"
        for stage in CHAIN:
            r = run_stage(stage, ref, "--input", data, "--scheduler", address)
            assert r.rc == 0, r.err
        content = {s: artifact_content(ref, s) for s in CHAIN}
        # The store each stage starts from: everything before it.
        starts = {}
        for stage in ("curate", "features", "latents"):
            start = root / f"start-{stage}"
            shutil.copytree(ref, start)
            for later in CHAIN[CHAIN.index(stage):]:
                shutil.rmtree(start / later)
            starts[stage] = start
        yield {"root": root, "data": data, "address": address, "content": content,
               "starts": starts}


def _argv(env, stage: str, art: Path) -> list[str]:
    return ["run", stage, "--artifacts", art, "--no-progress", "--input", env["data"],
            "--scheduler", env["address"]]


def _fresh(env, stage: str, name: str) -> Path:
    art = env["root"] / name
    if art.exists():
        shutil.rmtree(art)
    shutil.copytree(env["starts"][stage], art)
    return art


@pytest.fixture(scope="module")
def event_logs(env):
    """The durable file operations of one uninterrupted run of each stage (under DRIVER)."""
    logs = {}
    for stage in ("curate", "features", "latents"):
        art = _fresh(env, stage, f"count-{stage}")
        log = env["root"] / f"events-{stage}.txt"
        proc = driver(_argv(env, stage, art), env={"EV_COUNT_FILE": str(log)})
        assert proc.wait(timeout=120) == 0
        assert artifact_content(art, stage) == env["content"][stage]
        logs[stage] = log.read_text().splitlines()
    return logs


def _kill_points(stage: str, events: list[str]) -> list[int]:
    """EV_KILL_AT values (1-based: the run dies just before that event): seeded ones, half
    among the partial commits, half in the assembly and commit that follow, then just before
    and just after the final rename of the staging directory."""
    final = [i for i, e in enumerate(events) if e.startswith("rename ") and e.endswith("/out")]
    assert len(final) == 1, events
    last_part = max(i for i, e in enumerate(events) if "/parts/" in e)
    rng = random.Random(SEEDS[stage])
    half = KILL_POINTS // 2
    points = set(rng.sample(range(1, last_part + 2), half))
    points |= set(rng.sample(range(last_part + 2, final[0] + 1), KILL_POINTS - half))
    points |= {final[0] + 1, final[0] + 2}
    return sorted(points)


def _cases() -> list[tuple[str, int]]:
    return [(stage, k) for stage in ("curate", "features", "latents")
            for k in range(KILL_POINTS + 2)]


@pytest.mark.parametrize("stage, k", _cases(), ids=[f"{s}-{k}" for s, k in _cases()])
def test_kill_9_then_rerun_resumes_and_is_byte_identical(env, event_logs, stage, k):
    events = event_logs[stage]
    points = _kill_points(stage, events)
    if k >= len(points):
        pytest.skip(f"only {len(points)} distinct kill points for {stage}")
    point = points[k]
    art = _fresh(env, stage, f"kill-{stage}-{k}")
    proc = driver(_argv(env, stage, art), env={"EV_KILL_AT": str(point)})
    assert proc.wait(timeout=120) == -signal.SIGKILL, f"not killed at event {point}"

    # Nothing half-written looks committed; what `ls` lists is complete and verified.
    assert_store_consistent(art)
    committed = store(art).list_stage(stage)
    if committed:  # killed after the final rename: the artifact is whole
        assert artifact_content(art, stage) == env["content"][stage]
    done = committed_partials(art, stage)

    again = run_stage(stage, art, "--input", env["data"], "--scheduler", env["address"])
    assert again.rc == 0, again.err
    assert artifact_content(art, stage) == env["content"][stage]
    assert_store_consistent(art)
    assert leftovers(art) == []
    # Earlier artifacts untouched.
    for earlier in CHAIN[:CHAIN.index(stage)]:
        assert artifact_content(art, earlier) == env["content"][earlier]
    if committed:
        assert "cache hit" in again.out
        return
    # Only the unfinished units were recomputed (features: a shard is done once its
    # <key>.rows partial is committed, after its <key>.npz).
    finished = len([d for d in done if d.endswith(".rows")] if stage == "features" else done)
    resumed = re.search(rf"{stage}: resuming, (\d+) of (\d+) {UNITS[stage]} already done",
                        again.err)
    if not finished:
        assert resumed is None, again.err
        return
    assert resumed is not None, again.err
    assert int(resumed.group(1)) == finished
    todo = int(resumed.group(2)) - finished
    if stage != "latents" and todo:  # the progress line counts the tasks this run ran
        assert re.search(rf"{stage}: {todo}/{todo} shards", again.err), again.err


def test_kill_points_cover_every_phase(event_logs):
    """The fixed and seeded points reach partial commits, assembly and the final commit."""
    for stage, events in event_logs.items():
        points = _kill_points(stage, events)
        hit = [events[p - 1] for p in points]
        parts = [i for i, e in enumerate(events) if "/parts/" in e]
        assert len(parts) >= 2, (stage, events)  # several partials: resuming is exercised
        assert sum(p - 1 <= parts[-1] for p in points) >= KILL_POINTS // 2
        assert any(e.endswith("/out") for e in hit), (stage, hit)  # the final rename
        assert len(points) == KILL_POINTS + 2


# ---------------------------------------------------------------------------------------------
# Two processes at once


def test_a_second_writer_waits_for_the_first_and_gets_a_cache_hit(env):
    art = _fresh(env, "curate", "concurrent-held")
    hold = env["root"] / "hold"
    hold.mkdir()
    a_out, b_err = hold / "a.out", hold / "b.err"
    with open(a_out, "w") as ao, open(b_err, "w") as be:
        a = driver(_argv(env, "curate", art), env={"EV_HOLD_DIR": str(hold)}, stdout=ao)
        try:
            deadline = time.monotonic() + 60
            while not (hold / "locked").exists():
                assert a.poll() is None and time.monotonic() < deadline
                time.sleep(0.01)
            b = driver(_argv(env, "curate", art), stdout=subprocess.PIPE, stderr=be)
            while "waiting for curate@" not in b_err.read_text():
                assert b.poll() is None, b_err.read_text()
                assert time.monotonic() < deadline
                time.sleep(0.02)
            assert not store(art).list_stage("curate")  # the lock holder has not committed
        finally:
            (hold / "go").touch()
        assert a.wait(timeout=120) == 0
        b_out, _ = b.communicate(timeout=120)
    assert b.returncode == 0
    assert "built in" in a_out.read_text()
    assert "cache hit" in b_out.decode()
    assert artifact_content(art, "curate") == env["content"]["curate"]
    assert_store_consistent(art)
    assert leftovers(art) == []


@pytest.mark.parametrize("stage", ["curate", "features"])
def test_two_identical_runs_started_together_both_finish(env, stage):
    art = _fresh(env, stage, f"race-{stage}")
    procs = [driver(_argv(env, stage, art), stdout=subprocess.PIPE) for _ in range(2)]
    outs = [p.communicate(timeout=120)[0].decode() for p in procs]
    assert [p.returncode for p in procs] == [0, 0]
    assert sum("built in" in o for o in outs) == 1 and sum("cache hit" in o for o in outs) == 1
    assert artifact_content(art, stage) == env["content"][stage]
    assert_store_consistent(art)
    assert leftovers(art) == []


def test_a_dask_worker_killed_mid_run_is_replaced_and_the_bytes_do_not_change(env, tmp_path):
    """kill -9 of a worker process while shards run: Dask reruns its task elsewhere."""
    from distributed import Client

    data = tmp_path / "in"
    generate_shards(data / "training", SyntheticConfig(num_scenarios=48, num_shards=8, seed=9))
    clean = run_stage("curate", tmp_path / "clean", "--input", data, "--scheduler",
                      env["address"])
    assert clean.rc == 0, clean.err
    art = tmp_path / "art"
    with dask_cluster(2) as address, Client(address) as client:
        pids = list(client.run(os.getpid).values())
        proc = driver(["run", "curate", "--artifacts", art, "--no-progress", "--input", data,
                       "--scheduler", address])
        deadline = time.monotonic() + 60
        while not list(art.glob("curate/.*.partial/parts/[!.]*")):
            assert proc.poll() is None and time.monotonic() < deadline
            time.sleep(0.005)
        os.kill(pids[0], signal.SIGKILL)
        assert proc.poll() is None, "the run ended before the worker was killed"
        assert proc.wait(timeout=120) == 0
    assert artifact_content(art, "curate") == artifact_content(tmp_path / "clean", "curate")
    assert leftovers(art) == []


# ---------------------------------------------------------------------------------------------
# Disk full, not writable


class _Faults:
    """Raise OSError(code) at the n-th call of os.fsync / os.replace / os.rename, or of
    pyarrow.parquet.write_table (which writes from C++, out of reach of the os hooks)."""

    def __init__(self, monkeypatch, code: int, at: int | None) -> None:
        import pyarrow.parquet as pq

        self.code, self.at, self.calls = code, at, 0
        for mod, name in ((os, "fsync"), (os, "replace"), (os, "rename"),
                          (pq, "write_table")):
            monkeypatch.setattr(mod, name, self._hook(getattr(mod, name)))

    def _hook(self, fn):
        def wrapped(*args, **kwargs):
            self.calls += 1
            if self.calls == self.at:
                raise OSError(self.code, os.strerror(self.code))
            return fn(*args, **kwargs)
        return wrapped


def _count_calls(env, stage: str, monkeypatch) -> int:
    art = _fresh(env, stage, f"enospc-count-{stage}")
    with monkeypatch.context() as m:
        faults = _Faults(m, errno.ENOSPC, None)
        assert run_stage(stage, art, "--input", env["data"], "--scheduler",
                         env["address"]).rc == 0
    return faults.calls


@pytest.mark.parametrize("stage", ["curate", "features", "latents"])
def test_disk_full_at_seeded_points_is_one_line_and_commits_nothing(env, stage, monkeypatch):
    total = _count_calls(env, stage, monkeypatch)
    points = sorted(random.Random(SEEDS[stage] + 1).sample(range(1, total + 1), 4))
    failed = 0
    for point in points:
        art = _fresh(env, stage, f"enospc-{stage}-{point}")
        with monkeypatch.context() as m:
            _Faults(m, errno.ENOSPC, point)
            r = run_stage(stage, art, "--input", env["data"], "--scheduler", env["address"])
        if r.rc == 0:
            # Only the digest cache (never fatal) or the clean-up after the commit can fail
            # without failing the run: then the artifact is whole.
            assert artifact_content(art, stage) == env["content"][stage]
        else:
            failed += 1
            r.assert_one_line_error(1, "No space left on device")
            assert not store(art).list_stage(stage)
        assert_store_consistent(art)
        for earlier in CHAIN[:CHAIN.index(stage)]:
            assert artifact_content(art, earlier) == env["content"][earlier]
        again = run_stage(stage, art, "--input", env["data"], "--scheduler", env["address"])
        assert again.rc == 0, again.err
        assert artifact_content(art, stage) == env["content"][stage]
        assert leftovers(art) == []
    assert failed >= 2


def test_unwritable_store_is_one_line_and_keeps_earlier_artifacts(env, monkeypatch):
    art = _fresh(env, "features", "eacces")
    real_mkdir = Path.mkdir

    def mkdir(self, *args, **kwargs):
        if ".partial" in str(self) or self.name == "features":
            raise PermissionError(errno.EACCES, os.strerror(errno.EACCES), str(self))
        return real_mkdir(self, *args, **kwargs)

    monkeypatch.setattr(Path, "mkdir", mkdir)
    r = run_stage("features", art, "--scheduler", env["address"])
    r.assert_one_line_error(1, "Permission denied", str(art))
    monkeypatch.undo()
    assert not (art / "features").exists() or not store(art).list_stage("features")
    assert artifact_content(art, "curate") == env["content"]["curate"]


def test_store_root_that_is_a_file_is_one_line(env, tmp_path):
    blocker = tmp_path / "not-a-folder"
    blocker.write_text("")
    for argv in (("ls",), ("verify",)):
        cli(*argv, "--artifacts", blocker).assert_one_line_error(1, str(blocker))
    run_stage("curate", blocker / "art", "--input", env["data"], "--scheduler",
              env["address"]).assert_one_line_error(1, "Not a directory")


@pytest.fixture
def tiny_fs(tmp_path):
    """A 256 KiB tmpfs (root with mount rights only; skipped elsewhere)."""
    mnt = tmp_path / "tiny"
    mnt.mkdir()
    if os.geteuid() != 0 or shutil.which("mount") is None:
        pytest.skip("mounting a size-limited tmpfs needs root")
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=256k", "tmpfs", str(mnt)],
                       capture_output=True)
    if r.returncode:
        pytest.skip(f"cannot mount a tmpfs here: {r.stderr.decode().strip()}")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], check=False)


def test_real_full_then_read_only_filesystem(env, tiny_fs):
    art = tiny_fs / "art"
    shutil.copytree(env["starts"]["features"], art)  # the curate artifact (a few KB)
    r = run_stage("features", art, "--scheduler", env["address"])
    r.assert_one_line_error(1, "No space left on device")
    assert not store(art).list_stage("features")
    assert artifact_content(art, "curate") == env["content"]["curate"]
    subprocess.run(["mount", "-o", "remount,ro", str(tiny_fs)], check=True)
    r = run_stage("features", art, "--scheduler", env["address"])
    r.assert_one_line_error(1, "Read-only file system")
    assert artifact_content(art, "curate") == env["content"]["curate"]
    assert cli("verify", "--artifacts", art).rc == 0
