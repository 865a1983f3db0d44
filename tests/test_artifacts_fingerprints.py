"""pipelines.artifacts.fingerprints and .digests: canonical JSON, fingerprints, input file records."""

from __future__ import annotations

import ast
import hashlib
from pathlib import Path

import pytest
from _artifacts import CFG, SHARDS, fp_for

import pipelines.artifacts.digests as digests_module
from pipelines.artifacts import (ArtifactError, ArtifactStore, canonical_json, describe_files,
                                 fingerprint)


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


def test_package_never_uses_pickle():
    for path in Path(digests_module.__file__).parent.glob("*.py"):
        tree = ast.parse(path.read_text())
        imported = {a.name.split(".")[0] for n in ast.walk(tree)
                    if isinstance(n, (ast.Import, ast.ImportFrom))
                    for a in (n.names if isinstance(n, ast.Import) else [ast.alias(n.module or "")])}
        assert not imported & {"pickle", "cPickle", "dill", "cloudpickle", "marshal", "shelve"}, path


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
    real = digests_module.sha256_file
    monkeypatch.setattr(digests_module, "sha256_file", lambda p: calls.append(Path(p).name) or real(p))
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


def test_describe_files_outside_base(tmp_path):
    f = tmp_path / "a.tfrecord"
    f.write_bytes(b"a")
    with pytest.raises(ArtifactError, match=r"^input .*a\.tfrecord is not under .*elsewhere$"):
        describe_files([f], base=tmp_path / "elsewhere")
