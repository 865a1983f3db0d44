"""The closed-loop tables: per run, the means of the per-rollout metrics over the rollouts
that ran (status "ok"); the rollouts that did not run are counted, with their reasons, in
``failed``."""

from __future__ import annotations

import re
from typing import Any

import polars as pl

from pipelines.evaluation.tables import fmt
from pipelines.simulation.runs import SimRun

RATES = ("collision", "at_fault_collision", "offroad", "collision_or_offroad",
         "uncomfortable", "ttc_violation", "wrong_way", "off_route", "kinematic_infeasible",
         "making_progress")
MEANS = ("progress", "ade", "fde", "score", "open_loop_ade", "offroad_unknown")
COLUMNS = (("collision", "collision"), ("at_fault_collision", "at fault"),
           ("offroad", "off-road"), ("collision_or_offroad", "collision or off-road"),
           ("progress", "progress"), ("ade", "log ADE (m)"), ("uncomfortable", "uncomfortable"),
           ("ttc_violation", "TTC < 0.95 s"), ("score", "composite"),
           ("open_loop_ade", "open-loop ADE, first plan (m)"))


def summarise(metrics: pl.DataFrame, plan: dict[str, list[SimRun]]) -> dict[str, dict[str, Any]]:
    """{run key: {metric: mean over the run's simulated rollouts, n, failed, reasons}}."""
    runs = {r.key: r for rs in plan.values() for r in rs}
    out: dict[str, dict[str, Any]] = {}
    for key, r in runs.items():
        rows = metrics.filter(pl.col("run") == key)
        ok = rows.filter(pl.col("status") == "ok")
        if "collision" in ok.columns:
            ok = ok.with_columns((pl.col("collision") | pl.col("offroad"))
                                 .alias("collision_or_offroad"))
        row: dict[str, Any] = {"planner": r.planner, "select": r.select, "agents": r.agents,
                               "replan_every": r.replan_every, "label": r.label,
                               "n": ok.height, "failed": rows.height - ok.height,
                               "reasons": dict(rows.filter(pl.col("status") != "ok")
                                               .group_by("status").len().iter_rows())}
        for name in RATES + MEANS:
            if name in ok.columns and ok.height:
                v = ok[name].cast(pl.Float64).drop_nans().drop_nulls()
                row[name] = float(v.mean()) if len(v) else None
            else:
                row[name] = None
        out[key] = row
    return out


def _table(keys: list[str], summary: dict[str, dict], first: str) -> list[str]:
    head = [first, "n", *(h for _, h in COLUMNS)]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for key in keys:
        s = summary[key]
        name = s["label"] if first == "planner" else f"{s['label']}, R = {s['replan_every']}"
        failed = f" ({s['failed']} not run)" if s["failed"] else ""
        lines.append("| " + " | ".join([name, f"{s['n']}{failed}",
                                        *(fmt(s[c]) for c, _ in COLUMNS)]) + " |")
    return lines


def settings_line(config: dict[str, Any]) -> str:
    """One line of what the runs ran with (the stage's fingerprinted section)."""
    g = config["guidance"]["schedule"]
    stop = config["simulator"]["safety_stop"]
    return (f"Split {config['split']}; diffusion K = {config['k']}, DDIM N = "
            f"{config['num_steps']}, initial noise x {config['sampling']['init_noise_scale']:g}"
            f"; guided: w = {config['guidance_weight']:g}, {config['guidance_costs']} costs, the "
            f"last {g['active_fraction']:g} of the steps; goal points past the log: "
            f"{config['goals_past_log']}; safety stop: {stop['horizon_s']:g} s, "
            f"{stop['buffer_m']:g} m, {stop['lead_deg']:g} deg, {stop['standing_speed']:g} m/s.")


def sim_tables(summary: dict[str, dict], plan: dict[str, list[SimRun]],
               config: dict[str, Any]) -> str:
    """Markdown: the settings of the stage's `config`, one table per agents mode (every
    planner), then the replan-period sweep."""
    out: list[str] = [settings_line(config), ""]
    modes = dict.fromkeys(r.agents for r in plan["main"])
    names = {"log": "non-reactive agents (log replay)", "idm": "reactive agents (IDM)"}
    for mode in modes:
        keys = [r.key for r in plan["main"] if r.agents == mode]
        r0 = next(r for r in plan["main"] if r.agents == mode)
        out += [f"### Closed loop, {names.get(mode, mode)}, replanning every "
                f"{r0.replan_every / 10:g} s", "", *_table(keys, summary, "planner"), ""]
    if plan.get("replan"):
        mode = names.get(plan["replan"][0].agents, plan["replan"][0].agents)
        out += [f"### Replan period, {mode}", "",
                *_table([r.key for r in plan["replan"]], summary, "planner, period (steps)"),
                ""]
    reasons: dict[str, int] = {}
    for s in summary.values():
        for why, n in s["reasons"].items():
            kind = re.sub(r"\d+", "N", why)        # one line per kind of reason
            reasons[kind] = reasons.get(kind, 0) + n
    if reasons:
        out += ["Rollouts not run (every reason is in metrics.parquet's `status`): "
                + "; ".join(f"{n} x {why}" for why, n in reasons.items())]
    return "\n".join(out).rstrip()


def open_loop_min_ade(evaluate_summary: dict[str, Any], k: int, guidance_weight: float,
                      guidance_costs: str = "no_oracle") -> dict[str, float | None]:
    """{simulate planner: evaluate's minADE at K = k} of the same planner open loop (the
    ground truth for the expert; the guided run of `guidance_costs` at `guidance_weight`)."""
    out: dict[str, float | None] = {}
    for row in evaluate_summary["runs"].values():
        if row["k"] != k or row["goal"] not in ("-", "none", "route"):
            continue
        guided, costs = row.get("guidance") or 0.0, row.get("guidance_costs")
        name = {"ground_truth": "log_replay", "constant_velocity": "constant_velocity",
                "bc_mlp": "bc_mlp"}.get(row["method"])
        if row["method"] == "diffusion" and row["sampler"] == "ddim":
            if not guided and row["num_steps"] == 100 and row["goal"] == "route":
                name = "diffusion"
            elif guided == guidance_weight and costs == guidance_costs:
                name = "diffusion_guided"
        if name is not None and name not in out:
            out[name] = row["min_ade"]
    return out


def closed_vs_open(summary: dict[str, dict], plan: dict[str, list[SimRun]],
                   open_loop: dict[str, float | None], k: int) -> str:
    """Markdown: the non-reactive main runs closed loop beside each planner's open-loop
    minADE (evaluate, K = k)."""
    keys = [r.key for r in plan["main"] if r.agents == plan["main"][0].agents]
    lines = [f"| planner | collision or off-road | progress | log ADE (m) | composite | "
             f"open-loop minADE, K = {k} (m) |", "|---|---|---|---|---|---|"]
    for key in keys:
        s = summary[key]
        lines.append(f"| {s['label']} | {fmt(s['collision_or_offroad'])} | "
                     f"{fmt(s['progress'])} | {fmt(s['ade'])} | {fmt(s['score'])} | "
                     f"{fmt(open_loop.get(s['planner']))} |")
    return "\n".join(lines)
