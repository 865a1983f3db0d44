"""End to end through the command line, on real-size records: what a user of `pipelines` gets.

    .venv/bin/python benchmarks/bench_cli.py [--records real|synthetic] [--per-shard 150]
        [--shards 4] [--repeats 3] [--tree PATH] [--skip-scaling | --only-scaling]

Every number is the wall time (and the CPU time of its processes, which a busy machine
perturbs less) of `python -m pipelines.cli ...` subprocesses on a fresh artifact
store (so input digests are computed, as on a first run), median of `--repeats`:

- `pipelines --help`;
- `run curate` on one shard (the fixed cost of a command: start-up, imports, digests, the
  report, the interpreter's exit) and `run features` after it (`--only-fixed`: only these
  and `--help`);
- marginal rates, `--workers 1`: (records or kept samples of `--shards` shards minus those of
  one shard) / (the difference of their wall times), so that fixed costs cancel; "curate +
  features" is kept samples per second of both commands together;
- `run data` (curate .. latents) with `--workers 1` and `--workers 2` on `--shards` shards
  of synthetic real-size records (whatever `--records`: PCA cannot fit copies of one scene),
  and with `--scheduler` on a LocalCluster of `--cluster` processes started beforehand (its
  start not timed; more processes than cores only simulate a larger machine's driver), the
  speed-ups, and the driver's serial share of each: the part of its wall time
  outside the shard tasks (timed in the command's process by wrapping
  `pipelines.execution.run_tasks`, see `_SHARE`), with the timeline of its phases (hashing
  the inputs, the cluster's start until it is ready, each stage and its shard tasks, as
  medians of the runs' start and end); and how many cores the `--workers 1` run
  already keeps busy (its CPU time over its wall time: threads hash the inputs and compress
  the store beside the tasks), which bounds the speed-up any number of workers can give on
  this machine's cores.

`--records real` (default where ../shared/womd_samples exists) replicates the one real WOMD
scenario there into shards (ego = tracks_to_predict: its SDC does not move, so with ego = sdc
nothing would be kept; 2 of its 3 candidates are kept); `synthetic` writes `pipelines synth
--size real` shards (ego = sdc). `--tree PATH` runs the CLI of another checkout (e.g. a base
worktree, `git worktree add /tmp/base main`) with this interpreter, for an A/B on one machine.
On a shared machine the numbers are noisy: compare medians, and rerun.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from _cli import parser

REPO = Path(__file__).resolve().parents[1]
REAL_SAMPLE = REPO.parent / "shared" / "womd_samples" / "motion_data_one_scenario.tfrecord"

# Runs the CLI in-process with its phases timed: prints "phase NAME START END" (seconds from
# the script's start) for the input hashing, the cluster's start (until it is ready), each
# stage and its shard tasks.
_SHARE = """
import contextlib, sys, time
T0 = time.perf_counter()
import pipelines.artifacts.digests as digests
import pipelines.execution as ex
import pipelines.stages.base as base
from pipelines.cli import main
try:
    from pipelines.command import entry  # the command's own exit
except ImportError:  # a tree before it
    entry = None

def phase(name, start):
    print(f"phase {name} {start - T0:.4f} {time.perf_counter() - T0:.4f}", file=sys.stderr)

def timed(label, inner):
    def wrapped(*a, **kw):
        t = time.perf_counter()
        try:
            return inner(*a, **kw)
        finally:
            phase(label(*a), t)
    return wrapped

ex.run_tasks = timed(lambda stage, *a: f"tasks:{stage}", ex.run_tasks)
digests._hash_all = timed(lambda *a: "hash", digests._hash_all)
new_client = ex._new_client
@contextlib.contextmanager
def client(execution):
    t = time.perf_counter()
    with new_client(execution) as c:
        phase("cluster", t)
        yield c
ex._new_client = client
build = timed(lambda ctx, stage, *a: f"stage:{stage}", base.build_artifact)
for name in ("curate", "features", "stats", "pca", "latents"):
    module = __import__(f"pipelines.stages.{name}", fromlist=["build_artifact"])
    module.build_artifact = build
    if hasattr(module, "run_tasks"):
        module.run_tasks = ex.run_tasks
if __name__ == "__main__":
    code = entry() if entry else main(sys.argv[1:])  # as `pipelines` runs it (sys.argv[1:])
    phase("end", time.perf_counter())
    sys.exit(code)
"""


def make_shards(root: Path, records: str, per_shard: int, shards: int) -> list[str]:
    """`shards` shards of `per_shard` records under root/training; the curate overrides."""
    from womd_curation.synthetic import SyntheticConfig, generate_shards
    from womd_curation.tfrecord import read_records, write_records

    out = root / "training"
    out.mkdir(parents=True, exist_ok=True)
    if records == "real":
        data = next(read_records(REAL_SAMPLE)).data
        for i in range(shards):
            write_records(out / f"real.tfrecord-{i:05d}-of-{shards:05d}", [data] * per_shard)
        return ["--set", "curate.ego=tracks_to_predict"]
    generate_shards(out, SyntheticConfig(num_scenarios=per_shard * shards, num_shards=shards,
                                         seed=1, size="real"))
    return []


def _cpu_children() -> float:
    ru = resource.getrusage(resource.RUSAGE_CHILDREN)
    return ru.ru_utime + ru.ru_stime


def cli(tree: Path, *args: str, script: str | None = None) -> tuple[float, float, str]:
    """Wall time, CPU time (its processes together) and output of one `pipelines` command
    run from `tree`."""
    env = dict(os.environ, PYTHONPATH=str(tree))
    cmd = [sys.executable, *(["-c", script, *args] if script else ["-m", "pipelines", *args])]
    c, t = _cpu_children(), time.perf_counter()
    proc = subprocess.run(cmd, cwd=tree, env=env, capture_output=True, text=True)
    wall, cpu = time.perf_counter() - t, _cpu_children() - c
    if proc.returncode not in (0,) and "--help" not in args:
        raise SystemExit(f"{' '.join(args)} failed ({proc.returncode}):\n{proc.stderr[-2000:]}")
    return wall, cpu, proc.stdout + proc.stderr


def _count(out: str, stage: str, key: str) -> int:
    m = re.search(rf"^{stage}@\w+: .*?(\{{.*\}})$", out, re.M)
    return int(json.loads(m.group(1))[key])


def curate_features(tree: Path, shards: Path, art: Path, overrides: list[str]) -> dict:
    """Wall and CPU seconds of `run curate` and `run features`, `--workers 1`, fresh store;
    counts."""
    common = ["--artifacts", str(art), "--workers", "1", "--no-progress", *overrides]
    tc, cc, out_c = cli(tree, "run", "curate", "--input", str(shards), *common)
    tf, cf, out_f = cli(tree, "run", "features", *common)
    return {"curate": tc, "features": tf, "curate cpu": cc, "features cpu": cf,
            "records": _count(out_c, "curate", "records"),
            "kept": _count(out_f, "features", "samples")}


def run_data(tree: Path, shards: Path, art: Path, overrides: list[str], workers: int,
             scheduler: str | None = None) -> tuple[float, float, float, dict]:
    """Wall of `run data` (fresh store), the time of its shard-task phases, the CPU time of
    the command's processes (all of it with `--workers 1`; without the workers of a cluster,
    which are not its children), and its phases {name: (start, end)} (see `_SHARE`)."""
    where = ["--scheduler", scheduler] if scheduler else ["--workers", str(workers)]
    wall, cpu, out = cli(tree, "run", "data", "--input", str(shards), "--artifacts", str(art),
                         *where, "--no-progress", *overrides, script=_SHARE)
    phases = {m[0]: (float(m[1]), float(m[2]))
              for m in re.findall(r"^phase (\S+) ([\d.]+) ([\d.]+)$", out, re.M)}
    tasks = sum(e - b for name, (b, e) in phases.items() if name.startswith("tasks:"))
    return wall, tasks, cpu, phases


def _timeline(runs: list[dict]) -> str:
    """The phases of some runs, medians of their starts and ends, in order of start."""
    names = sorted({n for r in runs for n in r}, key=lambda n: statistics.median(
        r[n][0] for r in runs if n in r))
    parts = []
    for n in names:
        b = statistics.median(r[n][0] for r in runs if n in r)
        e = statistics.median(r[n][1] for r in runs if n in r)
        parts.append(f"{n} {e:.2f}" if n == "end" else f"{n} {b:.2f}-{e:.2f}")
    return ", ".join(parts)


_CLUSTER = """
import sys
from distributed import LocalCluster
with LocalCluster(n_workers=int(sys.argv[1]), threads_per_worker=1, processes=True,
                  dashboard_address=":0") as cluster:
    print(cluster.scheduler_address, flush=True)
    sys.stdin.read()  # until the benchmark closes it
"""


@contextlib.contextmanager
def scheduler_of(tree: Path, workers: int):
    """The address of a LocalCluster of `workers` processes running `tree`'s code (its own
    process; stopped on leaving)."""
    env = dict(os.environ, PYTHONPATH=str(tree))
    proc = subprocess.Popen([sys.executable, "-c", _CLUSTER, str(workers)], cwd=tree, env=env,
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
                            stderr=subprocess.DEVNULL)
    try:
        yield proc.stdout.readline().strip()
    finally:
        proc.stdin.close()
        proc.wait(timeout=60)


def _report_tree(name: str, one: list[dict], many: list[dict], helps: list[float]) -> None:
    med = statistics.median
    print(f"\n[{name}]  wall s (CPU s)")
    print(f"{'pipelines --help':<40} {med(helps):7.2f}          (target <= 1 s)")
    for stage, target in (("curate", "   (target <= 2.5 s wall)"), ("features", "")):
        print(f"{f'run {stage}, 1 shard, --workers 1':<40} {med(x[stage] for x in one):7.2f} "
              f"({med(x[stage + ' cpu'] for x in one):6.2f}){target}")
    if not many:
        return
    d_rec = many[0]["records"] - one[0]["records"]
    d_kept = many[0]["kept"] - one[0]["kept"]
    print(f"marginal, --workers 1 ({one[0]['records']} -> {many[0]['records']} records, "
          f"{one[0]['kept']} -> {many[0]['kept']} kept): per wall s, per CPU s")
    for label, n, stages in (("curate records/s", d_rec, ("curate",)),
                             ("features kept/s", d_kept, ("features",)),
                             ("curate + features kept/s", d_kept, ("curate", "features"))):
        cols = []
        for suffix in ("", " cpu"):
            values = [n / sum(b[st + suffix] - a[st + suffix] for st in stages)
                      for a, b in zip(one, many)]
            cols.append(f"{med(values):6.0f} ({', '.join(f'{v:.0f}' for v in values)})")
        print(f"  {label:<38} {cols[0]:<24} {cols[1]}")
    print("  target: curate + features >= 200 kept/s per worker (stretch 300)")


def main() -> None:
    ap = parser(__doc__)
    ap.add_argument("--records", choices=("real", "synthetic"),
                    default="real" if REAL_SAMPLE.is_file() else "synthetic",
                    help="records of the curate / features rows (real: the WOMD sample, "
                         "replicated)")
    ap.add_argument("--per-shard", type=int, default=150, help="records per shard")
    ap.add_argument("--shards", type=int, default=4,
                    help="shards of the marginal-rate and `run data` rows")
    ap.add_argument("--repeats", type=int, default=3, help="runs per number (median)")
    ap.add_argument("--no-warm", action="store_true",
                    help="leave out the untimed warm-up run (numbers then include cold caches)")
    ap.add_argument("--tree", type=Path, action="append", default=[],
                    help="a checkout whose CLI is run (default: this one); give two (e.g. a "
                         "base worktree and this one) to interleave their runs")
    ap.add_argument("--skip-scaling", action="store_true", help="leave out `run data` 1 -> 2")
    ap.add_argument("--only-scaling", action="store_true", help="only `run data` 1 -> 2")
    ap.add_argument("--only-fixed", action="store_true",
                    help="only a command's fixed cost: `--help` and the 1-shard `run curate` / "
                         "`run features` (cheap: give many --repeats)")
    ap.add_argument("--cluster", type=int, default=4,
                    help="also `run data --scheduler` on a LocalCluster of this many processes "
                         "started beforehand (0: not)")
    args = ap.parse_args()
    trees = [t.resolve() for t in args.tree] or [REPO]
    med = statistics.median
    with tempfile.TemporaryDirectory(prefix="bench_cli_") as tmp:
        work = Path(tmp)
        small, large = work / "one", work / "many"
        overrides = make_shards(small, args.records, args.per_shard, 1)
        if not args.only_fixed:
            make_shards(large, args.records, args.per_shard, args.shards)
        mb = sum(p.stat().st_size for p in ((small if args.only_fixed else large)
                                            / "training").iterdir()) / 1e6
        sizes = "1 shard" if args.only_fixed else f"1 and {args.shards} shards"
        print(f"CLI of {', '.join(map(str, trees))}; {args.records} records, {args.per_shard} "
              f"per shard, {sizes} ({mb:.0f} MB); {os.cpu_count()} cores, "
              f"load average {os.getloadavg()[0]:.1f} at start; medians of {args.repeats}, "
              f"the trees' runs interleaved")
        for i, tree in enumerate([] if args.no_warm else trees):  # warm: the OS file cache,
            cli(tree, "--help")                                      # numba's on-disk cache
            curate_features(tree, small, work / f"warm{i}", overrides)
        helps = {t: [] for t in trees}
        one = {t: [] for t in trees}
        many = {t: [] for t in trees}
        for r in range(0 if args.only_scaling else args.repeats):
            for i, tree in enumerate(trees):
                helps[tree].append(cli(tree, "--help")[0])
                one[tree].append(curate_features(tree, small, work / f"a1-{i}-{r}", overrides))
                if not args.only_fixed:
                    many[tree].append(curate_features(tree, large, work / f"aN-{i}-{r}",
                                                      overrides))
        for tree in trees if not args.only_scaling else ():
            _report_tree(str(tree), one[tree], many[tree], helps[tree])
        if args.skip_scaling or args.only_fixed:
            return
        # Synthetic scenes: PCA cannot fit copies of one scenario (rank 1).
        synth = work / "synth"
        make_shards(synth, "synthetic", args.per_shard, args.shards)
        # (label, --workers N, or the processes of a cluster started beforehand for
        # --scheduler)
        setups = [(f"--workers {w}", w, False) for w in (1, 2)]
        if args.cluster:
            setups.append((f"--scheduler (a LocalCluster of {args.cluster} processes started "
                           f"beforehand)", args.cluster, True))
        walls = {(t, label): [] for t in trees for label, _, _ in setups}
        for r in range(args.repeats):
            for i, tree in enumerate(trees):
                for j, (label, w, external) in enumerate(setups):
                    art = work / f"d{i}-{j}-{r}"
                    if external:
                        with scheduler_of(tree, w) as address:
                            walls[tree, label].append(run_data(tree, synth, art, [], w, address))
                    else:
                        walls[tree, label].append(run_data(tree, synth, art, [], w))
        print(f"\nrun data, {args.shards} shards of {args.per_shard} synthetic real-size "
              f"records (ego = sdc); target >= 1.8x at 2 workers. Serial share: the part of "
              f"the wall time outside the shard tasks")
        for tree in trees:
            w1 = med(x for x, _, _, _ in walls[tree, setups[0][0]])
            for label, _, _ in setups:
                runs = walls[tree, label]
                wall = med(x for x, _, _, _ in runs)
                serial = med((x - t) / x for x, t, _, _ in runs)
                print(f"  [{tree}] {label}: {wall:.2f} s, speed-up {w1 / wall:.2f}x, serial "
                      f"share {serial:.0%} (runs {', '.join(f'{x[0]:.2f}' for x in runs)})")
                print(f"      phases, s from the command's start (medians): "
                      f"{_timeline([x[3] for x in runs])}")
            # In process, the whole run is this one process: its CPU time says how many cores
            # it already keeps busy (threads hashing inputs and compressing the store), which
            # bounds what more workers can add.
            busy = med(c / x for x, _, c, _ in walls[tree, setups[0][0]])
            print(f"  [{tree}] --workers 1 keeps {busy:.2f} cores busy (CPU s / wall s): "
                  f"for the same CPU work, {os.cpu_count()} cores can make it at most "
                  f"{(os.cpu_count() or 1) / busy:.2f}x faster")
        print(f"load average at end {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
