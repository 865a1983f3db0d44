"""Artifacts that travel, against a real S3 HTTP server (moto, through the counting proxy):
push / pull byte for byte, a killed push resumed, a damaged object caught on pull, training
from a pulled chain without shards, selections, reading a pushed artifact in place, and the
dataset card."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import polars as pl
import pytest

pytest.importorskip("s3fs", reason="the [s3] extra (s3fs) is not installed")
pytest.importorskip("moto.server", reason="moto[server] (a test dependency) is not installed")

from pipelines.artifacts import ArtifactError, ArtifactStore  # noqa: E402
from pipelines.artifacts import transfer  # noqa: E402
from pipelines.artifacts.remote import RemoteStore  # noqa: E402
from pipelines.cli import main  # noqa: E402
from tests._s3server import S3Server  # noqa: E402
from womd_curation.synthetic import SyntheticConfig, generate_shards  # noqa: E402

BUCKET = "artifacts-test"
CHAIN = ("features", "stats", "pca", "latents")
TRAIN = ["--set", "train.preset=demo", "--set", "train.steps=2", "--set", "train.batch_size=16",
         "--set", "train.checkpoint_every=2", "--workers", "1", "--no-progress"]


@pytest.fixture(scope="module")
def server():
    mp = pytest.MonkeyPatch()
    srv = S3Server()
    for k, v in srv.env().items():
        mp.setenv(k, v)
    import fsspec
    import s3fs

    s3fs.S3FileSystem.clear_instance_cache()
    srv.fs = fsspec.filesystem("s3")
    srv.fs.mkdir(BUCKET)
    yield srv
    srv.close()
    mp.undo()
    s3fs.S3FileSystem.clear_instance_cache()


@pytest.fixture(scope="module")
def chain(tmp_path_factory) -> tuple[Path, ArtifactStore]:
    root = tmp_path_factory.mktemp("transfer")
    generate_shards(root / "in" / "training", SyntheticConfig(num_scenarios=48, num_shards=2, seed=5))
    generate_shards(root / "in" / "validation", SyntheticConfig(num_scenarios=12, num_shards=1, seed=6))
    assert main(["run", "data", "--input", str(root / "in"), "--artifacts", str(root / "art"),
                 "--workers", "1", "--no-progress"]) == 0
    return root, ArtifactStore(root / "art")


@pytest.fixture(scope="module")
def pushed(server, chain) -> str:
    _, store = chain
    url = f"s3://{BUCKET}/store"
    report = transfer.push(store, url, [store.latest(s) for s in CHAIN])
    assert sorted(report.artifacts) == sorted(store.latest(s).ref for s in CHAIN)
    assert report.lineage_only == [store.latest("curate").ref]
    return url


def _errors(capsys) -> list[str]:
    """The error lines of a command (each one line; no traceback)."""
    lines = capsys.readouterr().err.strip().splitlines()
    assert all(ln.startswith("pipelines: ") for ln in lines), lines
    return [ln for ln in lines if ln.startswith("pipelines: error:")]


def _files(d: Path) -> dict[str, bytes]:
    return {p.relative_to(d).as_posix(): p.read_bytes() for p in sorted(d.rglob("*"))
            if p.is_file()}


def test_push_then_pull_gives_identical_bytes_and_fingerprints(chain, pushed, tmp_path, capsys):
    _, store = chain
    here = ArtifactStore(tmp_path / "art")
    for stage in CHAIN:
        m = store.latest(stage)
        transfer.pull(here, pushed, m.ref)
        assert _files(here.path(stage, m.fingerprint)) == _files(store.path(stage, m.fingerprint))
        assert here.load_manifest(stage, m.fingerprint) == m
    assert main(["verify", "--artifacts", str(tmp_path / "art")]) == 0
    again = transfer.push(store, pushed, [store.latest(s) for s in CHAIN])
    assert (again.sent, again.artifacts) == (0, [])  # everything already there
    capsys.readouterr()
    assert main(["ls", "--store", pushed]) == 0
    out = capsys.readouterr().out
    assert all(store.latest(s).ref in out for s in CHAIN)
    assert f"lineage-only manifest(s) (no files): {store.latest('curate').ref}" in out


def _objects(server, prefix: str) -> dict[str, str]:
    server.fs.invalidate_cache()
    return {k.rsplit(f"{prefix}/", 1)[1]: v["ETag"]
            for k, v in server.fs.find(f"{BUCKET}/{prefix}", detail=True).items()}


def test_a_killed_push_resumes_sending_only_the_missing_files(server, chain, monkeypatch):
    _, store = chain
    m = store.latest("features")
    url, prefix = f"s3://{BUCKET}/killed", f"killed/features/{m.fingerprint}"
    monkeypatch.setattr(transfer, "LEDGER_EVERY", 1000)  # only the final write in `finally`
    sent = []

    def die(rel: str) -> None:
        sent.append(rel)
        if len(sent) == 5:
            raise KeyboardInterrupt  # killed midway

    with pytest.raises(KeyboardInterrupt):
        transfer.push(store, url, [m], on_file=die)
    there = _objects(server, prefix)
    assert "manifest.json" not in there  # a reader sees no artifact
    assert 5 <= len(there) < len(m.files)
    report = transfer.push(store, url, [m])
    assert report.sent == len(m.files) - len(there)
    assert (report.skipped, report.checked) == (len(there), 0)
    after = _objects(server, prefix)
    assert {k: after[k] for k in there} == there  # nothing sent twice
    assert set(after) == set(m.files) | {"manifest.json"}

    # killed before its digest record was written (kill -9): the objects there are read back
    # and hashed, not sent again
    url, prefix = f"s3://{BUCKET}/killed9", f"killed9/features/{m.fingerprint}"
    sent.clear()
    with pytest.raises(KeyboardInterrupt):
        transfer.push(store, url, [m], on_file=die)
    server.fs.rm_file(f"{BUCKET}/killed9/features/.{m.fingerprint}.digests.json")
    there = _objects(server, prefix)
    report = transfer.push(store, url, [m])
    assert (report.sent, report.checked) == (len(m.files) - len(there), len(there))


def test_a_corrupted_object_is_caught_on_pull(server, chain, tmp_path, capsys):
    _, store = chain
    m = store.latest("stats")
    url = f"s3://{BUCKET}/damaged"
    transfer.push(store, url, [m])
    rel = sorted(m.files)[0]
    key = f"{BUCKET}/damaged/stats/{m.fingerprint}/{rel}"
    data = bytearray(server.fs.cat_file(key))
    data[len(data) // 2] ^= 0xFF  # one flipped byte, same size
    server.fs.pipe_file(key, bytes(data))
    art = tmp_path / "art"
    capsys.readouterr()
    assert main(["pull", url, m.ref, "--artifacts", str(art)]) == 1
    (err,) = _errors(capsys)
    assert f"damaged/stats/{m.fingerprint}/{rel}: corrupt object" in err
    assert not ArtifactStore(art).exists("stats", m.fingerprint)
    assert main(["verify", "--store", url]) == 1  # reads every object back
    assert f"{m.ref}: digest mismatch: {rel}" in capsys.readouterr().out
    # a push sees the object changed (its ETag) and sends it again; then the pull succeeds
    assert transfer.push(store, url, [m]).sent == 1
    assert main(["verify", "--store", url, m.ref]) == 0
    assert main(["pull", url, m.ref, "--artifacts", str(art)]) == 0
    assert ArtifactStore(art).verify("stats", m.fingerprint) == []


def test_train_runs_from_a_pulled_chain_without_shards(chain, pushed, tmp_path, capsys):
    root, store = chain
    lat = store.latest("latents")
    art = tmp_path / "gpu-host"
    assert main(["pull", pushed, lat.ref, "--with-upstream", "--artifacts", str(art)]) == 0
    out = capsys.readouterr().out
    assert "not pulled (only their manifests" in out and store.latest("curate").ref in out
    here = ArtifactStore(art)
    assert sorted(here.stages()) == sorted(CHAIN)  # no curate artifact, no shards
    capsys.readouterr()
    assert main(["run", "latents", "--artifacts", str(art), "--no-progress"]) == 0
    assert f"{lat.ref}: cache hit, skipped" in capsys.readouterr().out  # pulled = built here
    assert main(["run", "train", "--artifacts", str(art), *TRAIN]) == 0
    (m,) = here.list_stage("train")
    assert m.inputs["latents"] == lat.fingerprint and m.counts["steps"] == 2


def test_a_selection_changes_the_train_fingerprint_and_sample_count(chain, tmp_path, capsys):
    from pipelines import selection
    from pipelines.stages.base import StageError

    root, store = chain
    art = tmp_path / "art"
    shutil.copytree(root / "art", art, ignore=shutil.ignore_patterns("train"))
    here = ArtifactStore(art)
    features = here.latest("features")
    where = "maneuver IN ('left', 'right') AND split = 'training'"
    assert main(["select", "--from", features.ref, "--where", where,
                 "--artifacts", str(art)]) == 0
    sel = here.latest("selection")
    index = pl.read_parquet(here.path("features", features.fingerprint) / "index.parquet")
    want = index.filter(pl.col("maneuver").is_in(["left", "right"])
                        & (pl.col("split") == "training"))
    assert 0 < sel.counts["samples"] == want.height < (index["split"] == "training").sum()
    # the same samples from a polars frame: the same selection (fingerprinted by content)
    again, hit = selection.select(here, features, want.select("sample_id").reverse())
    assert hit and again.fingerprint == sel.fingerprint
    with pytest.raises(StageError, match=r"^selection: 1 of 2 sample ids are not in features@"):
        selection.select(here, features, pl.DataFrame({"sample_id": [want["sample_id"][0],
                                                                     "no-such-sample"]}))

    assert main(["run", "train", "--artifacts", str(art), *TRAIN]) == 0
    assert main(["run", "train", "--artifacts", str(art), *TRAIN,
                 "--set", f"train.selection={sel.ref}"]) == 0
    full, chosen = here.list_stage("train")
    assert chosen.fingerprint != full.fingerprint and chosen.inputs["selection"] == sel.fingerprint
    complete = np.asarray(__import__("zarr").open_group(
        str(here.path("latents", here.latest("latents").fingerprint) / "latents.zarr"
            / "training"), mode="r")["complete"][:])
    picked = np.zeros(len(complete), bool)
    picked[want["sample_index"].to_numpy()] = True
    assert chosen.counts["train_samples"] == int((complete & picked).sum())
    assert full.counts["train_samples"] == int(complete.sum())

    other = ArtifactStore(tmp_path / "other")  # a selection of another features artifact
    capsys.readouterr()
    assert main(["run", "train", "--artifacts", str(art), *TRAIN,
                 "--set", "train.selection=selection@00"]) == 1
    assert "train.selection=selection@00: no committed artifact matches" in \
        capsys.readouterr().err
    del other


def test_evaluate_scores_only_the_selected_samples(chain):
    from pipelines import selection
    from pipelines.stages.base import RunContext
    from pipelines.stages.evaluate import load_scored_split

    _, store = chain
    features = store.latest("features")
    ctx = RunContext(store=store, config={})
    full, full_index = load_scored_split(ctx, features, "validation", 0)
    sel, _ = selection.select_where(store, features, "split = 'validation' AND "
                                    "sample_index % 2 = 1")
    _, rows = selection.resolve(store, sel.ref, features, "evaluate.selection")
    idx = selection.split_rows(rows, "validation")
    arrays, index = load_scored_split(ctx, features, "validation", 0, idx)
    assert index["sample_index"].to_list() == idx.tolist() == list(range(1, len(full_index), 2))
    for k, v in arrays.items():
        assert np.array_equal(v, full[k][idx]), k


def test_reading_a_pushed_artifact_in_place_equals_the_local_copy(chain, pushed):
    from features.dataset import SampleDataset, load_split, scan_table
    from features.numpy_iter import batches

    _, store = chain
    m = store.latest("features")
    local = store.path("features", m.fingerprint)
    remote = f"{pushed}/features/{m.fingerprint}"
    assert scan_table(f"{remote}/index.parquet").collect().equals(
        pl.read_parquet(local / "index.parquet"))
    curate = store.latest("curate")  # not pushed: its table is read from the bucket all the same
    assert scan_table(local.parent.parent / "curate" / curate.fingerprint
                      / "curation.parquet").collect().height == curate.counts["rows"]
    here, there = load_split(local / "samples.zarr" / "training"), \
        load_split(f"{remote}/samples.zarr/training")
    assert here.keys() == there.keys()
    assert all(np.array_equal(here[k], there[k]) for k in here)
    ds = SampleDataset(f"{remote}/samples.zarr/validation")
    ref = SampleDataset(local / "samples.zarr" / "validation")
    assert len(ds) == len(ref) > 0
    for i in (0, len(ds) - 1):
        assert all(np.array_equal(ds[i][k].numpy(), ref[i][k].numpy()) for k in ref[i])
    a = next(batches(remote, "training", 8, seed=3))
    b = next(batches(local, "training", 8, seed=3))
    assert all(np.array_equal(a[k], b[k]) for k in b)


def test_the_features_artifact_carries_its_dataset_card(chain, capsys):
    _, store = chain
    m = store.latest("features")
    curate = store.latest("curate")
    d = store.path("features", m.fingerprint)
    card = json.loads((d / "card.json").read_text())
    assert card["source_shards"]["count"] == 3
    assert card["source_shards"]["bytes"] == sum(s["size"] for s in curate.inputs["shards"])
    assert card["curation"]["thresholds"] == curate.config
    assert card["curation"]["rejected_by_reason"] == curate.counts["rejected_by_reason"]
    assert card["splits"] == m.counts["samples_by_split"]
    assert card["store_bytes"] == m.counts["store_bytes"]
    assert card["ego_mode"] == "sdc" and "Waymo Dataset License" in card["licence"]
    assert {s["name"] for s in card["schema"]} >= {"future", "agents", "map"}
    assert "CARD.md" in m.files and "card.json" in m.files
    capsys.readouterr()
    assert main(["show", "features", "--artifacts", str(store.root)]) == 0
    out = capsys.readouterr().out
    assert f"# Dataset card: {m.ref}" in out and "pipelines run curate --input SHARDS" in out


def test_pull_of_an_absent_artifact_is_one_line(pushed, tmp_path, capsys):
    capsys.readouterr()
    assert main(["pull", pushed, "train", "--artifacts", str(tmp_path / "a")]) == 1
    (err,) = _errors(capsys)
    assert "no artifact matches train at s3://" in err
    with pytest.raises(ArtifactError):
        RemoteStore(pushed).resolve("features@zz")


def test_an_interrupted_pull_resumes_with_the_files_already_verified(server, chain, pushed,
                                                                     tmp_path, monkeypatch):
    _, store = chain
    m = store.latest("features")
    here = ArtifactStore(tmp_path / "art")
    fs = RemoteStore(pushed).fs
    real, calls = fs.get_file, []

    def flaky(*a, **kw):
        calls.append(1)
        if len(calls) > 6:
            raise ConnectionResetError("connection reset by peer")
        return real(*a, **kw)

    monkeypatch.setattr(fs, "get_file", flaky)  # the connection drops after 6 files
    with pytest.raises(ArtifactError, match="read failed: ConnectionResetError"):
        transfer.pull(here, pushed, m.ref)
    monkeypatch.setattr(fs, "get_file", real)
    assert not here.exists("features", m.fingerprint)
    parts = here.root / "features" / f".{m.fingerprint}.partial" / "parts"
    kept = [p for p in parts.iterdir() if not p.name.startswith(".")]
    assert 1 <= len(kept) <= 6
    unique = {f["sha256"] for f in m.files.values()}
    report = transfer.pull(here, pushed, m.ref)
    assert (report.sent, report.skipped) == (len(unique) - len(kept), len(kept))
    assert here.verify("features", m.fingerprint) == []


def test_a_folder_is_a_store_too(chain, tmp_path):
    _, store = chain
    m = store.latest("pca")
    shared = tmp_path / "shared"
    assert transfer.push(store, str(shared), [m]).sent == len(m.files)
    assert RemoteStore(str(shared)).lineage_only() == sorted(
        p.ref for _, _, p in store.lineage(m))  # stats, features, curate: manifests only
    here = ArtifactStore(tmp_path / "art")
    transfer.pull(here, str(shared), "pca")
    assert _files(here.path("pca", m.fingerprint)) == _files(store.path("pca", m.fingerprint))
    assert transfer.push(store, f"file://{shared}", [m]).sent == 0


def test_a_selection_from_the_curation_table(chain):
    from pipelines import selection

    _, store = chain
    features = store.latest("features")
    sel, _ = selection.select_where(store, features, "ego_displacement_m > 30", "curation")
    report = pl.read_parquet(store.path("curate", features.inputs["curate"]) / "curation.parquet")
    index = pl.read_parquet(store.path("features", features.fingerprint) / "index.parquet")
    far = report.filter(pl.col("kept") & (pl.col("ego_displacement_m") > 30))
    rows = pl.read_parquet(store.path("selection", sel.fingerprint) / "selection.parquet")
    want = index.join(far.select("shard", "record_index").with_columns(
        pl.col("record_index").cast(pl.Int64)), on=["shard", "record_index"])
    assert 0 < rows.height == want.height < index.height
    assert sorted(rows["sample_id"].to_list()) == sorted(want["sample_id"].to_list())
    assert sel.extra["query"] == {"where": "ego_displacement_m > 30", "table": "curation"}
