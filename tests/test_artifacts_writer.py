"""pipelines.artifacts.writer: partials, crashes and resume, locking, atomic commit."""

from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from _artifacts import (CFG, SHARDS, SUBPROCESS_TIMEOUT, commit_simple, fp_for, read_until,
                        run_script)

import pipelines.artifacts.writer as writer_module
from pipelines.artifacts import (ArtifactError, ArtifactExistsError, ArtifactLockedError,
                                 ArtifactStore, Manifest)

# --------------------------------------------------------------------------- partials, crashes


def test_exception_keeps_partials_and_rerun_resumes(tmp_path):
    store = ArtifactStore(tmp_path)
    fp = fp_for()
    with pytest.raises(RuntimeError, match="boom"):
        with store.writer("curate", fp) as w:
            w.write_partial_bytes("shard-0", b"zero")
            w.write_partial_json("shard-1", {"kept": 3})
            (w.out_dir / "junk").write_bytes(b"half")
            raise RuntimeError("boom")
    assert store.list_all() == [] and not store.path("curate", fp).exists()
    with store.writer("curate", fp) as w:
        assert w.existing is None
        assert w.partial_keys() == ["shard-0", "shard-1"]
        assert w.has_partial("shard-0") and not w.has_partial("shard-2")
        assert w.read_partial_bytes("shard-0") == b"zero"
        assert w.read_partial_json("shard-1") == {"kept": 3}
        assert list(w.out_dir.iterdir()) == []  # staged output starts empty
        w.link_partial("shard-0", "data/shard-0.bin")
        m = w.commit(schema_version=1, config=CFG, inputs=SHARDS)
    assert set(m.files) == {"data/shard-0.bin"}
    assert not w.work_dir.exists()
    assert store.verify("curate", fp) == []


def test_discard_and_force(tmp_path):
    store = ArtifactStore(tmp_path)
    fp = fp_for()
    with store.writer("curate", fp) as w:
        w.write_partial_bytes("a", b"1")
    with store.writer("curate", fp) as w:
        assert w.partial_keys() == ["a"]
        w.discard()
        assert w.partial_keys() == [] and w.out_dir.is_dir()
        w.write_partial_bytes("b", b"2")
    with store.writer("curate", fp, force=True) as w:
        assert w.partial_keys() == []
    first = commit_simple(store, payload=b"old!")
    with store.writer("curate", fp) as w:  # cache hit found under the lock
        assert w.existing == first
        with pytest.raises(ArtifactExistsError, match=rf"curate@{fp} is already committed"):
            w.commit(schema_version=1, config=CFG, inputs=SHARDS)
    with store.writer("curate", fp, force=True) as w:
        assert w.existing == first
        (w.out_dir / "new.bin").write_bytes(b"new")
        second = w.commit(schema_version=1, config=CFG, inputs=SHARDS)
    assert store.load_manifest("curate", fp) == second
    assert set(second.files) == {"new.bin"} and store.verify("curate", fp) == []
    assert sorted(p.name for p in (tmp_path / "curate").iterdir()) == [f".{fp}.lock", fp]


def test_commit_rejects_wrong_fingerprint_symlinks_and_reserved_names(tmp_path):
    store = ArtifactStore(tmp_path)
    fp = fp_for()
    with store.writer("curate", fp) as w:
        with pytest.raises(ArtifactError, match=rf"cannot commit curate@{fp}: its config and "
                                                 rf"inputs give fingerprint [0-9a-f]{{16}}"):
            w.commit(schema_version=1, config={**CFG, "ego": "tracks_to_predict"},
                     inputs=SHARDS)
        (w.out_dir / "link").symlink_to("/etc/hostname")
        with pytest.raises(ArtifactError, match="not a regular file"):
            w.commit(schema_version=1, config=CFG, inputs=SHARDS)
        (w.out_dir / "link").unlink()
        (w.out_dir / "manifest.json").write_text("{}")
        with pytest.raises(ArtifactError, match="manifest.json is reserved"):
            w.commit(schema_version=1, config=CFG, inputs=SHARDS)
        with pytest.raises(ArtifactError, match="bad partial key '../x'"):
            w.partial_path("../x")
        with pytest.raises(ArtifactError, match="bad partial key '.hidden'"):
            w.partial_path(".hidden")
    assert store.list_all() == []
    with pytest.raises(ArtifactError, match="used outside its with-block"):
        w.write_partial_bytes("a", b"")


def test_crash_before_rename_leaves_nothing_and_resumes(tmp_path, monkeypatch):
    store = ArtifactStore(tmp_path)
    fp = fp_for()
    real_rename = os.rename

    def crash(src, dst, *a, **k):
        if str(dst) == str(store.path("curate", fp)):
            raise KeyboardInterrupt("simulated crash just before the final rename")
        return real_rename(src, dst, *a, **k)

    monkeypatch.setattr(os, "rename", crash)
    with pytest.raises(KeyboardInterrupt):
        with store.writer("curate", fp) as w:
            for i in range(3):
                w.write_partial_bytes(f"shard-{i}", bytes([i]) * 10)
                w.link_partial(f"shard-{i}", f"part-{i}.bin")
            w.commit(schema_version=1, config=CFG, inputs=SHARDS)
    # the manifest was written inside the staging dir, but nothing is at the final path
    assert not store.path("curate", fp).exists()
    assert store.list_all() == [] and not store.exists("curate", fp)
    monkeypatch.setattr(os, "rename", real_rename)
    recomputed = []
    with store.writer("curate", fp) as w:
        for i in range(3):
            if not w.has_partial(f"shard-{i}"):
                recomputed.append(i)
                w.write_partial_bytes(f"shard-{i}", bytes([i]) * 10)
            w.link_partial(f"shard-{i}", f"part-{i}.bin")
        m = w.commit(schema_version=1, config=CFG, inputs=SHARDS)
    assert recomputed == []
    assert sorted(m.files) == ["part-0.bin", "part-1.bin", "part-2.bin"]
    assert store.verify("curate", fp) == []


def test_crash_after_rename_before_cleanup_is_committed(tmp_path, monkeypatch):
    store = ArtifactStore(tmp_path)
    fp = fp_for()
    real_remove = writer_module.remove_path

    def no_cleanup(path):
        if path.name == f".{fp}.partial":
            raise KeyboardInterrupt("crash during clean-up")
        real_remove(path)

    monkeypatch.setattr(writer_module, "remove_path", no_cleanup)
    with pytest.raises(KeyboardInterrupt):
        commit_simple(store)
    monkeypatch.setattr(writer_module, "remove_path", real_remove)
    assert store.exists("curate", fp) and store.verify("curate", fp) == []
    assert (tmp_path / "curate" / f".{fp}.partial").exists()
    with store.writer("curate", fp) as w:  # the next writer sees the hit and tidies up
        assert w.existing is not None
    assert not (tmp_path / "curate" / f".{fp}.partial").exists()


KILL_SCRIPT = """
import sys, time
from pipelines.artifacts import ArtifactStore
root, fp, n, slow = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4])
store = ArtifactStore(root)
with store.writer("curate", fp) as w:
    for i in range(n):
        key = f"shard-{i:03d}"
        if w.has_partial(key):
            continue
        def write(tmp, i=i):
            with open(tmp, "wb") as f:
                f.write(bytes([i]) * 5000)
                if i == slow:
                    f.flush()
                    print(f"writing {i}", flush=True)
                    time.sleep(60)   # killed here, mid-write
                f.write(bytes([i]) * 5000)
        w.commit_partial(key, write)
        print(f"done {i}", flush=True)
"""


def test_sigkill_while_writing_partials_resumes_byte_identical(tmp_path):
    fp = fp_for()
    n, slow = 8, 5
    root = tmp_path / "killed"
    proc = run_script(KILL_SCRIPT, str(root), fp, str(n), str(slow))
    try:
        lines = read_until(proc.stdout, f"writing {slow}")
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(SUBPROCESS_TIMEOUT)
    assert proc.returncode == -signal.SIGKILL
    assert [ln.strip() for ln in lines] == [f"done {i}" for i in range(slow)] + \
        [f"writing {slow}"]
    store = ArtifactStore(root)
    assert store.list_all() == [] and not store.path("curate", fp).exists()
    parts = root / "curate" / f".{fp}.partial" / "parts"
    assert any(p.name.startswith(".tmp.shard-005") for p in parts.iterdir())  # the torn write

    def assemble(store: ArtifactStore) -> tuple[Manifest, list[int]]:
        recomputed = []
        with store.writer("curate", fp) as w:  # the lock died with the killed process
            assert not any(p.name.startswith(".tmp.") for p in w.parts_dir.iterdir())
            for i in range(n):
                key = f"shard-{i:03d}"
                if not w.has_partial(key):
                    recomputed.append(i)
                    w.write_partial_bytes(key, bytes([i]) * 10000)
                w.link_partial(key, f"data/{key}.bin")
            return w.commit(schema_version=1, config=CFG, inputs=SHARDS), recomputed

    resumed, recomputed = assemble(store)
    assert recomputed == list(range(slow, n))  # only the unfinished shards
    fresh, recomputed_fresh = assemble(ArtifactStore(tmp_path / "fresh"))
    assert recomputed_fresh == list(range(n))
    assert resumed.files == fresh.files and resumed.files_digest == fresh.files_digest
    assert store.verify("curate", fp) == []


# --------------------------------------------------------------------------- concurrency


HOLDER_SCRIPT = """
import logging, os, sys, time
from pipelines.artifacts import ArtifactStore
logging.basicConfig(level=logging.WARNING, format="%(message)s")
root, fp, go, cfg_json, inputs_json = sys.argv[1:6]
import json
store = ArtifactStore(root)
with store.writer("curate", fp) as w:
    if w.existing is not None:
        print(f"existing {w.existing.fingerprint}", flush=True)
        sys.exit(0)
    print("locked", flush=True)
    while not os.path.exists(go):
        time.sleep(0.02)
    (w.out_dir / "a.bin").write_bytes(b"A" * 100)
    m = w.commit(schema_version=1, config=json.loads(cfg_json), inputs=json.loads(inputs_json))
    print(f"committed {m.fingerprint}", flush=True)
"""


def test_concurrent_writers_wait_or_refuse(tmp_path):
    fp = fp_for()
    go = tmp_path / "go"
    args = [str(tmp_path / "store"), fp, str(go), json.dumps(CFG), json.dumps(SHARDS)]
    first = run_script(HOLDER_SCRIPT, *args)
    second = None
    try:
        read_until(first.stdout, "locked")
        store = ArtifactStore(tmp_path / "store")
        with pytest.raises(ArtifactLockedError,
                           match=rf"^curate@{fp} is being written by another process "
                                 rf"\(pid {first.pid}\) \(lock .*\.{fp}\.lock\); try again"):
            with store.writer("curate", fp, wait=False):
                pass
        with pytest.raises(ArtifactLockedError, match=rf"timed out after 0\.2 s waiting for "
                                                      rf"curate@{fp}"):
            with store.writer("curate", fp, timeout=0.2):
                pass
        other = fp_for({**CFG, "min_displacement_m": 9.0})
        with store.writer("curate", other, wait=False) as w:  # another version: no conflict
            assert w.existing is None
        second = run_script(HOLDER_SCRIPT, *args)
        waiting = read_until(second.stderr, "waiting for")
        assert waiting[-1].strip() == (
            f"waiting for curate@{fp}: another process (pid {first.pid}) is writing it "
            f"(lock {tmp_path / 'store' / 'curate' / f'.{fp}.lock'})")
        go.touch()
        out1, _ = first.communicate(timeout=SUBPROCESS_TIMEOUT)
        out2, err2 = second.communicate(timeout=SUBPROCESS_TIMEOUT)
    finally:
        for p in (first, second):
            if p is not None and p.poll() is None:
                p.kill()
    assert first.returncode == 0 and out1.strip() == f"committed {fp}"
    assert second.returncode == 0 and out2.strip() == f"existing {fp}", err2
    assert [m.fingerprint for m in store.list_all()] == [fp]
    assert store.verify("curate", fp) == []



def test_crash_between_the_renames_of_a_forced_replacement(tmp_path, monkeypatch):
    store = ArtifactStore(tmp_path)
    old = commit_simple(store)
    fp = old.fingerprint
    real_rename = os.rename

    def crash(src, dst):
        if Path(src).name == "out" or ".trash-" in Path(src).name:  # no roll-back either
            raise KeyboardInterrupt("killed after the old version was moved aside")
        return real_rename(src, dst)

    monkeypatch.setattr(os, "rename", crash)
    with pytest.raises(KeyboardInterrupt):
        with store.writer("curate", fp, force=True) as w:
            (w.out_dir / "new.bin").write_bytes(b"new")
            w.commit(schema_version=1, config=CFG, inputs=SHARDS)
    monkeypatch.setattr(os, "rename", real_rename)
    assert not store.exists("curate", fp)  # moved aside: not listed, not half-visible
    assert len(list((tmp_path / "curate").glob(f".{fp}.trash-*"))) == 1
    with store.writer("curate", fp) as w:
        assert w.existing == old  # the next writer puts the old version back
    assert store.verify("curate", fp) == [] and store.list_all() == [old]
    assert not list((tmp_path / "curate").glob(f".{fp}.trash-*"))


WORKER_SCRIPT = """
import sys
from pathlib import Path
from pipelines.artifacts import atomic_write
def write(tmp):
    tmp.mkdir()
    (tmp / "zarr.json").write_text('{"zarr_format": 3}')
    (tmp / "c").mkdir()
    (tmp / "c" / "0").write_bytes(bytes(range(256)))
atomic_write(sys.argv[1], write)
"""


def test_directory_partials_written_by_another_process(tmp_path):
    """A Dask worker does not hold the writer: it commits partials with atomic_write."""
    store = ArtifactStore(tmp_path)
    fp = fp_for()
    with store.writer("curate", fp) as w:
        target = w.partial_path("shard-0.zarr")
        proc = subprocess.run([sys.executable, "-c", WORKER_SCRIPT, str(target)],
                              capture_output=True, text=True, timeout=SUBPROCESS_TIMEOUT)
        assert proc.returncode == 0, proc.stderr
        assert w.has_partial("shard-0.zarr") and w.partial_keys() == ["shard-0.zarr"]
        with pytest.raises(ValueError, match="half-written"):
            def failing(tmp):
                tmp.mkdir()
                (tmp / "x").write_bytes(b"1")
                raise ValueError("half-written")
            w.commit_partial("shard-1.zarr", failing)
        assert not w.has_partial("shard-1.zarr")
        assert [p.name for p in w.parts_dir.iterdir()] == ["shard-0.zarr"]
        with pytest.raises(ArtifactError, match="the writer created nothing"):
            w.commit_partial("shard-2", lambda tmp: None)
        w.link_partial("shard-0.zarr", "samples.zarr/shard-0")
        with pytest.raises(ArtifactError, match="bad artifact file path '../x'"):
            w.link_partial("shard-0.zarr", "../x")
        m = w.commit(schema_version=1, config=CFG, inputs=SHARDS)
    assert m.files == {
        "samples.zarr/shard-0/c/0": {"size": 256,
                                     "sha256": hashlib.sha256(bytes(range(256))).hexdigest()},
        "samples.zarr/shard-0/zarr.json": {
            "size": 18, "sha256": hashlib.sha256(b'{"zarr_format": 3}').hexdigest()}}
    assert store.verify("curate", fp) == []
