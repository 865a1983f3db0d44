"""Scale-out on a running Dask cluster: curate + features with 1 and 2 workers.

For each worker count a LocalCluster is started first (the "running cluster"), then
``pipelines run curate`` and ``pipelines run features`` run against it with ``--scheduler``
on a fresh artifact store (so the input digests are computed too, as Dask tasks). The
driver's serial share is the wall time outside the parallel phases (the shard tasks and the
digest tasks; the features store is assembled beside the shard tasks, so what of it happens
while they run counts as parallel): planning, stat-ing inputs, fingerprints, committing
partials, the rest of the assembly and writing the artifact.

    .venv/bin/python benchmarks/bench_scaleout.py [--scenarios 96] [--shards 8] [--repeat 2]
"""

from __future__ import annotations

import argparse
import contextlib
import io
import logging
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenarios", type=int, default=96)
    ap.add_argument("--shards", type=int, default=8)
    ap.add_argument("--size", choices=("small", "real"), default="real")
    ap.add_argument("--repeat", type=int, default=2)
    args = ap.parse_args()

    from distributed import LocalCluster

    import pipelines.execution as execution
    from pipelines.cli import main as cli
    from pipelines.stages import curate, features
    from womd_curation.synthetic import SyntheticConfig, generate_shards

    parallel = {"t": 0.0}

    def timed(fn):
        def wrapper(*a, **kw):
            t0 = time.perf_counter()
            try:
                return fn(*a, **kw)
            finally:
                parallel["t"] += time.perf_counter() - t0
        return wrapper

    curate.run_tasks = timed(curate.run_tasks)
    features.run_tasks = timed(features.run_tasks)
    execution.map_tasks = timed(execution.map_tasks)

    tmp = Path(tempfile.mkdtemp(prefix="bench_scaleout_"))
    shards = generate_shards(tmp / "in" / "training", SyntheticConfig(
        num_scenarios=args.scenarios, num_shards=args.shards, seed=1, size=args.size))
    mb = sum(p.stat().st_size for p in shards) / 1e6
    results = {}
    for workers in (1, 2):
        with LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                          dashboard_address=":0", silence_logs=logging.CRITICAL) as cluster:
            best = None
            for rep in range(args.repeat + 1):  # the first run warms the workers (imports)
                art = tmp / f"art-{workers}-{rep}"
                out = {}
                for stage in ("curate", "features"):
                    parallel["t"] = 0.0
                    t0 = time.perf_counter()
                    extra = ["--input", str(tmp / "in")] if stage == "curate" else []
                    with contextlib.redirect_stdout(io.StringIO()), \
                            contextlib.redirect_stderr(io.StringIO()):
                        assert cli(["run", stage, *extra, "--artifacts", str(art),
                                    "--scheduler", cluster.scheduler_address,
                                    "--no-progress"]) == 0
                    out[stage] = (time.perf_counter() - t0, parallel["t"])
                if rep and (best is None or sum(w for w, _ in out.values())
                            < sum(w for w, _ in best.values())):
                    best = out
            results[workers] = best
    print(f"{args.shards} shards, {args.scenarios} synthetic {args.size}-size scenarios, "
          f"{mb:.1f} MB; LocalCluster started before the runs (--scheduler); "
          f"{os.cpu_count()} cores; best of {args.repeat}")
    print(f"{'stage':10s} {'workers':>7s} {'wall s':>8s} {'parallel s':>11s} {'driver s':>9s} "
          f"{'serial share':>13s} {'speed-up':>9s}")
    for stage in ("curate", "features", "both"):
        for workers in (1, 2):
            r = results[workers]
            wall, par = (sum(v[0] for v in r.values()), sum(v[1] for v in r.values())) \
                if stage == "both" else r[stage]
            w1 = (sum(v[0] for v in results[1].values()) if stage == "both"
                  else results[1][stage][0])
            print(f"{stage:10s} {workers:7d} {wall:8.2f} {par:11.2f} {wall - par:9.2f} "
                  f"{(wall - par) / wall:13.1%} {w1 / wall:8.2f}x")
    return 0


if __name__ == "__main__":
    sys.exit(main())
