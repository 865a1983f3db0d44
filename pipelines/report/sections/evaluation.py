"""The evaluation section (every experiment and metric of summary.json, minADE by
maneuver, the artifact's figures and other tables) and the section of a stage the report
does not know."""

from __future__ import annotations

import json
from typing import Any

import polars as pl

from pipelines.artifacts import Manifest
from pipelines.evaluation.tables import guidance_headline
from pipelines.report.html import code, details, escape, link, para, table
from pipelines.report.sections.common import (INLINE_TABLE_ROWS, MANEUVERS, Context,
                                              artifact_images, meta, section, snippet,
                                              split_banner)


IDENTITY = ("method", "goal", "sampler", "num_steps", "guidance", "guidance_costs", "k", "n")
HEADLINE = ("min_ade", "min_fde", "miss", "mean_ade", "spread", "collision_or_offroad_rate",
            "ms_per_scene")
"""Metric columns shown first; every other numeric column of summary.json follows."""


def _metric_columns(rows: list[dict[str, Any]]) -> list[str]:
    cols: list[str] = []
    for r in rows:
        for k, v in r.items():
            if (k not in IDENTITY and not k.startswith("n_") and k not in cols
                    and (v is None or (isinstance(v, (int, float)) and not isinstance(v, bool)))):
                cols.append(k)
    return [c for c in HEADLINE if c in cols] + [c for c in cols if c not in HEADLINE]


def experiment_table(name: str, keys: list[str], runs: dict[str, dict[str, Any]]) -> str:
    """Every run of an experiment at every K, every metric summary.json holds (new metric
    columns appear without a change here)."""
    found = []  # (full run key, row): "key|K" per K, or the key itself
    for i, key in enumerate(keys):
        for full, row in runs.items():
            if full == key or (full.startswith(f"{key}|")
                               and full.count("|") == key.count("|") + 1):
                k = row.get("k")
                found.append(((-k if isinstance(k, (int, float)) else 0, i), full, row))
    found.sort(key=lambda x: x[0])
    full = [f for _, f, _ in found]
    rows = [r for _, _, r in found]
    cols = _metric_columns(rows)
    ident = [c for c in IDENTITY if any(c in r for r in rows)]
    return table([*ident, *cols], [[r.get(c) for c in (*ident, *cols)] for r in rows],
                 table_id=f"exp-{name}", row_attrs=[{"data-run": f} for f in full],
                 caption=f"{name} (summary.json)")


def _by_maneuver(results: pl.DataFrame, k: int) -> str:
    keys = [c for c in ("method", "goal", "sampler", "num_steps", "guidance", "guidance_costs")
            if c in results.columns]
    sel = results.filter(pl.col("k") == k) if "k" in results.columns else results
    agg = (sel.group_by(*keys, "maneuver")
           .agg(pl.col("min_ade").fill_nan(None).mean(), pl.len().alias("n")))
    maneuvers = [x for x in MANEUVERS if x in set(agg["maneuver"].to_list())]
    wide = agg.pivot(on="maneuver", index=keys, values="min_ade").sort(keys)
    rows = [[r[c] for c in keys] + [r.get(x) for x in maneuvers]
            for r in wide.iter_rows(named=True)]
    counts = sel.select("sample_id", "maneuver").unique().group_by("maneuver").len()
    n = {r["maneuver"]: r["len"] for r in counts.iter_rows(named=True)}
    return table([*keys, *[f"{x} ({n.get(x, 0)})" for x in maneuvers]], rows,
                 table_id="by-maneuver", caption=f"minADE (m) by maneuver, K = {k} "
                 "(samples per maneuver in brackets)")


def _json_tables(summary: dict[str, Any]) -> str:
    """Top-level entries of summary.json beyond experiments / runs that are tables."""
    out = []
    for key, value in summary.items():
        if key in ("experiments", "runs"):
            continue
        rows = (list(value.values()) if isinstance(value, dict) and value
                and all(isinstance(v, dict) for v in value.values()) else value)
        if isinstance(rows, list) and rows and all(isinstance(r, dict) for r in rows):
            cols = list(dict.fromkeys(c for r in rows for c in r))
            out.append(table(cols, [[r.get(c) for c in cols] for r in rows],
                             table_id=f"summary-{key}", caption=f"{key} (summary.json)"))
    return "".join(out)


def _parquet_tables(ctx: Context, m: Manifest, skip: tuple[str, ...] = ()) -> str:
    out = []
    for f in sorted(m.files):
        if not f.endswith(".parquet") or f in skip:
            continue
        path = ctx.path(m, f)
        lazy = pl.scan_parquet(path)
        n = lazy.select(pl.len()).collect().item()
        if n <= INLINE_TABLE_ROWS:
            df = lazy.collect()
            out.append(table(df.columns, df.rows(), caption=f"{f} ({n} rows)"))
        else:
            schema = ", ".join(f"{k}: {v}" for k, v in lazy.collect_schema().items())
            out.append(f"<p>{link(ctx.href(m, f), f)}: {n:,} rows; columns {escape(schema)}</p>")
        out.append(details(f"polars: {f}", snippet(path, "df.collect()")))
    return "".join(out)


def evaluation(ctx: Context, m: Manifest) -> str:
    root = ctx.path(m)
    banner = split_banner(m, "Scored")
    parts = [meta(ctx, m), banner]
    if (root / "summary.json").is_file():
        summary = json.loads((root / "summary.json").read_text())
        for name, keys in summary.get("experiments", {}).items():
            parts.append(experiment_table(name, keys, summary.get("runs", {})))
            if name == "guidance" and "guidance_chosen" in m.config:
                parts.append(para(guidance_headline(keys, summary.get("runs", {}),
                                                    int(m.config.get("k", 20)),
                                                    m.config["guidance_chosen"])
                                  .removeprefix("guidance  ")))
        parts.append(_json_tables(summary))
    if (root / "results.parquet").is_file():
        results = pl.read_parquet(root / "results.parquet")
        if {"maneuver", "min_ade"} <= set(results.columns):
            parts.append(_by_maneuver(results, int(m.config.get("k", 20))))
        parts.append(details("polars: the tables from results.parquet", snippet(
            root / "results.parquet",
            'runs = ["method", "goal", "num_steps", "guidance", "guidance_costs"]\n'
            'df.filter(pl.col("k") == 20).group_by(runs).agg(\n'
            '    pl.col("min_ade", "min_fde", "miss", "collision_or_offroad_rate")'
            '.fill_nan(None).mean()).collect()\n'
            'df.filter(pl.col("k") == 20).group_by(*runs, "maneuver").agg(\n'
            '    pl.col("min_ade").fill_nan(None).mean(), pl.len()).collect()')))
    parts.append(artifact_images(ctx, m))
    others = _parquet_tables(ctx, m, skip=("results.parquet",))
    if others:
        parts.append("<h3>Other tables of this artifact</h3>" + others)
    for f in sorted(m.files):
        if f.endswith(".json") and f != "summary.json":
            value = json.loads((root / f).read_text())
            parts.append(_json_tables(value if isinstance(value, dict) else {f: value}))
        elif f.endswith(".md"):
            parts.append(details(f, code((root / f).read_text())))
    return section("evaluate", "Evaluation", "".join(parts))


def generic(ctx: Context, ms: list[Manifest]) -> str:
    """A stage this report does not know: manifest, counts, images and small tables."""
    body = "".join(meta(ctx, m) + code(json.dumps(m.counts, indent=2, sort_keys=True))
                   + artifact_images(ctx, m) + _parquet_tables(ctx, m) for m in ms)
    return section(ms[0].stage, ms[0].stage, body)
