"""One closed-loop configuration on a split, scored as `pipelines run simulate` scores it: the
runs behind the safety stop's and the off-road stride's choices in the README.

    python benchmarks/closed_loop_study.py --artifacts demo_out/artifacts --set train.preset=demo
    python benchmarks/closed_loop_study.py --artifacts ART --planner diffusion --safety-stop
    python benchmarks/closed_loop_study.py --artifacts ART --safety-stop --horizon 2 --buffer 1
    python benchmarks/closed_loop_study.py --artifacts ART --planner log_replay --safety-stop
    python benchmarks/closed_loop_study.py --artifacts ART --collisions    # what it hits
    python benchmarks/closed_loop_study.py --artifacts ART --out guided.parquet  # per rollout

The store must hold what the simulate stage would use (the same lookup; `--set` overrides as
on the command line, e.g. `--set evaluate.guidance_offroad_stride=4`). Every sample of
`--split` is rolled out (non-reactive, R = 1 s) by `--planner`, with the stage's models,
sampling and guidance, through the safety stop with the given settings where
`--safety-stop` (also the expert, which the stage never stops: how often does it brake
logged driving?). Printed: the rollouts' collision, off-road, collision or off-road,
progress, uncomfortable, TTC and composite means, the replans the stop braked, the mean
speed in each second of the rollouts and of the log (the log where valid), and with
`--collisions` each collided rollout's first contact (the agent's speed, where it is, the
ego's speed, how far the agent's constant-velocity extrapolation from the replan was off).
"""

from __future__ import annotations

import statistics
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import polars as pl
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _cli import parser, simulate_setup, store_options  # noqa: E402

from features.config import FeatureConfig  # noqa: E402
from models.safety import collision_pairs  # noqa: E402
from pipelines.simulation import task as sim_task  # noqa: E402
from pipelines.simulation.runs import DIFFUSION, PLANNERS, SimRun  # noqa: E402
from sim import planners  # noqa: E402
from sim.metrics import ClosedLoopConfig, rollout_batch, rollout_metrics  # noqa: E402
from sim.rollout import SimConfig, simulate  # noqa: E402
from sim.world import logged_states  # noqa: E402

RATES = ("collision", "offroad", "collision_or_offroad", "progress", "uncomfortable",
         "ttc_violation", "score")


def contacts(out, start: dict, m: dict) -> list[dict]:
    """The first contact of each collided rollout: the agent's speed and position in the
    ego's frame, the ego's speed, the agent's constant-velocity error from the replan."""
    batch = rollout_batch(start, slice(None))
    xy, heading = torch.as_tensor(out.states[..., :2]), torch.as_tensor(out.states[..., 2])
    pairs = collision_pairs(xy[:, None], heading[:, None], batch,
                            torch.ones(xy.shape[:2], dtype=torch.bool)[:, None])[:, 0].numpy()
    rows = []
    for i in np.flatnonzero(m["collision"]):
        step = int(m["collision_step"][i])
        agent = int(np.flatnonzero(pairs[i, :, step])[0])
        path, valid = out.agents_xy[i, agent], out.agents_valid[i, agent]
        at = step // 10 * 10 - 1                       # the replan step's index (-1: start)
        if at > 0 and valid[at] and valid[at - 1]:
            p0, v = path[at], (path[at] - path[at - 1]) / 0.1
        else:
            p0, v, at = start["agents"][i, agent, :2], start["agents"][i, agent, 2:4], -1
        ego = out.states[i, step]
        rel = path[step] - ego[:2]
        speed = (np.linalg.norm(path[step] - path[step - 1]) / 0.1
                 if step > 0 and valid[step - 1] else np.nan)
        rows.append({"agent_speed": float(speed), "ego_speed": float(ego[3]),
                     "ahead_m": float(rel[0] * np.cos(ego[2]) + rel[1] * np.sin(ego[2])),
                     "cv_error_m": float(np.linalg.norm(p0 + v * 0.1 * (step - at)
                                                        - path[step]))})
    return rows


def main() -> int:
    p = parser(__doc__)
    store_options(p, "validation")
    p.add_argument("--planner", default="diffusion_guided", choices=PLANNERS,
                   help="the planner rolled out (the stage's models and settings)")
    p.add_argument("--safety-stop", action="store_true", help="through the safety stop")
    stop = planners.SafetyStop()
    p.add_argument("--horizon", type=float, default=stop.horizon_s, help="its horizon, s")
    p.add_argument("--buffer", type=float, default=stop.buffer_m, help="its buffer, m")
    p.add_argument("--lead-deg", type=float, default=stop.lead_deg,
                   help="its followed agents' largest heading difference, deg")
    p.add_argument("--standing", type=float, default=stop.standing_speed,
                   help="its standing agents' speed below which any heading counts, m/s")
    p.add_argument("--collisions", action="store_true", help="describe each first contact")
    p.add_argument("--out", type=Path, help="write the per-rollout rates here (Parquet: the "
                   "sample index, then one column per rate), to pair two runs by scene")
    args = p.parse_args()
    torch.set_num_threads(1)
    s = simulate_setup(args, f"simulate.planners=[\"{args.planner}\"]")
    features = FeatureConfig.from_mapping(s.features)
    run = SimRun(args.planner, s.config["select"][0] if args.planner in DIFFUSION else "-",
                 "log", 10)
    plan = sim_task._planner(run, s.models, features)
    settings = replace(stop, horizon_s=args.horizon, buffer_m=args.buffer,
                       lead_deg=args.lead_deg, standing_speed=args.standing)
    braked: list[bool] = []
    if args.safety_stop:
        inner = plan

        def plan(samples, replan):  # noqa: F811
            plans, stopped = planners.safety_stop(samples, inner(samples, replan), settings)
            braked.extend(stopped.tolist())
            return plans

    t0 = time.perf_counter()
    metrics: dict[str, list] = {k: [] for k in RATES}
    samples: list[np.ndarray] = []
    speeds: list[np.ndarray] = []                  # (B, 8): each second's mean speed
    log_speeds: list[np.ndarray] = []              # the same of the log, NaN where invalid
    hits: list[dict] = []
    for task in s.tasks:
        worlds = sim_task._worlds(task, features)
        start = sim_task._start_arrays(s.group, task.sample_index)
        ok = [i for i, w in enumerate(worlds) if isinstance(w, sim_task.World)
              and (args.planner != "log_replay" or start["future_valid"][i].all())]
        for b0 in range(0, len(ok), s.config["batch_scenes"]):
            rows = ok[b0:b0 + s.config["batch_scenes"]]
            batch = {k: v[rows] for k, v in start.items()}
            out = simulate([worlds[i] for i in rows], batch, plan,
                           SimConfig(goals_past_log=s.config["goals_past_log"]))
            m = rollout_metrics(out.states, np.ones(out.states.shape[:2], bool),
                                rollout_batch(batch, slice(None)), ClosedLoopConfig())
            m["collision_or_offroad"] = m["collision"] | m["offroad"]
            for k in RATES:
                metrics[k].append(np.asarray(m[k], np.float64))
            samples.append(np.asarray(task.sample_index)[rows])
            speeds.append(out.states[..., 3].reshape(len(rows), 8, 10).mean(-1))
            logged = [logged_states(worlds[i]) for i in rows]
            v = np.stack([np.where(seen, st[:, 3], np.nan) for st, seen in logged])
            log_speeds.append(v.reshape(len(rows), 8, 10))
            if args.collisions:
                hits += contacts(out, batch, m)
    means = {k: float(np.concatenate(v).mean()) for k, v in metrics.items()}
    n = sum(len(v) for v in metrics["score"])
    stop_text = (f", stop {settings.horizon_s:g} s / {settings.buffer_m:g} m / "
                 f"{settings.lead_deg:g} deg / {settings.standing_speed:g} m/s"
                 if args.safety_stop else "")
    print(f"# {args.planner} on {args.split}, {n} rollouts{stop_text}, "
          f"{time.perf_counter() - t0:.0f} s")
    print("| " + " | ".join(RATES) + " | stop braked |")
    print("|" + "---|" * (len(RATES) + 1))
    print("| " + " | ".join(f"{means[k]:.3f}" for k in RATES)
          + f" | {sum(braked)} of {len(braked)} replans |")
    with np.errstate(invalid="ignore"):
        log_mean = np.nanmean(np.nanmean(np.concatenate(log_speeds), axis=-1), axis=0)
    print("\nmean speed (m/s) in each second 1..8: rollouts "
          + " ".join(f"{v:.2f}" for v in np.concatenate(speeds).mean(0))
          + "; the log " + " ".join(f"{v:.2f}" for v in log_mean))
    if args.out:
        pl.DataFrame({"sample": np.concatenate(samples),
                      **{k: np.concatenate(v) for k, v in metrics.items()}}
                     ).write_parquet(args.out)
    if hits:
        standing = sum(h["agent_speed"] < 0.5 for h in hits)
        print(f"\n{len(hits)} collided rollouts: {sum(h['ahead_m'] > 0 for h in hits)} with the "
              f"agent ahead, {standing} with it standing (< 0.5 m/s); ego speed "
              f"{min(h['ego_speed'] for h in hits):.1f}-{max(h['ego_speed'] for h in hits):.1f}"
              f" m/s (median {statistics.median(h['ego_speed'] for h in hits):.1f}); the "
              f"agent's constant-velocity error at the contact: median "
              f"{statistics.median(h['cv_error_m'] for h in hits):.3f} m")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
