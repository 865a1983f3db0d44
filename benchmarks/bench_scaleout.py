"""Scale-out on a running Dask cluster: curate + features with 1 and 2 workers (`--workers`).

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

import contextlib
import io
import logging
import os
import sys
import tempfile
import time
from pathlib import Path
from unittest import mock

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from _cli import parser  # noqa: E402


def main() -> int:
    ap = parser(__doc__)
    ap.add_argument("--scenarios", type=int, default=96,
                    help="synthetic scenarios, over all shards")
    ap.add_argument("--shards", type=int, default=8, help="shards (the Dask tasks)")
    ap.add_argument("--size", choices=("small", "real"), default="real",
                    help="synthetic scenario size (real: WOMD-sized)")
    ap.add_argument("--repeat", type=int, default=2,
                    help="timed runs per worker count (best of), after one warm-up run")
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2],
                    help="worker counts, one running LocalCluster each; the speed-up is "
                         "against the first")
    args = ap.parse_args()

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

    scratch = tempfile.TemporaryDirectory(prefix="bench_scaleout_")
    tmp = Path(scratch.name)
    shards = generate_shards(tmp / "in" / "training", SyntheticConfig(
        num_scenarios=args.scenarios, num_shards=args.shards, seed=1, size=args.size))
    mb = sum(p.stat().st_size for p in shards) / 1e6
    with contextlib.ExitStack() as patches:     # the parallel phases, timed (undone after)
        for module, name in ((curate, "run_tasks"), (features, "run_tasks"),
                             (execution, "map_tasks")):
            patches.enter_context(mock.patch.object(module, name, timed(getattr(module, name))))
        results = _runs(args, tmp, cli, parallel)
    scratch.cleanup()
    _report(args, mb, results)
    return 0


def _runs(args, tmp: Path, cli, parallel: dict[str, float]) -> dict[int, dict]:
    """{workers: {stage: (wall s, parallel s)}}, the best of --repeat runs on a running
    LocalCluster of that many workers."""
    from distributed import LocalCluster

    results = {}
    for workers in args.workers:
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
    return results


def _report(args, mb: float, results: dict[int, dict]) -> None:
    first = args.workers[0]
    print(f"{args.shards} shards, {args.scenarios} synthetic {args.size}-size scenarios, "
          f"{mb:.1f} MB; LocalCluster started before the runs (--scheduler); "
          f"{os.cpu_count()} cores; best of {args.repeat}")
    print(f"{'stage':10s} {'workers':>7s} {'wall s':>8s} {'parallel s':>11s} {'driver s':>9s} "
          f"{'serial share':>13s} {'speed-up':>9s}")
    for stage in ("curate", "features", "both"):
        for workers in args.workers:
            r = results[workers]
            wall, par = (sum(v[0] for v in r.values()), sum(v[1] for v in r.values())) \
                if stage == "both" else r[stage]
            w1 = (sum(v[0] for v in results[first].values()) if stage == "both"
                  else results[first][stage][0])
            print(f"{stage:10s} {workers:7d} {wall:8.2f} {par:11.2f} {wall - par:9.2f} "
                  f"{(wall - par) / wall:13.1%} {w1 / wall:8.2f}x")


if __name__ == "__main__":
    sys.exit(main())
