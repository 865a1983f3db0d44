"""Artifact store: fingerprints, manifests, atomic commit, resume, locking, verify, faults."""

from __future__ import annotations

import ast
import errno
import hashlib
import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from datetime import datetime, timezone
from pathlib import Path

import pytest

import pipelines.artifacts as art
from pipelines.artifacts import (ArtifactError, ArtifactExistsError, ArtifactLockedError,
                                 ArtifactNotFoundError, ArtifactStore, Manifest,
                                 canonical_json, describe_files, fingerprint)

CFG = {"min_displacement_m": 1.0, "max_consecutive_invalid": 4, "ego": "sdc",
       "require_valid_at_current": True}
SHARDS = {"shards": [{"path": "training/a.tfrecord", "size": 10, "digest": "0" * 64}]}
SUBPROCESS_TIMEOUT = 30


def fp_for(cfg=CFG, inputs=SHARDS, stage="curate", version=1) -> str:
    return fingerprint(stage, version, cfg, inputs)


def commit_simple(store: ArtifactStore, cfg=CFG, payload: bytes = b"rows", stage="curate",
                  inputs=SHARDS) -> Manifest:
    fp = fp_for(cfg, inputs, stage)
    with store.writer(stage, fp) as w:
        (w.out_dir / "data").mkdir()
        (w.out_dir / "data" / "part-0.bin").write_bytes(payload)
        (w.out_dir / "summary.json").write_text('{"n": 1}')
        return w.commit(schema_version=1, config=cfg, inputs=inputs, counts={"records": 3},
                        wall_time_s=0.5)


def run_script(code: str, *args: str, **kw) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-c", textwrap.dedent(code), *args],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kw)


def read_until(stream, marker: str, timeout: float = SUBPROCESS_TIMEOUT) -> list[str]:
    """Lines from a subprocess pipe up to (and including) the first one containing marker."""
    deadline = time.monotonic() + timeout
    lines = []
    while time.monotonic() < deadline:
        line = stream.readline()
        if not line:
            break
        lines.append(line)
        if marker in line:
            return lines
    raise AssertionError(f"{marker!r} not seen; got {lines!r}")


# --------------------------------------------------------------------------- fingerprints


def test_fingerprint_is_pinned_and_key_order_irrelevant():
    fp = fingerprint("curate", 1, {"min_displacement_m": 1.0, "ego": "sdc"}, {
        "shards": [{"path": "a.tfrecord", "size": 10, "digest": "0" * 64}]})
    # Pinned: a change here silently invalidates (or worse, aliases) every existing artifact.
    assert fp == "9bc5a8240a40fff0"
    reordered = fingerprint("curate", 1, {"ego": "sdc", "min_displacement_m": 1.0}, {
        "shards": [{"digest": "0" * 64, "size": 10, "path": "a.tfrecord"}]})
    assert reordered == fp
    assert len(fp) == 16 and int(fp, 16) >= 0


def test_fingerprint_sensitivity():
    base = fp_for()
    assert fp_for({**CFG, "min_displacement_m": 1.5}) != base  # a threshold change
    assert fp_for({**CFG, "ego": "tracks_to_predict"}) != base
    assert fp_for(version=2) != base
    assert fp_for(stage="features") != base
    other = {"shards": [{**SHARDS["shards"][0], "digest": "1" * 64}]}
    assert fp_for(inputs=other) != base
    assert fp_for(inputs={"curate": "0123456789abcdef"}) != fp_for(
        inputs={"curate": "0123456789abcdee"})


def test_canonical_json_exact_and_rejections():
    assert canonical_json({"b": [1, 2.5, (True, None)], "a": {"y": -0.0, "x": "é"}}) == \
        '{"a":{"x":"\\u00e9","y":0.0},"b":[1,2.5,[true,null]]}'
    assert canonical_json({"x": 0.1 + 0.2}) == '{"x":0.30000000000000004}'  # repr-stable
    with pytest.raises(ArtifactError, match=r"value\.t: non-finite float nan"):
        canonical_json({"t": float("nan")})
    with pytest.raises(ArtifactError, match=r"unsupported type set"):
        canonical_json({"s": {1}})
    with pytest.raises(ArtifactError, match="bad stage name"):
        fingerprint("Curate", 1, {}, {})
    with pytest.raises(ArtifactError, match="schema_version"):
        fingerprint("curate", True, {}, {})


def test_module_never_uses_pickle():
    tree = ast.parse(Path(art.__file__).read_text())
    imported = {a.name.split(".")[0] for n in ast.walk(tree)
                if isinstance(n, (ast.Import, ast.ImportFrom))
                for a in (n.names if isinstance(n, ast.Import) else [ast.alias(n.module or "")])}
    assert not imported & {"pickle", "cPickle", "dill", "cloudpickle", "marshal", "shelve"}


# --------------------------------------------------------------------------- commit & read


def test_commit_layout_manifest_and_roundtrip(tmp_path):
    store = ArtifactStore(tmp_path / "artifacts")
    m = commit_simple(store)
    final = tmp_path / "artifacts" / "curate" / m.fingerprint
    assert store.path("curate", m.fingerprint) == final
    assert sorted(p.name for p in final.iterdir()) == ["data", "manifest.json", "summary.json"]
    assert m.files == {
        "data/part-0.bin": {"size": 4, "sha256": hashlib.sha256(b"rows").hexdigest()},
        "summary.json": {"size": 8, "sha256": hashlib.sha256(b'{"n": 1}').hexdigest()}}
    assert (m.stage, m.schema_version, m.config, m.inputs) == ("curate", 1, CFG, SHARDS)
    assert m.counts == {"records": 3} and m.wall_time_s == 0.5
    assert m.package_versions["python"].count(".") == 2
    assert {"numpy", "pyarrow", "efficient-virtuoso"} <= set(m.package_versions)
    assert m.created_dt.utcoffset().total_seconds() == 0
    assert abs((datetime.now(timezone.utc) - m.created_dt).total_seconds()) < 60
    on_disk = json.loads((final / "manifest.json").read_text())
    assert on_disk["fingerprint"] == m.fingerprint and on_disk["files"] == m.files
    assert Manifest.from_json(m.to_json()) == m
    assert store.load_manifest("curate", m.fingerprint) == m
    assert store.exists("curate", m.fingerprint)
    # staging and partials are gone; only the lock file remains beside the artifact
    assert sorted(p.name for p in final.parent.iterdir()) == [f".{m.fingerprint}.lock",
                                                               m.fingerprint]
    assert store.verify("curate", m.fingerprint) == []


def test_list_latest_resolve(tmp_path, monkeypatch):
    store = ArtifactStore(tmp_path)
    assert store.list_all() == [] and store.latest("curate") is None
    with pytest.raises(ArtifactNotFoundError, match="no committed curate artifact"):
        store.resolve("curate")
    a = commit_simple(store)
    b = commit_simple(store, {**CFG, "min_displacement_m": 2.0})
    f = commit_simple(store, stage="features", inputs={"curate": b.fingerprint})
    assert [m.ref for m in store.list_all()] == [a.ref, b.ref, f.ref]
    assert store.stages() == ["curate", "features"]
    assert store.latest("curate") == b
    assert store.resolve("curate") == b
    assert store.resolve(f"curate@{a.fingerprint[:6]}") == a
    assert store.resolve(f"curate@{a.fingerprint}") == a
    with pytest.raises(ArtifactNotFoundError,
                       match=r"no committed artifact matches curate@ffff.* \(2 curate"):
        store.resolve("curate@ffff" if not a.fingerprint.startswith("ffff") else "curate@0")
    with pytest.raises(ArtifactError, match=r"bad artifact reference 'curate@XY'"):
        store.resolve("curate@XY")
    with pytest.raises(ArtifactError, match=r"bad artifact reference '\.\./x'"):
        store.resolve("../x")
    # an ambiguous prefix: add versions until two share a first hex digit
    fps = {a.fingerprint[0]: a, b.fingerprint[0]: b}
    i = 0
    while len(fps) == len(store.list_stage("curate")):
        i += 1
        m = commit_simple(store, {**CFG, "max_consecutive_invalid": 10 + i})
        fps.setdefault(m.fingerprint[0], m)
    dup = next(c for c in "0123456789abcdef"
               if sum(m.fingerprint[0] == c for m in store.list_stage("curate")) > 1)
    with pytest.raises(ArtifactError, match=rf"curate@{dup} is ambiguous: 2 matches"):
        store.resolve(f"curate@{dup}")
    # lineage follows inputs
    assert store.lineage(f) == [("curate", b.fingerprint, b)]


def test_latest_tie_is_broken_by_fingerprint(tmp_path, monkeypatch):
    fixed = datetime(2026, 1, 2, 3, 4, 5, tzinfo=timezone.utc)

    class FrozenDatetime(datetime):
        @classmethod
        def now(cls, tz=None):
            return fixed

    monkeypatch.setattr(art, "datetime", FrozenDatetime)
    store = ArtifactStore(tmp_path)
    ms = [commit_simple(store, {**CFG, "min_displacement_m": float(x)}) for x in (3, 1, 2)]
    assert len({m.created for m in ms}) == 1
    assert store.latest("curate").fingerprint == max(m.fingerprint for m in ms)
    assert [m.fingerprint for m in store.list_stage("curate")] == sorted(
        m.fingerprint for m in ms)


def test_uncommitted_directories_are_never_listed(tmp_path):
    store = ArtifactStore(tmp_path)
    good = commit_simple(store)
    fake = tmp_path / "curate" / "0123456789abcdef"
    fake.mkdir()
    (fake / "part.bin").write_bytes(b"x")  # a dir without manifest
    bad = tmp_path / "curate" / "fedcba9876543210"
    bad.mkdir()
    (bad / "manifest.json").write_text("{not json")
    assert [m.ref for m in store.list_all()] == [good.ref]
    assert not store.exists("curate", "0123456789abcdef")
    assert not store.exists("curate", "fedcba9876543210")
    report = store.verify_all()
    assert report[good.ref] == []
    assert report["curate@0123456789abcdef"] == [
        f"curate@0123456789abcdef: manifest.json missing in {fake}"]
    assert report["curate@fedcba9876543210"][0].startswith(
        f"curate@fedcba9876543210: bad manifest {bad / 'manifest.json'}: manifest is not "
        "valid JSON")


def test_manifest_validation():
    m = Manifest(stage="curate", fingerprint="0123456789abcdef", schema_version=1,
                 config={}, inputs={}, counts={}, wall_time_s=1, package_versions={},
                 created="2026-01-01T00:00:00+00:00", files={})
    d = m.to_dict()
    assert Manifest.from_dict(d).wall_time_s == 1.0
    bad_cases = [
        ({**d, "files": {"../x": {"size": 1, "sha256": "0" * 64}}}, "unsafe file path"),
        ({**d, "files": {"x": {"size": 1, "sha256": "zz"}}}, "file 'x' is malformed"),
        ({**d, "created": "2026-01-01T00:00:00"}, "UTC offset"),
        ({**d, "schema_version": "1"}, "schema_version has type str"),
        ({k: v for k, v in d.items() if k != "counts"}, "manifest lacks counts"),
        ({**d, "pickle": 1}, "unknown keys pickle"),
        ({**d, "manifest_version": 99}, "newer than this code supports"),
    ]
    for bad, msg in bad_cases:
        with pytest.raises(ArtifactError, match=msg):
            Manifest.from_dict(bad)


# --------------------------------------------------------------------------- verify


def test_verify_detects_modified_missing_extra_and_tampered_manifest(tmp_path):
    store = ArtifactStore(tmp_path)
    m = commit_simple(store)
    final = store.path("curate", m.fingerprint)
    ref = m.ref
    (final / "data" / "part-0.bin").write_bytes(b"ROWS")  # same size, other bytes
    assert store.verify("curate", m.fingerprint) == [f"{ref}: digest mismatch: data/part-0.bin"]
    (final / "data" / "part-0.bin").write_bytes(b"rows!")
    assert store.verify("curate", m.fingerprint) == [
        f"{ref}: size mismatch: data/part-0.bin is 5 bytes, manifest says 4"]
    (final / "data" / "part-0.bin").unlink()
    (final / "data" / "new.bin").write_bytes(b"")
    assert store.verify("curate", m.fingerprint) == [
        f"{ref}: missing file: data/part-0.bin", f"{ref}: extra file: data/new.bin"]
    (final / "data" / "new.bin").unlink()
    (final / "data" / "part-0.bin").write_bytes(b"rows")
    assert store.verify("curate", m.fingerprint) == []
    # a manifest whose config was edited no longer matches its fingerprint
    d = json.loads((final / "manifest.json").read_text())
    d["config"]["min_displacement_m"] = 0.0
    (final / "manifest.json").write_text(json.dumps(d))
    problems = store.verify("curate", m.fingerprint)
    assert len(problems) == 1 and "manifest config/inputs give fingerprint" in problems[0]
    (final / "manifest.json").unlink()
    assert store.verify("curate", m.fingerprint) == [f"{ref}: manifest.json missing in {final}"]
    assert store.list_all() == []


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
    real_remove = art._remove

    def no_cleanup(path):
        if path.name == f".{fp}.partial":
            raise KeyboardInterrupt("crash during clean-up")
        real_remove(path)

    monkeypatch.setattr(art, "_remove", no_cleanup)
    with pytest.raises(KeyboardInterrupt):
        commit_simple(store)
    monkeypatch.setattr(art, "_remove", real_remove)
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


# --------------------------------------------------------------------------- storage faults


def _enospc(*_a, **_k):
    raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))


def test_enospc_during_commit_commits_nothing(tmp_path, monkeypatch):
    store = ArtifactStore(tmp_path)
    earlier = commit_simple(store, {**CFG, "min_displacement_m": 5.0})
    fp = fp_for()
    with pytest.raises(ArtifactError) as ei:
        with store.writer("curate", fp) as w:
            w.write_partial_bytes("shard-0", b"done before the disk filled")
            (w.out_dir / "big.bin").write_bytes(b"x" * 1000)
            monkeypatch.setattr(os, "fsync", _enospc)
            w.commit(schema_version=1, config=CFG, inputs=SHARDS)
    monkeypatch.undo()
    assert str(ei.value) == (f"cannot commit curate@{fp}: No space left on device "
                             f"({tmp_path / 'curate' / f'.{fp}.partial' / 'out' / 'big.bin'})")
    assert "\n" not in str(ei.value)
    assert not store.path("curate", fp).exists() and not store.exists("curate", fp)
    assert [m.ref for m in store.list_all()] == [earlier.ref]
    assert store.verify("curate", earlier.fingerprint) == []
    with store.writer("curate", fp) as w:  # the partial survived for the resume
        assert w.read_partial_bytes("shard-0") == b"done before the disk filled"


def test_enospc_writing_a_partial_and_in_stage_code(tmp_path, monkeypatch):
    store = ArtifactStore(tmp_path)
    fp = fp_for()
    with store.writer("curate", fp) as w:
        w.write_partial_bytes("shard-0", b"ok")
        monkeypatch.setattr(os, "fsync", _enospc)
        with pytest.raises(ArtifactError, match=rf"^cannot write partial shard-1 of curate@{fp}"
                                                 rf": No space left on device \(.*/\.tmp\."
                                                 rf"shard-1\.\d+\.[0-9a-f]{{8}}\)$"):
            w.write_partial_bytes("shard-1", b"lost")
        monkeypatch.undo()
        assert w.partial_keys() == ["shard-0"]
        assert [p.name for p in w.parts_dir.iterdir()] == ["shard-0"]  # no temp left
    target = tmp_path / "curate" / f".{fp}.partial" / "out" / "table.parquet"
    with pytest.raises(ArtifactError) as ei:
        with store.writer("curate", fp) as w:
            raise OSError(errno.ENOSPC, "No space left on device", str(target))
    assert str(ei.value) == f"curate@{fp} not committed: No space left on device ({target})"
    assert isinstance(ei.value.__cause__, OSError)
    with pytest.raises(FileNotFoundError):  # other OSErrors are not the store's business
        with store.writer("curate", fp) as w:
            open(tmp_path / "no-such-input.tfrecord", "rb")
    assert store.list_all() == []


FSIZE_SCRIPT = """
import resource, signal, sys
from pipelines.artifacts import ArtifactError, ArtifactStore
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
root, fp = sys.argv[1:3]
store = ArtifactStore(root)
with store.writer("curate", fp) as w:
    w.write_partial_bytes("small", b"s" * 1000)
resource.setrlimit(resource.RLIMIT_FSIZE, (4096, 4096))
try:
    with store.writer("curate", fp) as w:
        w.write_partial_bytes("large", b"L" * 100_000)
except ArtifactError as e:
    print(e)
    sys.exit(3)
"""


def test_real_file_size_limit_is_a_clean_error(tmp_path):
    """A kernel-enforced write failure (RLIMIT_FSIZE -> EFBIG), not a monkeypatch."""
    fp = fp_for()
    proc = run_script(FSIZE_SCRIPT, str(tmp_path), fp)
    out, err = proc.communicate(timeout=SUBPROCESS_TIMEOUT)
    assert proc.returncode == 3, err
    assert out.startswith(f"cannot write partial large of curate@{fp}: File too large (")
    store = ArtifactStore(tmp_path)
    assert store.list_all() == []
    with store.writer("curate", fp) as w:
        assert w.partial_keys() == ["small"]
        assert [p.name for p in w.parts_dir.iterdir()] == ["small"]


def test_unwritable_root_is_a_clean_error(tmp_path, monkeypatch):
    store = ArtifactStore(tmp_path / "ro")
    real_mkdir = Path.mkdir

    def denied(self, *a, **k):
        if str(self).startswith(str(tmp_path / "ro")):
            raise PermissionError(errno.EACCES, "Permission denied", str(self))
        return real_mkdir(self, *a, **k)

    monkeypatch.setattr(Path, "mkdir", denied)
    fp = fp_for()
    with pytest.raises(ArtifactError) as ei:
        with store.writer("curate", fp):
            pass
    assert str(ei.value) == (f"cannot open the artifact store for curate@{fp}: Permission "
                             f"denied ({tmp_path / 'ro' / 'curate'})")
    assert store.list_all() == []


@pytest.mark.skipif(os.geteuid() == 0, reason="root ignores directory permissions")
def test_unwritable_root_real_permissions(tmp_path):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    try:
        with pytest.raises(ArtifactError, match="Permission denied"):
            with ArtifactStore(ro).writer("curate", fp_for()):
                pass
    finally:
        ro.chmod(0o755)


# --------------------------------------------------------------------------- raw inputs


def test_describe_inputs_sorted_relative_and_cached(tmp_path, monkeypatch):
    data = tmp_path / "womd" / "training"
    data.mkdir(parents=True)
    (data / "b.tfrecord").write_bytes(b"bbbb")
    (data / "a.tfrecord").write_bytes(b"aa")
    store = ArtifactStore(tmp_path / "artifacts")
    paths = [data / "b.tfrecord", data / "a.tfrecord"]
    recs = store.describe_inputs(paths, base=tmp_path / "womd")
    assert recs == [
        {"path": "training/a.tfrecord", "size": 2, "digest": hashlib.sha256(b"aa").hexdigest()},
        {"path": "training/b.tfrecord", "size": 4,
         "digest": hashlib.sha256(b"bbbb").hexdigest()}]
    calls = []
    real = art.sha256_file
    monkeypatch.setattr(art, "sha256_file", lambda p: calls.append(Path(p).name) or real(p))
    assert store.describe_inputs(paths[::-1], base=tmp_path / "womd") == recs
    assert calls == []  # served by the digest cache
    (data / "a.tfrecord").write_bytes(b"AAA")
    again = store.describe_inputs(paths, base=tmp_path / "womd")
    assert calls == ["a.tfrecord"]
    assert again[0] == {"path": "training/a.tfrecord", "size": 3,
                        "digest": hashlib.sha256(b"AAA").hexdigest()}
    assert describe_files([data / "a.tfrecord"]) == [{**again[0],
                                                      "path": str(data / "a.tfrecord")}]
    with pytest.raises(ArtifactError, match=r"^cannot read input .*missing\.tfrecord: No such"):
        describe_files([data / "missing.tfrecord"])


def test_enospc_at_every_fsync_and_rename_of_a_commit(tmp_path, monkeypatch):
    """Inject the failure at each durable step in turn: either a clean error with nothing
    committed, or (past the final rename) a valid commit; never anything in between."""
    real = {"fsync": os.fsync, "rename": os.rename}
    calls = {"fsync": 0, "rename": 0}
    fail_at: dict[str, int | None] = {"fsync": None, "rename": None}

    def make(name):
        def wrapper(*a, **k):
            calls[name] += 1
            if fail_at[name] is not None and calls[name] - 1 == fail_at[name]:
                _enospc()
            return real[name](*a, **k)
        return wrapper

    monkeypatch.setattr(os, "fsync", make("fsync"))
    monkeypatch.setattr(os, "rename", make("rename"))

    def attempt(root: Path, replace: bool) -> tuple[ArtifactStore, str, bool]:
        store = ArtifactStore(root)
        fp = fp_for()
        with store.writer("curate", fp, force=replace) as w:
            (w.out_dir / "d").mkdir(exist_ok=True)
            (w.out_dir / "d" / "x.bin").write_bytes(b"x" * 100)
            (w.out_dir / "y.bin").write_bytes(b"y")
            for k in calls:
                calls[k] = 0
            try:
                w.commit(schema_version=1, config=CFG, inputs=SHARDS)
                return store, fp, True
            except ArtifactError as e:
                assert str(e).startswith(f"cannot commit curate@{fp}: No space left on device (")
                return store, fp, False

    for replace in (False, True):
        fail_at.update(fsync=None, rename=None)
        base = tmp_path / f"clean-{replace}"
        if replace:
            commit_simple(ArtifactStore(base))
        attempt(base, replace)
        totals = dict(calls)
        assert totals["fsync"] >= 5 and totals["rename"] == (2 if replace else 1)
        outcomes = []
        for name in ("fsync", "rename"):
            for i in range(totals[name]):
                fail_at.update(fsync=None, rename=None)
                root = tmp_path / f"{name}-{i}-{replace}"
                old = commit_simple(ArtifactStore(root)) if replace else None
                fail_at[name] = i
                store, fp, ok = attempt(root, replace)
                fail_at[name] = None
                outcomes.append(ok)
                if ok:
                    assert store.verify("curate", fp) == []
                    assert set(store.load_manifest("curate", fp).files) == {"d/x.bin", "y.bin"}
                elif replace:  # the old version is back, intact
                    assert store.load_manifest("curate", fp) == old
                    assert store.verify("curate", fp) == []
                else:
                    assert store.list_all() == [] and not store.path("curate", fp).exists()
                assert [m.fingerprint for m in store.list_all()] == ([fp] if ok or replace
                                                                     else [])
        assert outcomes.count(False) >= 5 and outcomes.count(True) >= 1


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


def test_describe_files_outside_base(tmp_path):
    f = tmp_path / "a.tfrecord"
    f.write_bytes(b"a")
    with pytest.raises(ArtifactError, match=r"^input .*a\.tfrecord is not under .*elsewhere$"):
        describe_files([f], base=tmp_path / "elsewhere")
