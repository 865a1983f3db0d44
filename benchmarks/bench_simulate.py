"""Closed-loop simulation speed: scene-rollouts/s per planner, and the share of the time spent
building planner inputs, planning, moving the ego and agents, and scoring.

    python benchmarks/bench_simulate.py --artifacts demo_out/artifacts --set train.preset=demo
    python benchmarks/bench_simulate.py --artifacts ART --samples 32 --repeats 3 --agents idm
    python benchmarks/bench_simulate.py --artifacts ART --safety-stop   # with the safety stop

The store must hold the data chain and the models `pipelines run simulate` would use (the
same lookup: `--set` overrides as on the command line). The first `--samples` samples of
`--split` (one shard's worth at most: the first shard's) are rolled out from step 10 to 90
by each planner in turn (one `sim.rollout.simulate` batch per planner, in this process, 1
torch thread unless `--threads`), `--repeats` times, interleaved. Printed per planner: the
median rollouts/s and the median shares of inputs (feature building at each replan),
planning, dynamics (tracker, bicycle, IDM) and metrics (sim.metrics).
"""

from __future__ import annotations

import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _cli import parser, simulate_setup, store_options  # noqa: E402
from _timing import load_average  # noqa: E402

from pipelines.simulation.runs import DIFFUSION, PLANNERS, SimRun  # noqa: E402
from pipelines.simulation.task import simulate_shard  # noqa: E402

PARTS = ("features", "planning", "dynamics", "metrics")


def main() -> int:
    p = parser(__doc__)
    store_options(p, "heldout")
    p.add_argument("--samples", type=int, default=32, help="scenes rolled out per planner")
    p.add_argument("--planners", default=",".join(PLANNERS), help="planners, comma-separated")
    p.add_argument("--agents", default="log", choices=("log", "idm"), help="other agents")
    p.add_argument("--replan-every", type=int, default=10, help="steps between replans")
    p.add_argument("--repeats", type=int, default=3, help="timed runs per planner")
    p.add_argument("--threads", type=int, default=1, help="torch threads")
    p.add_argument("--safety-stop", action="store_true",
                   help="the planners with the safety stop (sim.planners.with_safety_stop)")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    s = simulate_setup(args, f"simulate.max_samples={args.samples}")
    task = s.tasks[0]
    planners = [x for x in args.planners.split(",") if x]
    rule = s.config["select"][0]
    runs = [SimRun(x, rule if x in DIFFUSION else "-", args.agents, args.replan_every,
                   stop=args.safety_stop and x != "log_replay") for x in planners]
    timings: dict[str, list[tuple[float, dict[str, float]]]] = {r.planner: [] for r in runs}
    print(f"# {len(task.sample_index)} scenes of {task.shard}, agents {args.agents}, "
          f"R = {args.replan_every}, K = {s.models.k}, DDIM N = {s.models.num_steps}, "
          f"{args.threads} thread(s), {load_average()}")
    for _ in range(args.repeats):
        for r in runs:
            t0 = time.perf_counter()
            _, _, seconds = simulate_shard(task, s.group, s.features, s.models, s.config, [r])
            timings[r.planner].append((time.perf_counter() - t0, seconds))
    print("| planner | rollouts/s | ms/rollout | inputs % | planning % | dynamics % | "
          "metrics % |")
    print("|---|---|---|---|---|---|---|")
    n = len(task.sample_index)
    for r in runs:
        walls = [w for w, _ in timings[r.planner]]
        shares = [statistics.median(100 * sec[k] / w for w, sec in timings[r.planner])
                  for k in PARTS]
        wall = statistics.median(walls)
        print(f"| {r.label} | {n / wall:.2f} | {1e3 * wall / n:.1f} | "
              + " | ".join(f"{x:.1f}" for x in shares) + " |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
