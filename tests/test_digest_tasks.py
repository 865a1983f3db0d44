"""Input digests as Dask tasks (`--scheduler`): the driver reads no shard bytes, the digests
and fingerprints are those the driver would compute, and the digest cache (path, size,
mtime, inode) still spares unchanged shards."""

from __future__ import annotations

import json
import logging

import pytest

from pipelines.artifacts import describe_files
from pipelines.cli import main
from pipelines.execution import Execution, input_hasher
from womd_curation.synthetic import SyntheticConfig, generate_shards


@pytest.fixture(scope="module")
def cluster():
    from distributed import LocalCluster

    with LocalCluster(n_workers=1, threads_per_worker=1, processes=True,
                      dashboard_address=":0", silence_logs=logging.CRITICAL) as c:
        yield c.scheduler_address


def test_no_hasher_without_a_scheduler_for_local_inputs():
    assert input_hasher(Execution(), remote=False) is None
    assert input_hasher(Execution(scheduler="tcp://x:1"), remote=False) is not None
    assert input_hasher(Execution(), remote=True) is not None


def test_task_digests_equal_driver_digests_and_are_cached(tmp_path, cluster, monkeypatch):
    shards = generate_shards(tmp_path / "in", SyntheticConfig(num_scenarios=6, num_shards=3))
    want = describe_files(shards, base=tmp_path / "in")
    hasher = input_hasher(Execution(scheduler=cluster), remote=False)
    asked: list[list[str]] = []

    def counting(paths: list[str]) -> list[str]:
        asked.append(paths)
        return hasher(paths)

    # the driver opens no shard: every digest comes from a task
    import pipelines.artifacts.digests as digests

    monkeypatch.setattr(digests, "sha256_file", _no_driver_reads)
    cache = tmp_path / "cache.json"
    assert describe_files(shards, base=tmp_path / "in", digest_cache=cache,
                          hasher=counting) == want
    assert describe_files(shards, base=tmp_path / "in", digest_cache=cache,
                          hasher=counting) == want
    assert [len(a) for a in asked] == [3]  # the second call was all cache hits


def _no_driver_reads(path):
    raise AssertionError(f"the driver read {path}")


def test_a_scheduler_run_has_the_fingerprint_of_a_local_run(tmp_path, cluster):
    generate_shards(tmp_path / "in", SyntheticConfig(num_scenarios=8, num_shards=2, seed=3))
    fps = []
    for name, extra in (("a", []), ("b", ["--scheduler", cluster])):
        assert main(["run", "curate", "--input", str(tmp_path / "in"), "--artifacts",
                     str(tmp_path / name), "--workers", "1", "--no-progress", *extra]) == 0
        (d,) = [p for p in (tmp_path / name / "curate").iterdir() if not p.name.startswith(".")]
        m = json.loads((d / "manifest.json").read_text())
        fps.append((m["fingerprint"], m["inputs"]))
    assert fps[0] == fps[1]


def test_object_identities_per_store():
    from pipelines.artifacts.digests import object_identity

    assert object_identity("s3://b/k", {"ETag": '"abc"', "size": 3}) == ("s3-etag", "abc")
    assert object_identity("s3://b/k", {"ETag": '"abc"', "VersionId": "v1"}) == \
        ("s3-etag", "abc@v1")
    assert object_identity("gs://b/k", {"generation": "17", "md5Hash": "bWQ1"}) == \
        ("gcs-generation", "17:bWQ1")
    assert object_identity("gs://b/k", {"generation": 17, "crc32c": "Y3Jj"}) == \
        ("gcs-generation", "17:Y3Jj")
    assert object_identity("abfs://c/k", {"etag": "0x8D"}) == ("azure-etag", "0x8D")
    assert object_identity("memory://b/k", {"size": 3}) is None
    assert object_identity("s3://b/k", {"size": 3}) is None  # a store without ETags


def test_stores_without_an_identity_get_a_content_hash(tmp_path):
    import hashlib

    import fsspec

    fs = fsspec.filesystem("memory")
    fs.pipe("memory://noid/a/x.tfrecord", b"abc" * 1000)
    fs.pipe("memory://noid/a/y.tfrecord", b"")
    got = describe_files(["memory://noid/a/x.tfrecord", "memory://noid/a/y.tfrecord"],
                         base="memory://noid/a", digest_cache=tmp_path / "c.json")
    assert got == [{"path": "x.tfrecord", "size": 3000, "url": "memory://noid/a/x.tfrecord",
                    "identity_kind": "sha256",
                    "identity": hashlib.sha256(b"abc" * 1000).hexdigest()},
                   {"path": "y.tfrecord", "size": 0, "url": "memory://noid/a/y.tfrecord",
                    "identity_kind": "sha256", "identity": hashlib.sha256(b"").hexdigest()}]
