"""The sections of the fitting stages: statistics, the PCA, the latents, training."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl

from pipelines.artifacts import Manifest
from pipelines.report import figures
from pipelines.report.html import code, details, escape, fmt, image, link, para, table
from pipelines.report.sections.common import (Context, artifact_images, meta, section,
                                              snippet, split_key)


def stats(ctx: Context, m: Manifest) -> str:
    c = m.counts
    text = (f"Isotropic bounds [{fmt(c.get('min_m'), 2)}, {fmt(c.get('max_m'), 2)}] m "
            f"({c.get('method', '?')}) over {c.get('n_samples', '?')} "
            f"{m.config.get('fit_split', '?')} futures ({c.get('n_waypoints', '?')} waypoints).")
    return section("stats", "Normalisation statistics", meta(ctx, m) + para(text))


def pca(ctx: Context, m: Manifest) -> str:
    c = m.counts
    rows = [[s.removesuffix("_mean_error_m"), v, c.get(s.replace("_mean_", "_max_"))]
            for s, v in c.items() if s.endswith("_mean_error_m")]
    head = para(f"{c.get('n_components')} components keep {100 * c.get('variance_kept', 0):.5f}% "
                f"of the variance of {c.get('fit_samples')} complete training futures.")
    parts = [meta(ctx, m), head,
             table(["split", "mean reconstruction error (m)", "max error (m)"], rows,
                   table_id="pca-errors", digits=4)]
    if "analysis.parquet" in m.files:
        path = ctx.path(m, "analysis.parquet")
        analysis = pl.read_parquet(path)
        parts.append(table(analysis.columns, analysis.rows(), table_id="pca-analysis",
                           digits=5, caption="analysis.parquet: variance and reconstruction "
                           "error by number of components k"))
        parts.append(details("polars: this table", snippet(path, "df.collect()")))
    parts.append(artifact_images(ctx, m))
    return section("pca", "PCA of the futures", "".join(parts))


def latents(ctx: Context, m: Manifest) -> str:
    rows = [[s, v.get("samples"), v.get("complete"), v.get("complete_inside_unit_box")]
            for s, v in sorted(m.counts.items(), key=lambda kv: split_key(kv[0]))
            if isinstance(v, dict)]
    tab = table(["split", "samples", "complete futures", "complete, z_norm inside [-1, 1]"],
                rows, table_id="latents")
    store = link(ctx.href(m, "latents.zarr"), "latents.zarr/")
    return section("latents", "Latents", meta(ctx, m) + tab
                    + f"<p>Arrays: {store} (<code>z_norm</code> (N, 16) and "
                      "<code>complete</code> per split, aligned with the sample index).</p>")


def _metrics(path: Path) -> list[dict[str, Any]]:
    if not path.is_file():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def training(ctx: Context, ms: list[Manifest]) -> str:
    curves, rows, parts = {}, [], []
    for m in ms:
        c = m.counts
        name = f"{c.get('model', '?')}/{c.get('goal', '?')}"
        curves[name] = _metrics(ctx.path(m, "metrics.jsonl"))
        speed = [r["samples_per_s"] for r in curves[name] if r.get("samples_per_s")]
        rows.append([name, m.fingerprint[:12], c.get("preset"), c.get("parameters"),
                     c.get("steps"), c.get("train_samples"), c.get("excluded_incomplete"),
                     c.get("best_val_loss"), c.get("final_loss"), round(m.wall_time_s, 1),
                     round(c.get("median_samples_per_s",
                                 float(np.median(speed)) if speed else float("nan")), 1),
                     c.get("device")])
        parts.append(f"<h3>{escape(name)}</h3>{meta(ctx, m)}{artifact_images(ctx, m)}")
    tab = table(["model", "fingerprint", "preset", "parameters", "steps", "train samples",
                 "excluded (incomplete)", "best val loss", "final loss", "wall time (s)",
                 "samples/s (median)", "device"], rows, table_id="training", digits=4)
    curve = image(figures.training_curves(curves), "loss curves",
                  "Training loss (lines) and validation loss (dashed, markers) of each model")
    snippet = code('import polars as pl\npl.read_ndjson("' + str(ctx.path(ms[-1], "metrics.jsonl"))
                   + '")', "python")
    return section("train", "Training", tab + curve + details("polars: a loss curve", snippet)
                    + "".join(parts))
