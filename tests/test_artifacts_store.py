"""pipelines.artifacts.store: commit and read back, listing, latest, resolve, verify."""

from __future__ import annotations

import hashlib
import json
from datetime import datetime, timezone

import pytest
from _artifacts import CFG, SHARDS, commit_simple

import pipelines.artifacts.writer as writer_module
from pipelines.artifacts import ArtifactError, ArtifactNotFoundError, ArtifactStore, Manifest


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

    monkeypatch.setattr(writer_module, "datetime", FrozenDatetime)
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
