"""Curate reading from object storage vs the local disk, and what a cache hit reads.

A real S3-compatible HTTP server (moto's server mode, on this machine) is started behind the
tests' counting proxy; synthetic WOMD-size shards are written to the disk and uploaded. Then:

- read: ``read_records`` over every shard (framing + both CRCs), one process;
- curate (one core): ``curate_shard`` per shard in this process, as bench_stages runs tasks;
- curate (CLI): ``pipelines run curate`` on a LocalCluster of ``--workers`` processes;
- cache hit: the same CLI run again on the bucket: object GETs and object bytes served
  (counted by the proxy; the listing is not an object read), expected 0 and 0.

A local server measures the client's overhead (HTTP, s3fs, streaming, copies), not a cloud
network: real buckets add latency and bandwidth limits that read-ahead hides only in part.

    .venv/bin/python benchmarks/bench_object_store.py [--scenarios 64] [--shards 4] [--workers 2]
"""

from __future__ import annotations

import contextlib
import io
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from _cli import parser  # noqa: E402
from tests._s3server import S3Server  # noqa: E402

BUCKET = "bench-womd"


def _best(fn, repeat: int) -> float:
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def main() -> int:
    ap = parser(__doc__)
    ap.add_argument("--scenarios", type=int, default=64,
                    help="WOMD-size synthetic scenarios, over all shards")
    ap.add_argument("--shards", type=int, default=4, help="shards written and uploaded")
    ap.add_argument("--workers", type=int, default=2,
                    help="LocalCluster processes of the CLI runs (1: in-process tasks)")
    ap.add_argument("--repeat", type=int, default=3, help="runs of the read rows (best of)")
    args = ap.parse_args()

    srv = S3Server()
    os.environ.update(srv.env())  # before any client or Dask worker exists
    import fsspec

    from pipelines.cli import main as cli
    from pipelines.config import load_config
    from pipelines.stages.curate import ShardTask, curate_shard
    from womd_curation.sources import find_url_split_shards
    from womd_curation.synthetic import SyntheticConfig, generate_shards
    from womd_curation.tfrecord import read_records

    scratch = tempfile.TemporaryDirectory(prefix="bench_object_store_")
    tmp = Path(scratch.name)
    shards = generate_shards(tmp / "in" / "training", SyntheticConfig(
        num_scenarios=args.scenarios, num_shards=args.shards, seed=1, size="real"))
    fs = fsspec.filesystem("s3")
    fs.mkdir(BUCKET)
    for p in shards:
        fs.put_file(str(p), f"{BUCKET}/in/training/{p.name}")
    url = f"s3://{BUCKET}/in"
    _, groups = find_url_split_shards(url)
    urls = groups["training"]
    total_mb = sum(p.stat().st_size for p in shards) / 1e6
    config = load_config(None)["curate"]
    rows = []

    def read_all(paths):
        return sum(len(r.data) for p in paths for r in read_records(p))

    def curate_all(tasks):
        return sum(curate_shard(t, config, "fail").num_rows for t in tasks)

    local_tasks = [ShardTask("training", p.name, str(p)) for p in shards]
    remote_tasks = [ShardTask("training", u.rsplit("/", 1)[-1], u) for u in urls]
    for what, fn, a, b in (("read (framing + CRC), 1 process", read_all, shards, urls),
                           ("curate, 1 core (in-process tasks)", curate_all, local_tasks,
                            remote_tasks)):
        fn(a), fn(b)  # warm: page cache, imports, connections
        t_local, t_remote = _best(lambda: fn(a), args.repeat), _best(lambda: fn(b), args.repeat)
        rows.append((what, t_local, t_remote))

    # the server's ceiling: whole objects in one GET each (no streaming, no framing)
    t_cat = _best(lambda: [fs.cat_file(u) for u in urls], args.repeat)

    def cli_run(inp: str, art: Path) -> float:
        t0 = time.perf_counter()
        with contextlib.redirect_stdout(io.StringIO()):
            assert cli(["run", "curate", "--input", inp, "--artifacts", str(art), "--workers",
                        str(args.workers), "--no-progress"]) == 0
        return time.perf_counter() - t0

    t_local = cli_run(str(tmp / "in"), tmp / "art-local")
    srv.reset_stats()
    t_remote = cli_run(url, tmp / "art-s3")
    built_gets, built_bytes = srv.stats.object_gets, srv.stats.object_bytes
    rows.append((f"curate CLI, LocalCluster of {args.workers} (incl. start)", t_local, t_remote))
    srv.reset_stats()
    t_hit = cli_run(url, tmp / "art-s3")
    hit_gets, hit_bytes = srv.stats.object_gets, srv.stats.object_bytes

    n = args.scenarios
    print(f"{args.shards} shards, {n} WOMD-size synthetic scenarios, {total_mb:.1f} MB; "
          f"S3 server: moto on 127.0.0.1 (through a counting proxy); best of {args.repeat}")
    print(f"{'':44s} {'local disk':>22s} {'S3 server':>22s} {'S3/local':>9s}")
    for what, a, b in rows:
        print(f"{what:44s} {a:7.2f} s {n / a:7.0f} rec/s  {b:7.2f} s {n / b:7.0f} rec/s "
              f"{b / a:8.2f}x")
    print(f"{'read MB/s (1 process)':44s} {total_mb / rows[0][1]:14.0f} MB/s "
          f"{total_mb / rows[0][2]:14.0f} MB/s")
    print(f"{'server ceiling: whole-object GETs (cat_file)':44s} {'':>22s} "
          f"{total_mb / t_cat:14.0f} MB/s")
    print(f"building from the bucket: {built_gets} object GETs, {built_bytes / 1e6:.1f} MB "
          f"served (shards: {total_mb:.1f} MB)")
    print(f"cache hit on the bucket:  {hit_gets} object GETs, {hit_bytes} object bytes read, "
          f"{t_hit:.2f} s")
    srv.close()
    scratch.cleanup()
    return 0


if __name__ == "__main__":
    sys.exit(main())
