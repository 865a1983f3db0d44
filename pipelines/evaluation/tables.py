"""Markdown tables and summary lines of an evaluate artifact's ``summary.json``.

``experiments``: {experiment: [run key]}; ``runs``: {"key|K": row}, a row holding the run's
identity (method, goal, sampler, num_steps, k, guidance, guidance_costs) and the mean of
every metric (None where no sample has it). Rows of older artifacts lack newer columns:
those cells read "-".
"""

from __future__ import annotations

import math
from typing import Any

import polars as pl

from pipelines.evaluation.runs import UNGUIDED

MIX_TITLES = {"all": "all costs (the route cost reads the oracle goal)",
              "no_oracle": "no oracle input (collision, off-road, comfort)"}
"""How each guidance mix (pipelines.evaluation.runs.GUIDANCE_MIXES) is labelled."""
HEADLINE_MIX = "no_oracle"
"""The mix the safety headline is taken from (the other costs read the logged future)."""


def fmt(v: Any, digits: int = 3) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "-"
    return f"{v:.{digits}f}" if isinstance(v, float) else str(v)


def _cells(row: dict[str, Any], cols) -> list[str]:
    return [fmt(row.get(c), 1 if c == "ms_per_scene" else 3) for c in cols]


def _header(heads) -> list[str]:
    return ["| " + " | ".join(heads) + " |", "|" + "---|" * len(heads)]


def experiment_tables(experiments: dict[str, list[str]], runs: dict[str, dict],
                      ks: list[int]) -> str:
    """One table per experiment, every run at each K (the guidance experiment has its own:
    :func:`guidance_tables`)."""
    cols = ("method", "goal", "sampler", "num_steps", "k", "min_ade", "min_fde", "miss",
            "min_fde_3s", "min_fde_5s", "min_fde_8s", "miss_8s", "mean_ade", "spread",
            "ms_per_scene")
    heads = ("method", "goal", "sampler", "N", "K", "minADE", "minFDE", "MR@2m",
             "minFDE@3s", "@5s", "@8s", "WOMD MR@8s", "mean ADE", "spread", "ms/scene")
    parts = []
    for name, keys in experiments.items():
        if name == "guidance":
            continue
        lines = [f"## {name}", "", *_header(heads)]
        lines += ["| " + " | ".join(_cells(runs[f"{key}|{k}"], cols)) + " |"
                  for k in ks for key in keys]
        parts.append("\n".join(lines))
    return "\n\n".join(parts)


SAFETY_COLUMNS = (("collision_rate", "collision"), ("collision_best", "best plan collides"),
                  ("offroad_rate", "off-road"), ("offroad_best", "best plan off-road"),
                  ("offroad_lane_rate", "off-road by lanes"),
                  ("collision_or_offroad_rate", "collision or off-road"),
                  ("collision_or_offroad_best", "best plan collides or off-road"),
                  ("uncomfortable_rate", "uncomfortable"),
                  ("uncomfortable_best", "best plan uncomfortable"),
                  ("offroad_unknown", "steps off the map"), ("max_lon_accel", "max accel"),
                  ("max_decel", "max decel"), ("max_lat_accel", "max lat accel"),
                  ("max_lon_jerk", "max lon jerk"), ("max_jerk", "max jerk"))


def _near_path(runs: dict[str, dict]) -> str | None:
    near = next((r for r in runs.values() if r.get("agent_near_path") is not None), None)
    return None if near is None else (f"{round(near['agent_near_path'] * near['n'])} of "
                                      f"{near['n']}")


def safety_tables(experiments: dict[str, list[str]], runs: dict[str, dict],
                  ks: list[int]) -> str:
    """The safety means (models.safety) of every run but the guidance experiment's, per K."""
    seen: set[str] = set()
    heads = ("method", "goal", "sampler", "N", "K") + tuple(h for _, h in SAFETY_COLUMNS)
    lines = ["## safety (share of the K plans; comfort peaks in m/s^2, m/s^3, mean over "
             "plans)", "", *_header(heads)]
    for k in ks:
        for name, keys in experiments.items():
            for key in keys if name != "guidance" else ():
                if f"{key}|{k}" in seen:
                    continue
                seen.add(f"{key}|{k}")
                row = runs[f"{key}|{k}"]
                lines.append("| " + " | ".join(
                    [fmt(row.get(c)) for c in ("method", "goal", "sampler", "num_steps", "k")]
                    + [fmt(row.get(c)) for c, _ in SAFETY_COLUMNS]) + " |")
    near = _near_path(runs)
    lines += ["", f"Samples with an agent within 10 m of the logged ego path: {near}."
              if near else "No safety columns: the features artifact predates the "
                           "evaluation-only ground truth (rebuild it)."]
    return "\n".join(lines)


def safety_line(experiments: dict[str, list[str]], runs: dict[str, dict], k: int) -> str:
    """One line: the collision / off-road / either / uncomfortable share of the plans of
    the main experiment's runs (else every run), K = k."""
    keys = experiments.get("main") or list(dict.fromkeys(x for v in experiments.values()
                                                         for x in v))
    rows = [runs[f"{key}|{k}"] for key in keys if f"{key}|{k}" in runs]
    rows = [r for r in rows if r.get("collision_rate") is not None]
    if not rows:
        return "safety    no safety columns (the features artifact predates them: rebuild it)"
    parts = [f"{r['method']} " + "/".join(fmt(r.get(c)) for c in (
        "collision_rate", "offroad_rate", "collision_or_offroad_rate", "uncomfortable_rate"))
        for r in rows]
    return (f"safety    collision/off-road/collision or off-road/uncomfortable share of the "
            f"plans (K = {k}): " + ", ".join(parts) + f"; {_near_path(runs)} samples have an "
            f"agent within 10 m of the logged path")


GUIDANCE_COLUMNS = (("min_ade", "minADE"), ("min_fde", "minFDE"),
                    ("collision_rate", "collision"), ("offroad_rate", "off-road"),
                    ("unsafe", "collision or off-road"), ("uncomfortable_rate", "uncomfortable"),
                    ("collision_best", "best plan collides"),
                    ("offroad_best", "best plan off-road"),
                    ("unsafe_best", "best plan collides or off-road"),
                    ("ms_per_scene", "ms/scene"))


def _costs(row: dict[str, Any]) -> str:
    """A row's guidance mix (rows of older artifacts and of the benchmarks: "all")."""
    return UNGUIDED if not row.get("guidance") else row.get("guidance_costs", "all")


def _rows(keys: list[str], runs: dict[str, dict], k: int) -> list[dict[str, Any]]:
    return [runs[f"{key}|{k}"] for key in keys if f"{key}|{k}" in runs]


def guidance_mixes(keys: list[str], runs: dict[str, dict], k: int) -> list[str]:
    """The mixes of the guided rows at K = k, "all" first."""
    found = {_costs(r) for r in _rows(keys, runs, k)} - {UNGUIDED}
    return sorted(found, key=lambda m: (m != "all", m))


def guidance_rows(keys: list[str], runs: dict[str, dict], k: int, costs: str = "all"
                  ) -> list[dict[str, Any]]:
    """The unguided row and the rows guided with the mix `costs` at K = k, by weight, each
    with `unsafe` / `unsafe_best` (the share of the plans that collide or go off-road, and
    whether the best plan does: a plan doing both counts once) and the changes against the
    unguided row: `d_min_ade` and `d_unsafe` (relative), `time_ratio`."""
    rows = sorted((dict(r) for r in _rows(keys, runs, k) if _costs(r) in (UNGUIDED, costs)),
                  key=lambda r: r.get("guidance") or 0.0)
    if not rows:
        return []
    for r in rows:
        r["unsafe"] = r.get("collision_or_offroad_rate")
        r["unsafe_best"] = r.get("collision_or_offroad_best")
    base = rows[0]

    def rel(r: dict, name: str) -> float | None:
        b = base.get(name)
        return None if r.get(name) is None or not b else r[name] / b - 1
    for r in rows:
        r["d_min_ade"], r["d_unsafe"] = rel(r, "min_ade"), rel(r, "unsafe")
        r["time_ratio"] = r["ms_per_scene"] / base["ms_per_scene"]
    return rows


def _pct(v: float | None) -> str:
    return "-" if v is None else f"{100 * v:+.1f}%"


def guidance_table(keys: list[str], runs: dict[str, dict], k: int, chosen: float,
                   costs: str = "all") -> str:
    """The guidance trade-off of one mix (K = k), one row per weight w; * marks `chosen`."""
    heads = (["w"] + [h for _, h in GUIDANCE_COLUMNS]
             + ["minADE vs w = 0", "collision or off-road vs w = 0", "time vs w = 0"])
    lines = [f"## guidance, {MIX_TITLES.get(costs, costs)} (K = {k}; rates: share of the K "
             f"plans; w = 0: unguided)", "", *_header(heads)]
    for r in guidance_rows(keys, runs, k, costs):
        mark = " *" if r["guidance"] == chosen else ""
        lines.append("| " + " | ".join(
            [f"{r['guidance']:g}{mark}"] + _cells(r, [c for c, _ in GUIDANCE_COLUMNS])
            + [_pct(r["d_min_ade"]), _pct(r["d_unsafe"]), f"{r['time_ratio']:.2f}x"]) + " |")
    lines += ["", f"* the chosen weight (evaluate.guidance_chosen = {chosen:g})."]
    return "\n".join(lines)


def guidance_headline(keys: list[str], runs: dict[str, dict], k: int, chosen: float) -> str:
    """One line: at the chosen weight, the change of the collision-or-off-road share and of
    minADE against the unguided sampler, from the mix with no oracle input (where it was
    scored; else the other mix, said so)."""
    mixes = guidance_mixes(keys, runs, k)
    if not mixes:
        return "guidance  no guided run"
    mix = HEADLINE_MIX if HEADLINE_MIX in mixes else mixes[0]
    rows = guidance_rows(keys, runs, k, mix)
    row = next((r for r in rows if r["guidance"] == chosen and chosen), None)
    head = f"guidance  {MIX_TITLES.get(mix, mix)}, K = {k}: "
    if row is None:
        return head + ("the chosen weight is 0 (unguided)" if not chosen else
                       f"the chosen weight w = {chosen:g} was not scored")
    base = rows[0]
    return (head + f"at w = {chosen:g} collision or off-road {fmt(row['unsafe'])} against "
            f"{fmt(base['unsafe'])} unguided ({_pct(row['d_unsafe'])}), minADE "
            f"{fmt(row['min_ade'])} m against {fmt(base['min_ade'])} m "
            f"({_pct(row['d_min_ade'])}), {row['time_ratio']:.2f}x the time per scene")


def guidance_tables(keys: list[str], runs: dict[str, dict], k: int, chosen: float,
                    headline: bool = True) -> str:
    """The trade-off table of every mix, then (`headline`) the headline."""
    tables = [guidance_table(keys, runs, k, chosen, mix)
              for mix in guidance_mixes(keys, runs, k) or ["all"]]
    tail = [guidance_headline(keys, runs, k, chosen)] if headline else []
    return "\n\n".join(tables + tail)


def maneuver_table(results: pl.DataFrame, k: int) -> str:
    """minADE by maneuver of every run at K = k (results.parquet); a guided run is its own
    row (w and mix in the guidance column)."""
    results = results.with_columns(_guidance_label(results))
    by_man = (results.filter(pl.col("k") == k)
              .group_by("method", "goal", "sampler", "num_steps", "guided", "maneuver")
              .agg(pl.col("min_ade").fill_nan(None).mean(), pl.len().alias("n"))
              .sort("method", "goal", "num_steps", "guided", "maneuver"))
    lines = [f"## minADE by maneuver (K = {k})", "",
             "| method | goal | N | guidance | maneuver | samples | minADE |",
             "|---|---|---|---|---|---|---|"]
    for row in by_man.iter_rows(named=True):
        lines.append(f"| {row['method']} | {row['goal']} | {row['num_steps']} | "
                     f"{row['guided']} | {row['maneuver']} | {row['n']} | "
                     f"{fmt(row['min_ade'])} |")
    return "\n".join(lines)


def _guidance_label(results: pl.DataFrame) -> pl.Expr:
    """"-" unguided, else "w = 4 (no_oracle)" (results of older artifacts: "w = 4")."""
    if "guidance" not in results.columns:
        return pl.lit("-").alias("guided")
    w = pl.format("w = {}", pl.col("guidance").round(4).cast(pl.String))
    if "guidance_costs" in results.columns:
        w = pl.format("{} ({})", w, pl.col("guidance_costs"))
    return pl.when(pl.col("guidance") == 0).then(pl.lit("-")).otherwise(w).alias("guided")
