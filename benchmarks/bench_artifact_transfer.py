"""Push / pull of a features artifact, and reading it in place, against the local S3 server.

A real S3-compatible HTTP server (moto's server mode, on this machine, behind the tests'
counting proxy) is started; a features artifact (``--artifacts``' newest, default the demo
store ``demo_out/artifacts``; or one built here from ``--scenarios`` synthetic scenarios) is
pushed to it. Medians over ``--repeat`` runs of:

- push (to a fresh prefix), re-push (nothing to send: one listing and the digest record),
  pull (into a fresh local store, every file verified);
- read in place vs the local disk: ``load_split`` of the training split, ``SampleDataset``
  items 0..``--items`` in order, one epoch of ``numpy_iter.batches`` (batch 256, shuffled),
  and ``index.parquet`` through ``scan_table``.

A local server measures the client's overhead (HTTP, s3fs, zarr's FsspecStore), not a cloud
network: a real bucket adds latency per request, which hurts the many small Zarr chunks most.

    .venv/bin/python benchmarks/bench_artifact_transfer.py [--artifacts DIR] [--repeat 3]
"""

from __future__ import annotations

import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from _cli import parser  # noqa: E402
from tests._s3server import S3Server  # noqa: E402

BUCKET = "bench-artifacts"


def _median(fn, repeat: int) -> float:
    times = []
    for i in range(repeat):
        t0 = time.perf_counter()
        fn(i)
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def _features_store(args, tmp: Path):
    from pipelines.artifacts import ArtifactStore
    from pipelines.cli import main as cli

    store = ArtifactStore(args.artifacts)
    if store.latest("features") is None:
        from womd_curation.synthetic import SyntheticConfig, generate_shards

        generate_shards(tmp / "in" / "training", SyntheticConfig(num_scenarios=args.scenarios,
                                                                 num_shards=2, seed=1))
        store = ArtifactStore(tmp / "art")
        for stage in ("curate", "features"):
            assert cli(["run", stage, "--input", str(tmp / "in"), "--artifacts",
                        str(store.root), "--workers", "1", "--no-progress"]) == 0
    return store


def main() -> int:
    ap = parser(__doc__)
    ap.add_argument("--artifacts", default="demo_out/artifacts",
                    help="artifact store whose newest features artifact is measured")
    ap.add_argument("--scenarios", type=int, default=512,
                    help="synthetic scenarios of the features artifact built where the store "
                         "has none")
    ap.add_argument("--items", type=int, default=1024,
                    help="SampleDataset items read in order (at most the training samples)")
    ap.add_argument("--repeat", type=int, default=3, help="runs per number (median)")
    args = ap.parse_args()

    srv = S3Server()
    os.environ.update(srv.env())
    import fsspec

    from features.dataset import SampleDataset, load_split, scan_table
    from features.numpy_iter import batches
    from pipelines.artifacts import ArtifactStore
    from pipelines.artifacts.transfer import pull, push

    fsspec.filesystem("s3").mkdir(BUCKET)
    scratch = tempfile.TemporaryDirectory(prefix="bench_transfer_")
    tmp = Path(scratch.name)
    store = _features_store(args, tmp)
    m = store.latest("features")
    local = store.path("features", m.fingerprint)
    mb = m.total_bytes / 1e6
    n_train = m.counts["samples_by_split"].get("training", 0)
    print(f"{m.ref}: {len(m.files)} files, {mb:.1f} MB, {n_train} training samples; "
          f"moto on 127.0.0.1, median of {args.repeat}")

    t_push = _median(lambda i: push(store, f"s3://{BUCKET}/p{i}", [m]), args.repeat)
    t_again = _median(lambda i: push(store, f"s3://{BUCKET}/p0", [m]), args.repeat)
    t_pull = _median(lambda i: pull(ArtifactStore(tmp / f"pull{i}"), f"s3://{BUCKET}/p0",
                                    m.ref), args.repeat)
    fs = fsspec.filesystem("s3")
    t_put = _median(lambda i: fs.put(str(local), f"{BUCKET}/raw{i}", recursive=True),
                    args.repeat)
    t_get = _median(lambda i: fs.get(f"{BUCKET}/raw0", str(tmp / f"raw{i}"), recursive=True),
                    args.repeat)
    print("\n| transfer | s | MB/s |\n|---|---|---|")
    print(f"| s3fs put, recursive (no digests; the floor) | {t_put:.2f} | {mb / t_put:.0f} |")
    print(f"| s3fs get, recursive (no digests; the floor) | {t_get:.2f} | {mb / t_get:.0f} |")
    print(f"| push (fresh prefix) | {t_push:.2f} | {mb / t_push:.0f} |")
    print(f"| re-push (all there) | {t_again:.3f} | |")
    print(f"| pull (verified) | {t_pull:.2f} | {mb / t_pull:.0f} |")

    remote = f"s3://{BUCKET}/p0/features/{m.fingerprint}"
    n_items = min(args.items, n_train)

    def reads(where) -> dict[str, float]:
        group = f"{where}/samples.zarr/training"

        def items(_):
            ds = SampleDataset(group)
            for i in range(n_items):
                ds[i]

        def epoch(_):
            for _b in batches(where, "training", 256, seed=0):
                pass

        return {
            "load_split (training)": _median(lambda _: load_split(group), args.repeat),
            f"SampleDataset items 0..{n_items - 1}": _median(items, args.repeat),
            "numpy batches, 1 epoch": _median(epoch, args.repeat),
            "index.parquet (scan_table)": _median(
                lambda _: scan_table(f"{where}/index.parquet").collect(), args.repeat),
        }

    here, there = reads(str(local)), reads(remote)
    print("\n| read | local disk s | local S3 s | S3 / local | S3 samples/s |\n"
          "|---|---|---|---|---|")
    for key in here:
        n = n_items if key.startswith("SampleDataset") else n_train
        rate = "" if key.startswith("index") else f"{n / there[key]:,.0f}"
        print(f"| {key} | {here[key]:.3f} | {there[key]:.3f} | {there[key] / here[key]:.1f}x "
              f"| {rate} |")
    srv.close()
    scratch.cleanup()
    return 0


if __name__ == "__main__":
    sys.exit(main())
