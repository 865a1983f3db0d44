"""pipelines.artifacts.writer under storage faults: disk full, file size limits, unwritable
roots, a failure at every fsync and rename of a commit."""

from __future__ import annotations

import errno
import os
from pathlib import Path

import pytest
from _artifacts import CFG, SHARDS, SUBPROCESS_TIMEOUT, commit_simple, fp_for, run_script

from pipelines.artifacts import ArtifactError, ArtifactStore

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


