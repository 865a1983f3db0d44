"""Curate and features throughput on WOMD-sized synthetic shards, worker scaling, store size,
and driver memory against the number of shards.

    python benchmarks/bench_stages.py [--scenarios-per-shard 50] [--shards 4] [--repeats 3]
                                      [--input DIR] [--per-core-only]

`--input DIR` measures a folder of real shards instead of generated ones (per core only).
The statistics of the measured records (tracks, map features, map points per scenario) are
printed first, so synthetic and real inputs can be compared.

Per-core numbers run the stage's shard task in this process (read + CRC + decode + filters,
and for features also extraction), so they exclude Dask; the scaling rows run the whole
stage (`pipelines run ... --scheduler`) on an already started LocalCluster of 1 and 2 workers
(the cluster start, ~2-3 s, is paid once per `pipelines run` with the default cluster and is
left out) and report the median wall time of `--repeats` runs. Memory: the driver's peak RSS for the
features stage on N and 4N shards (a streamed stage does not grow with N).
"""

from __future__ import annotations

import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from pipelines.stages.curate import curate_shard, plan_tasks
from pipelines.stages.features import features_shard
from womd_curation.synthetic import SyntheticConfig, generate_shards

from _cli import parser

DEFAULT_CURATE = {"min_displacement_m": 1.0, "max_consecutive_invalid": 4, "ego": "sdc",
                  "require_valid_at_current": True}


def record_stats(shards_root: Path) -> str:
    """min / median / max of tracks, map features and map points per scenario, and the number
    of records the reference decoder read."""
    import numpy as np

    from womd_curation.decode import DecodeTally, decode_scenario
    from womd_curation.tfrecord import read_records

    _, tasks = plan_tasks(str(shards_root), None)
    tally = DecodeTally()
    stats = []
    for task in tasks:
        for r in read_records(task.path):
            s = decode_scenario(r.data, tally=tally)
            stats.append((s.num_tracks, s.num_map_features, len(s.map_features.points),
                          len(r.data) / 1e6))
    a = np.array(stats)
    lines = [f"{len(a)} records; per scenario: min / median / max"]
    for k, name in enumerate(("tracks", "map features", "map points", "MB")):
        lo, mid, hi = np.min(a[:, k]), np.median(a[:, k]), np.max(a[:, k])
        fmt = ".2f" if name == "MB" else ".0f"
        lines.append(f"  {name:<13} {lo:>8{fmt}} {mid:>8{fmt}} {hi:>8{fmt}}")
    lines.append(f"  records on the reference decoder: {tally.reference}")
    return "\n".join(lines)


def per_core(shards_root: Path, repeats: int, ego: str = "sdc") -> dict:
    from pipelines.config import load_config

    features_cfg = load_config()["features"]
    _, tasks = plan_tasks(str(shards_root), None)
    rates = {"curate": [], "features": []}
    for _ in range(repeats):
        t = time.perf_counter()
        tables = [curate_shard(task, DEFAULT_CURATE | {"ego": ego}, "fail") for task in tasks]
        n = sum(tb.num_rows for tb in tables)
        rates["curate"].append(n / (time.perf_counter() - t))
    from pipelines.stages.features import FeatureTask

    ftasks = []
    for task, table in zip(tasks, tables):
        kept = table.filter(table.column("kept"))
        ftasks.append(FeatureTask(task.split, task.shard, task.path,
                                  tuple(kept.column("record_index").to_pylist()),
                                  tuple(kept.column("ego_track_index").to_pylist())))
    kept_total = sum(len(t.records) for t in ftasks)
    for _ in range(repeats):
        t = time.perf_counter()
        for task in ftasks:
            features_shard(task, features_cfg)
        rates["features"].append(kept_total / (time.perf_counter() - t))
    return {"records": n, "kept": kept_total,
            "curate_per_core": statistics.median(rates["curate"]),
            "features_per_core": statistics.median(rates["features"])}


def _pipelines(*args: str) -> float:
    t = time.perf_counter()
    subprocess.run([sys.executable, "-m", "pipelines.cli", *args, "--no-progress"], check=True,
                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return time.perf_counter() - t


def scaling(shards_root: Path, work: Path, repeats: int) -> dict:
    """Median wall time of each stage on an already running LocalCluster of 1 and 2 workers
    (`--scheduler`), so that the cluster's start-up (~2-3 s, paid once per run) is left out."""
    from distributed import LocalCluster

    out = {}
    for workers in (1, 2):
        with LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                          dashboard_address=":0") as cluster:
            address = cluster.scheduler_address
            for stage in ("curate", "features"):
                times = []
                for r in range(repeats):
                    art = work / f"art-{workers}-{r}"
                    if stage == "features":
                        _pipelines("run", "curate", "--input", str(shards_root), "--artifacts",
                                   str(art), "--scheduler", address)
                    times.append(_pipelines("run", stage, "--input", str(shards_root),
                                            "--artifacts", str(art), "--scheduler", address))
                out[stage, workers] = statistics.median(times)
    manifest = next((work / "art-2-0" / "features").glob("*/manifest.json"))
    out["features_counts"] = json.loads(manifest.read_text())["counts"]
    return out


_RSS = """
import resource, sys
from pipelines.cli import main
if __name__ == "__main__":  # Dask's worker processes re-import this module
    rc = main(sys.argv[1:])
    print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)
    sys.exit(rc)
"""


def driver_rss_mb(shards_root: Path, art: Path) -> float:
    _pipelines("run", "curate", "--input", str(shards_root), "--artifacts", str(art),
               "--workers", "2")
    script = art.parent / "rss_driver.py"
    script.write_text(_RSS)
    proc = subprocess.run([sys.executable, str(script), "run", "features", "--artifacts",
                           str(art), "--workers", "2", "--no-progress"], check=True,
                          capture_output=True, text=True)
    return int(proc.stdout.split()[-1]) / 1024


def main() -> None:
    ap = parser(__doc__)
    ap.add_argument("--scenarios-per-shard", type=int, default=100,
                    help="WOMD-sized synthetic scenarios per shard")
    ap.add_argument("--shards", type=int, default=8, help="synthetic shards")
    ap.add_argument("--repeats", type=int, default=3, help="runs per number (median)")
    ap.add_argument("--input", type=Path, help="a folder of real shards (per-core rows only)")
    ap.add_argument("--ego", default="sdc", choices=("sdc", "tracks_to_predict"),
                    help="curate.ego of the per-core rows")
    ap.add_argument("--per-core-only", action="store_true",
                    help="skip the cluster scaling and memory rows")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        if args.input:
            shards = args.input
            print(f"shards of {args.input}")
        else:
            n = args.scenarios_per_shard * args.shards
            shards = work / "shards" / "training"
            t = time.perf_counter()
            paths = generate_shards(shards, SyntheticConfig(
                num_scenarios=n, num_shards=args.shards, seed=0, size="real"))
            gen = time.perf_counter() - t
            mb = sum(p.stat().st_size for p in paths) / 1e6
            print(f"{n} WOMD-sized synthetic scenarios in {args.shards} shards, {mb:.0f} MB "
                  f"(generated in {gen:.0f} s)")
        print(record_stats(shards) + "\n")
        core = per_core(shards, args.repeats, args.ego)
        if not core["kept"]:
            print("no scenario kept: nothing for features to measure (try --ego tracks_to_predict)")
            return
        print(f"{'per core (in-process shard tasks)':<44} {'scenarios/s':>12}")
        print(f"{'curate: read + CRC + decode + filters':<44} {core['curate_per_core']:>12.0f}")
        print(f"{'features: read + decode + extract (kept)':<44} {core['features_per_core']:>12.0f}")
        both = 1 / (1 / core["curate_per_core"] + 1 / core["features_per_core"])
        print(f"{'curate + features, per kept scenario':<44} {both:>12.0f}")
        if args.input or args.per_core_only:
            return
        sc = scaling(shards.parent, work, args.repeats)
        print(f"\n{'whole stage, running cluster':<30} {'1 worker s':>11} {'2 workers s':>12} "
              f"{'speed-up':>9}")
        for stage in ("curate", "features"):
            one, two = sc[stage, 1], sc[stage, 2]
            print(f"{stage:<30} {one:>11.2f} {two:>12.2f} {one / two:>8.2f}x")
        c = sc["features_counts"]
        print(f"\nfeatures store: {c['samples']} samples, {c['bytes_per_sample']:.0f} bytes/sample, "
              f"{100 * c['store_to_input_ratio']:.3f}% of the input shard bytes")
        small = work / "mem-small"
        generate_shards(small / "training", SyntheticConfig(
            num_scenarios=4 * args.scenarios_per_shard // 5, num_shards=2, seed=1, size="real"))
        large = work / "mem-large"
        generate_shards(large / "training", SyntheticConfig(
            num_scenarios=16 * args.scenarios_per_shard // 5, num_shards=8, seed=1, size="real"))
        rss_small = driver_rss_mb(small, work / "art-mem-small")
        rss_large = driver_rss_mb(large, work / "art-mem-large")
        print(f"features driver peak RSS: {rss_small:.0f} MB with 2 shards, {rss_large:.0f} MB "
              f"with 8 shards (same records per shard)")


if __name__ == "__main__":
    main()
