"""The closed-loop section: a simulate artifact's tables (its ``tables.md``, as HTML tables),
its figures (the rollouts over the map, the animation, the metric distributions), the time
by part and its Parquet files with a polars snippet."""

from __future__ import annotations

import json
import re

from pipelines.artifacts import Manifest
from pipelines.report import figures
from pipelines.report.html import code, details, escape, image, link, para, table
from pipelines.report.sections.common import Context, meta, section, snippet, split_banner

FIGURES = {
    "rollouts.png": "closed-loop rollouts over the map (scene frame): logged ego dashed, each "
                    "planner's rollout with its box at 8 s, the other agents' logged "
                    "positions as dots",
    "rollout.gif": "one scene step by step (10 Hz, real time): each planner's ego, the logged "
                   "agents",
    "metric_distributions.png": "per planner: progress, log ADE and composite score over the "
                                "rollouts; collision, off-road and uncomfortable rates",
}
"""The stage's figures, in page order, with their captions (any other image follows)."""


def _cell(text: str) -> str | int | float:
    """A table cell as a number where it is one (right-aligned), as tables.md wrote it."""
    for kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            pass
    return text


def markdown_tables(text: str, prefix: str = "sim") -> str:
    """``### heading`` lines, pipe tables and plain lines (tables.md's subset of Markdown)
    as HTML; the n-th table gets the id ``{prefix}-{n}``."""
    out: list[str] = []
    rows: list[list[str]] = []

    def flush() -> None:
        if rows:
            head, body = rows[0], [r for r in rows[1:] if not re.fullmatch(r"-*", r[0])]
            out.append(table(head, [[_cell(c) for c in r] for r in body],
                             table_id=f"{prefix}-{sum('<table' in o for o in out)}"))
            rows.clear()

    for line in text.splitlines():
        line = line.strip()
        if line.startswith("|"):
            rows.append([c.strip() for c in line.strip("|").split("|")])
            continue
        flush()
        if line.startswith("#"):
            out.append(f"<h3>{escape(line.lstrip('#').strip())}</h3>")
        elif line:
            out.append(para(line))
    flush()
    return "".join(out)


def _images(ctx: Context, m: Manifest) -> str:
    shown = [f for f in FIGURES if f in m.files]
    shown += sorted(f for f in m.files if f.lower().endswith(tuple(figures.MIME))
                    and f not in FIGURES)
    out = [image(figures.file_uri(ctx.path(m, f)), f, f"{f}: {FIGURES.get(f, m.ref)}")
           for f in shown]
    return f'<div class="figs">{"".join(out)}</div>' if out else ""


def closed_loop(ctx: Context, m: Manifest) -> str:
    root = ctx.path(m)
    banner = split_banner(m, "Simulated")
    parts = [meta(ctx, m), banner,
             para("Each scored sample's scenario is driven from its current step (1.1 s) to "
                  "8 s later: the planner replans from the simulated state, a tracker and a "
                  "kinematic bicycle move the ego; the goal input is the paper's oracle "
                  "(the logged route points still ahead). Means over the rollouts that ran.")]
    if (root / "tables.md").is_file():
        parts.append(markdown_tables((root / "tables.md").read_text()))
    if (root / "summary.json").is_file():
        seconds = json.loads((root / "summary.json").read_text()).get("seconds", {})
        if seconds:
            parts.append(para("Time by part (s, summed over the shards): " + ", ".join(
                f"{k} {v:.1f}" for k, v in seconds.items())))
    parts.append(_images(ctx, m))
    for f, expr in (("metrics.parquet", 'df.filter(pl.col("status") == "ok").group_by("run")'
                     '.agg(pl.col("collision", "offroad", "progress", "ade", "score")'
                     '.mean()).collect()'),
                    ("rollouts.parquet", 'df.filter(pl.col("sample_id") == "...").collect()')):
        if f in m.files:
            parts.append(f"<p>{link(ctx.href(m, f), f)}</p>"
                         + details(f"polars: {f}", snippet(ctx.path(m, f), expr)))
    if "tables.md" in m.files:
        parts.append(details("tables.md", code((root / "tables.md").read_text())))
    return section("simulate", "Closed loop", "".join(parts))
