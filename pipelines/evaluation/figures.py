"""The evaluate stage's figures from its scored runs: the goal fan-out, the sampler sweep,
minADE by maneuver, the guidance trade-off and the guided fan-out (drawn by models.figures).

Positions: rows of the scored arrays (the split's samples, or a selection's, in sample
order); the index frame's row i is position i.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl

from models.figures import plot_by_maneuver, plot_fanout, plot_guidance_tradeoff, plot_sweep
from pipelines.evaluation.runs import RunSpec
from pipelines.evaluation.tables import MIX_TITLES, guidance_mixes, guidance_rows

MANEUVER_ORDER = ("left", "right", "straight", "u_turn", "stationary")


def fanout_positions(index: pl.DataFrame, n: int) -> list[int]:
    """n positions for the fan-out figures: the first sample of each maneuver, then the
    first others."""
    firsts = index.with_row_index("pos").group_by("maneuver", maintain_order=True).first()
    present = set(firsts["maneuver"].to_list())
    picks = [int(firsts.filter(pl.col("maneuver") == m)["pos"][0]) for m in MANEUVER_ORDER
             if m in present]
    rest = [i for i in range(index.height) if i not in picks]
    return (picks + rest)[:n]


def _fanout(out: Path, panels: Mapping[str, RunSpec], arrays: Mapping[str, np.ndarray],
            index: pl.DataFrame, positions: Sequence[int], kept: Mapping[str, dict],
            agents: bool = False) -> Path:
    scenes = [{name: a[p] for name, a in arrays.items()} for p in positions]
    samples = {(i, name): kept[r.key][p] for name, r in panels.items()
               for i, p in enumerate(positions)}
    rows = index.rows(named=True)  # by position, not by sample_index (a selection skips some)
    titles = [f"{rows[p]['sample_id']} ({rows[p]['maneuver']})" for p in positions]
    return plot_fanout(scenes, list(panels), samples, titles, out, agents=agents)


def write_figures(out: Path, plan: Mapping[str, list[RunSpec]], summary: Mapping[str, dict],
                  results: pl.DataFrame, arrays: Mapping[str, np.ndarray], index: pl.DataFrame,
                  positions: Sequence[int], kept: Mapping[str, dict], config: Mapping[str, Any]
                  ) -> list[str]:
    """Every figure the plan's experiments have, into `out`; their file names.

    summary: {"key|K": row}; kept: {run key: {position: (K, 80, 2)}}."""
    k = config["k"]
    written = []
    if "sweep" in plan:
        rows = [summary[f"{r.key}|{k}"] for r in plan["sweep"]]
        written.append(plot_sweep([r["num_steps"] for r in rows], [r["min_ade"] for r in rows],
                                  [r["min_fde"] for r in rows],
                                  [r["ms_per_scene"] for r in rows], out / "sampler_sweep.png"))
    if "ablation" in plan and positions:
        runs = plan["ablation"]
        panels = {"none (goal dropout)": runs[0], "endpoint": runs[2], "route": runs[3]}
        written.append(_fanout(out / "fanout.png", panels, arrays, index, positions, kept))
    if "guidance" in plan:
        written += guidance_figures(out, plan["guidance"], summary, arrays, index, positions,
                                    kept, config)
    if "main" in plan:
        written.append(_by_maneuver(out, plan["main"], results.filter(pl.col("k") == k)))
    return [p.name for p in written]


def _by_maneuver(out: Path, runs: list[RunSpec], results: pl.DataFrame) -> Path:
    table: dict[str, dict[str, float]] = {}
    for r in runs:
        if r.method == "ground_truth":
            continue
        sel = results.filter((pl.col("method") == r.method) & (pl.col("goal") == r.goal)
                             & (pl.col("num_steps") == r.num_steps)
                             & (pl.col("guidance") == r.guidance))  # not the guided runs
        agg = sel.group_by("maneuver").agg(pl.col("min_ade").fill_nan(None).mean())
        table[r.method] = dict(zip(agg["maneuver"].to_list(), agg["min_ade"].to_list()))
    return plot_by_maneuver(table, out / "error_by_maneuver.png")


def guidance_figures(out: Path, runs: list[RunSpec], summary: Mapping[str, dict],
                     arrays: Mapping[str, np.ndarray], index: pl.DataFrame,
                     positions: Sequence[int], kept: Mapping[str, dict],
                     config: Mapping[str, Any]) -> list[Path]:
    """guidance_tradeoff.png (every mix) and fanout_guidance.png (unguided, and each mix at
    the chosen weight)."""
    keys, k, chosen = [r.key for r in runs], config["k"], config["guidance_chosen"]
    mixes = guidance_mixes(keys, summary, k)
    curves = {MIX_TITLES.get(m, m): guidance_rows(keys, summary, k, m) for m in mixes}
    written = [plot_guidance_tradeoff(curves or guidance_rows(keys, summary, k), chosen,
                                      out / "guidance_tradeoff.png")]
    guided = [r for r in runs if r.guidance == chosen and chosen]
    if positions and guided:
        panels = {"route, unguided": runs[0]}
        panels |= {f"route, w = {r.guidance:g}, {r.costs.replace('_', ' ')} costs": r
                   for r in guided}
        written.append(_fanout(out / "fanout_guidance.png", panels, arrays, index, positions,
                               kept, agents=True))
    return written
