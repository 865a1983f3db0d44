"""`--input s3://...` against a real S3-compatible HTTP server started here (moto's server
mode, reached by s3fs over HTTP through a proxy that counts object bytes and can drop a
connection): discovery, curate -> features giving the bytes of the local run, a cache hit
that reads no object bytes, a dropped connection, a 403 and a 404."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

pytest.importorskip("s3fs", reason="the [s3] extra (s3fs) is not installed")
pytest.importorskip("moto.server", reason="moto[server] (a test dependency) is not installed")

from pipelines.cli import main  # noqa: E402
from pipelines.stages.curate import ShardTask, curate_shard  # noqa: E402
from pipelines.config import load_config  # noqa: E402
from tests._s3server import S3Server  # noqa: E402
from womd_curation import storage  # noqa: E402
from womd_curation.errors import NoShardsError  # noqa: E402
from womd_curation.sources import find_url_split_shards  # noqa: E402
from womd_curation.synthetic import SyntheticConfig, generate_shards  # noqa: E402
from womd_curation.tfrecord import read_records  # noqa: E402

BUCKET = "womd-test"


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    mp = pytest.MonkeyPatch()
    srv = S3Server()
    for k, v in srv.env().items():
        mp.setenv(k, v)  # Dask workers started later inherit these
    import fsspec
    import s3fs

    s3fs.S3FileSystem.clear_instance_cache()
    fs = fsspec.filesystem("s3")
    fs.mkdir(BUCKET)
    root = tmp_path_factory.mktemp("womd")
    generate_shards(root / "training", SyntheticConfig(num_scenarios=24, num_shards=2, seed=5))
    generate_shards(root / "validation",
                    SyntheticConfig(num_scenarios=8, num_shards=1, seed=6, compress=True))
    for p in sorted(root.rglob("*")):
        if p.is_file():
            fs.put_file(str(p), f"{BUCKET}/womd/{p.relative_to(root).as_posix()}")
    fs.pipe(f"{BUCKET}/womd/training/_hidden.tfrecord", b"x")
    srv.root, srv.fs = root, fs
    yield srv
    srv.close()
    mp.undo()
    s3fs.S3FileSystem.clear_instance_cache()


def _errors(capsys) -> list[str]:
    """The error lines of a run; every stderr line is one of the CLI's (no traceback)."""
    lines = capsys.readouterr().err.strip().splitlines()
    assert all(ln.startswith("pipelines: ") for ln in lines), lines
    return [ln for ln in lines if ln.startswith("pipelines: error:")]


def _run(*args: str) -> int:
    return main(["run", *args, "--workers", "1", "--no-progress"])


@pytest.fixture(scope="module")
def scheduler(server):
    """One Dask cluster for the module (its worker sees the server's environment)."""
    import logging

    from distributed import LocalCluster

    with LocalCluster(n_workers=1, threads_per_worker=1, processes=True,
                      dashboard_address=":0", silence_logs=logging.CRITICAL) as cluster:
        yield cluster.scheduler_address


def _only_dir(art: Path, stage: str) -> Path:
    (d,) = [p for p in (art / stage).iterdir() if not p.name.startswith(".")]
    return d


def _only(art: Path, stage: str) -> dict:
    return json.loads((_only_dir(art, stage) / "manifest.json").read_text())


def _data_files(manifest: dict) -> dict:
    """The manifest's files but the dataset card (which names its source)."""
    return {k: v for k, v in manifest["files"].items() if k not in ("CARD.md", "card.json")}


def test_discovery_follows_the_local_rules(server):
    root, groups = find_url_split_shards(f"s3://{BUCKET}/womd")
    assert root == f"s3://{BUCKET}/womd"
    local = {s: sorted(p.relative_to(server.root / s).as_posix()
                       for p in (server.root / s).glob("*.tfrecord*")) for s in groups}
    assert sorted(groups) == ["training", "validation"]
    assert {s: [u.rsplit("/", 1)[-1] for u in v] for s, v in groups.items()} == local
    assert any(u.endswith(".gz") for u in groups["validation"])
    root, one = find_url_split_shards(groups["training"][0])
    assert (root, one) == (f"s3://{BUCKET}/womd/training", {"training": groups["training"][:1]})
    _, globbed = find_url_split_shards(f"s3://{BUCKET}/womd/training/*.tfrecord*", "mine")
    assert globbed == {"mine": groups["training"]}
    _, flat = find_url_split_shards(f"s3://{BUCKET}/womd/", "all")
    assert flat == {"all": sorted(groups["training"] + groups["validation"])}


def test_curate_and_features_from_the_bucket_give_the_local_bytes(server, scheduler, tmp_path,
                                                                  capsys):
    def run(*args: str) -> int:
        return _run(*args, "--scheduler", scheduler)

    assert run("curate", "--input", str(server.root), "--artifacts", str(tmp_path / "local")) == 0
    assert run("features", "--artifacts", str(tmp_path / "local")) == 0
    url = f"s3://{BUCKET}/womd"
    server.reset_stats()
    assert run("curate", "--input", url, "--artifacts", str(tmp_path / "s3")) == 0
    assert run("features", "--artifacts", str(tmp_path / "s3")) == 0
    assert server.stats.object_gets > 0
    for stage in ("curate", "features"):
        local, remote = _only(tmp_path / "local", stage), _only(tmp_path / "s3", stage)
        assert _data_files(remote) == _data_files(local), stage
        assert remote["counts"] == local["counts"], stage
    # The dataset card names its source (curate@FP, the shards' digests root: sha256 locally,
    # the store's identity for objects), so it differs exactly there.
    cards = [json.loads((_only_dir(tmp_path / where, "features") / "card.json").read_text())
             for where in ("local", "s3")]
    for card in cards:
        card.pop("curation").pop("artifact")
        card["source_shards"].pop("digests_root")
    assert cards[0] == cards[1]
    m = _only(tmp_path / "s3", "curate")
    assert m["extra"]["input_root"] == url
    for rec, loc in zip(m["inputs"]["shards"],
                        _only(tmp_path / "local", "curate")["inputs"]["shards"]):
        assert rec["path"] == loc["path"] and rec["size"] == loc["size"]
        assert rec["url"] == f"{url}/{rec['path']}" and rec["identity_kind"] == "s3-etag"
        assert rec["identity"] == server.fs.info(rec["url"])["ETag"].strip('"')
    assert "testing" not in json.dumps(m)  # no credentials in the manifest

    # a cache hit: only the listing, no object byte
    server.reset_stats()
    capsys.readouterr()
    assert run("curate", "--input", url, "--artifacts", str(tmp_path / "s3")) == 0
    assert "cache hit" in capsys.readouterr().out
    assert (server.stats.object_gets, server.stats.object_bytes) == (0, 0)

    # a rewritten object (same size, new content) is a new version
    data = server.fs.cat_file(m["inputs"]["shards"][0]["url"])
    server.fs.pipe_file(f"{BUCKET}/womd/training/extra.tfrecord", data)
    assert run("curate", "--input", url, "--artifacts", str(tmp_path / "s3")) == 0
    assert len([p for p in (tmp_path / "s3" / "curate").iterdir()
                if not p.name.startswith(".")]) == 2
    server.fs.rm_file(f"{BUCKET}/womd/training/extra.tfrecord")


def _task(server) -> tuple[ShardTask, ShardTask]:
    _, groups = find_url_split_shards(f"s3://{BUCKET}/womd")
    url = groups["training"][0]
    rel = url.split("/womd/", 1)[1]
    return (ShardTask("training", rel, url),
            ShardTask("training", rel, str(server.root / rel)))


def test_a_dropped_connection_is_retried_with_on_error_skip(server, monkeypatch):
    import s3fs

    monkeypatch.setattr(s3fs.S3FileSystem, "retries", 1)  # s3fs does not retry: we do
    monkeypatch.setattr(storage, "BACKOFF_S", 0.01)
    monkeypatch.setattr(storage, "CHUNK_BYTES", 1 << 16)
    remote, local = _task(server)
    config = load_config(None)["curate"]
    want = curate_shard(local, config, "skip")
    server.reset_stats()
    server.cut(remote.shard, after=30_000, times=2)
    try:
        got = curate_shard(remote, config, "skip")
    finally:
        server.clear_cuts()
    assert server.stats.cuts == 2
    assert got.equals(want)


def test_a_connection_that_stays_down(server, scheduler, monkeypatch, tmp_path, capsys):
    import s3fs

    monkeypatch.setattr(s3fs.S3FileSystem, "retries", 1)
    monkeypatch.setattr(storage, "BACKOFF_S", 0.01)
    monkeypatch.setattr(storage, "CHUNK_BYTES", 1 << 16)
    remote, local = _task(server)
    config = load_config(None)["curate"]
    want = curate_shard(local, config, "skip").to_pylist()
    server.cut(remote.shard, after=30_000, from_byte=300_000)
    try:
        got = curate_shard(remote, config, "skip").to_pylist()
        # --on-error fail, through the command line (no retries of ours: the first drop stops;
        # the worker reads the whole shard in its first request, which is cut)
        server.cut(remote.shard, after=30_000)
        rc = _run("curate", "--input", remote.path, "--artifacts", str(tmp_path / "a"),
                  "--scheduler", scheduler)
    finally:
        server.clear_cuts()
    *intact, failed = got
    assert intact == want[:len(intact)] and len(intact) < len(want)
    assert failed["reject_reason"].startswith("corrupt: read failed: ") and \
        "(after 4 tries), reading object byte " in failed["reject_reason"]
    assert rc == 1
    err = _errors(capsys)
    assert len(err) == 1 and err[0].startswith(f"pipelines: error: {remote.path} record 0 at "
                                               f"byte 0: read failed: "), err
    assert "reading object byte 0" in err[0]


def test_a_truncated_object_names_the_url_and_offset(server):
    data = (server.root / "training").glob("*.tfrecord-*")
    full = next(iter(sorted(data))).read_bytes()
    server.fs.pipe_file(f"{BUCKET}/cut/x.tfrecord", full[:-100])
    url = f"s3://{BUCKET}/cut/x.tfrecord"
    with pytest.raises(Exception, match=rf"^{url} record \d+ at byte \d+: truncated record"):
        list(read_records(url))


def test_missing_bucket_and_object_are_one_line_errors(server, tmp_path, capsys):
    for url, why in (("s3://no-such-bucket-x/womd", "no such object or bucket"),
                     (f"s3://{BUCKET}/nothing/here", "no such object, prefix or bucket")):
        assert _run("curate", "--input", url, "--artifacts", str(tmp_path)) == 1
        err = _errors(capsys)
        assert err == [f"pipelines: error: {url}: {why}"] or (
            len(err) == 1 and err[0].startswith(f"pipelines: error: {url}: {why}")), err
    with pytest.raises(NoShardsError):
        find_url_split_shards(f"s3://{BUCKET}/nothing")
    with pytest.raises(Exception, match=rf"^s3://{BUCKET}/womd/gone.tfrecord at byte 0: no such"):
        list(read_records(f"s3://{BUCKET}/womd/gone.tfrecord"))


def test_access_denied_is_a_one_line_error(server, tmp_path, capsys):
    url = f"s3://{BUCKET}/womd"
    server.require_auth(True)  # the server now checks keys; ours are unknown to it: 403
    try:
        rc = _run("curate", "--input", url, "--artifacts", str(tmp_path))
        with pytest.raises(Exception, match=rf"^{url}/training/x.tfrecord at byte 0: access "
                                            rf"denied"):
            list(read_records(f"{url}/training/x.tfrecord"))
    finally:
        server.require_auth(False)
    assert rc == 1
    err = _errors(capsys)
    assert len(err) == 1 and err[0].startswith(f"pipelines: error: {url}: access denied"), err


def test_an_object_store_artifact_root_is_refused(tmp_path, capsys):
    assert main(["run", "curate", "--input", str(tmp_path), "--artifacts",
                 "s3://bucket/art"]) == 1
    err = _errors(capsys)
    assert len(err) == 1 and "must be a POSIX filesystem path" in err[0] and \
        "atomic rename" in err[0]
