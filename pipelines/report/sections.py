"""One HTML section per stage of a chain, from its manifest and its files (polars, zarr)."""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl

from pipelines.artifacts import Manifest
from pipelines.report import figures
from pipelines.report.chain import BUILD_HINT, Chain, reproduce
from pipelines.report.html import (code, config_block, details, escape, fmt, image, link, para,
                                   table)

GALLERY_PER_GROUP = 3
"""Samples drawn per (split, maneuver) in the gallery: it bounds the page's size."""
INLINE_TABLE_ROWS = 200
"""A Parquet table of the evaluate artifact with at most this many rows is shown whole."""
IMAGE_SUFFIXES = tuple(figures.MIME)
SPLIT_ORDER = ("training", "validation", "heldout", "testing")
MANEUVERS = ("straight", "left", "right", "u_turn", "stationary")


@dataclass(frozen=True)
class Context:
    chain: Chain
    out_dir: Path

    def path(self, m: Manifest, rel: str = "") -> Path:
        p = self.chain.store.path(m.stage, m.fingerprint)
        return p / rel if rel else p

    def href(self, m: Manifest, rel: str = "") -> str:
        """A link to an artifact's file relative to the page (it opens from disk)."""
        target = self.path(m, rel).resolve()
        return Path(os.path.relpath(target, self.out_dir.resolve())).as_posix()


def _split_key(s: str) -> tuple[int, str]:
    return (SPLIT_ORDER.index(s) if s in SPLIT_ORDER else len(SPLIT_ORDER), s)


def meta(ctx: Context, m: Manifest) -> str:
    """Fingerprint, times, the reproducing command, the config and the files of an artifact."""
    command, exact = reproduce(ctx.chain.store, m)
    check = ("its config resolves to this manifest's exactly" if exact else
             "not checked: the manifest's config does not resolve from `--set` values")
    top = sorted({f.split("/", 1)[0] for f in m.files})
    files = ", ".join(link(ctx.href(m, f), f + ("/" if any(g.startswith(f + "/")
                                                              for g in m.files) else ""))
                      for f in top)
    inputs = ", ".join(f"<code>{escape(k)}@{escape(v[:12])}</code>"
                       for k, v in sorted(m.input_refs().items())) or "raw shards"
    return (f'<div class="meta"><p><b><code>{escape(m.ref)}</code></b> &middot; created '
            f"{escape(m.created)} &middot; built in {m.wall_time_s:.1f} s &middot; "
            f"{m.total_bytes / 1e6:.2f} MB in {len(m.files)} files &middot; inputs: {inputs}"
            f"</p><p>files: {files} ({link(ctx.href(m, 'manifest.json'), 'manifest.json')})</p>"
            f"<p>reproduce ({escape(check)}):</p>{code(command)}"
            f"{details('config', config_block(m.config))}</div>")


def artifact_images(ctx: Context, m: Manifest, skip: tuple[str, ...] = ()) -> str:
    """Every image file the artifact holds, embedded."""
    out = [image(figures.file_uri(ctx.path(m, f)), f, f"{f} ({m.ref})")
           for f in sorted(m.files) if f.lower().endswith(IMAGE_SUFFIXES) and f not in skip]
    return f'<div class="figs">{"".join(out)}</div>' if out else ""


def _section(stage: str, title: str, body: str) -> str:
    return f'<section id="sec-{escape(stage)}"><h2>{escape(title)}</h2>{body}</section>'


def missing_section(stage: str) -> str:
    return _section(stage, f"{stage}: missing", f'<p class="warn">This chain has no {stage} '
                    f"artifact. Build it with <code>{escape(BUILD_HINT.get(stage, stage))}"
                    "</code>.</p>")


def _snippet(path: Path, expr: str) -> str:
    return code(f'import polars as pl\ndf = pl.scan_parquet("{path}")\n{expr}', "python")


# --- curate -----------------------------------------------------------------------------

def curation(ctx: Context, m: Manifest) -> str:
    path = ctx.path(m, "curation.parquet")
    report = pl.read_parquet(path).with_columns(  # every "corrupt: <cause>" in one column
        pl.when(pl.col("reject_reason").str.starts_with("corrupt"))
        .then(pl.lit("corrupt")).otherwise(pl.col("reject_reason")).alias("reject_reason"))
    reasons = sorted(r for r in report["reject_reason"].drop_nulls().unique().to_list())
    splits = sorted(report["split"].unique().to_list(), key=_split_key)
    by = report.group_by("split").agg(
        pl.len().alias("records"), pl.col("kept").sum().alias("kept"),
        *[(pl.col("reject_reason") == r).sum().alias(r) for r in reasons])
    by = {r["split"]: r for r in by.iter_rows(named=True)}
    rows = [[s, by[s]["records"], by[s]["kept"], by[s]["records"] - by[s]["kept"],
             *[by[s][r] for r in reasons]] for s in splits]
    total = [sum(r[i] for r in rows) for i in range(1, len(reasons) + 4)]
    rows.append(["all", *total])
    tab = table(["split", "records", "kept", "rejected", *reasons], rows, table_id="curation")
    parts = {"kept": [by[s]["kept"] for s in splits],
             **{r: [by[s][r] for s in splits] for r in reasons}}
    bars = figures.stacked_bars(splits, parts, "records")
    disp = figures.histogram(
        {"kept": report.filter(pl.col("kept"))["ego_displacement_m"].to_numpy(),
         "rejected": report.filter(~pl.col("kept"))["ego_displacement_m"]
         .drop_nulls().to_numpy()},
        "ego displacement over the track (m)")
    body = [meta(ctx, m), para(f"Records read = rows of curation.parquet = {report.height:,}; "
                               f"kept {int(report['kept'].sum()):,}."), tab,
            '<div class="figs">',
            image(bars, "records per split", "Kept and rejected (by first failing filter) "
                  "records per split"),
            image(disp, "ego displacement histogram", "Ego displacement (first to last valid "
                  "position) of every record, kept and rejected"),
            _speed_histogram(ctx), "</div>",
            details("polars: this table", _snippet(
                path, 'df.group_by("split", "reject_reason").len().sort("split", "len")'
                '.collect()'))]
    return _section("curate", "Curation", "".join(body))


def _speed_histogram(ctx: Context) -> str:
    features = ctx.chain.one("features")
    if features is None:
        return ""
    index = pl.read_parquet(ctx.path(features, "index.parquet"),
                            columns=["split", "ego_speed_mps"])
    groups = {s: index.filter(pl.col("split") == s)["ego_speed_mps"].to_numpy()
              for s in sorted(index["split"].unique().to_list(), key=_split_key)}
    return image(figures.histogram(groups, "ego speed at the current step (m/s)"),
                 "ego speed histogram", "Ego speed at the current step of the kept samples "
                 f"per split (from {features.ref}'s index; the curation report has no speed)")


# --- features ---------------------------------------------------------------------------

def sample_store(ctx: Context, m: Manifest) -> str:
    path = ctx.path(m, "index.parquet")
    index = pl.read_parquet(path)
    splits = sorted(index["split"].unique().to_list(), key=_split_key)
    curate = ctx.chain.one("curate")
    ego = curate.config.get("ego", "?") if curate else "?"
    per = index.group_by("split").agg(
        pl.len().alias("n"), pl.col("num_agents").mean().alias("agents"),
        pl.col("num_map_polylines").mean().alias("polylines"),
        pl.col("num_parked").sum().alias("parked"), pl.col("num_agents").sum().alias("all"))
    per = {r["split"]: r for r in per.iter_rows(named=True)}
    rows = [[s, ego, per[s]["n"], per[s]["agents"], per[s]["polylines"],
             per[s]["parked"] / per[s]["all"] if per[s]["all"] else float("nan")]
            for s in splits]
    tab = table(["split", "ego mode", "samples", "agents / sample", "polylines / sample",
                 "is_parked share of agents"], rows, table_id="samples-per-split",
                caption="Samples per split (index.parquet)")
    mix = index.group_by("split", "maneuver").len()
    maneuvers = [x for x in MANEUVERS if x in set(mix["maneuver"].to_list())]
    maneuvers += sorted(set(mix["maneuver"].to_list()) - set(maneuvers))
    cnt = {(r["split"], r["maneuver"]): r["len"] for r in mix.iter_rows(named=True)}
    mix_rows = [[s, *[cnt.get((s, x), 0) for x in maneuvers],
                 *[100 * cnt.get((s, x), 0) / per[s]["n"] for x in maneuvers]] for s in splits]
    mix_tab = table(["split", *maneuvers, *[f"{x} %" for x in maneuvers]], mix_rows,
                    table_id="maneuver-mix", digits=1,
                    caption="Maneuver mix (from the future: |heading change| < 30 deg is "
                            "straight)")
    shard_bytes = (sum(int(s["size"]) for s in curate.inputs.get("shards", []))
                   if curate else 0)
    store_bytes = int(m.counts.get("store_bytes", m.total_bytes))
    size = (f"Sample store {store_bytes / 1e6:.1f} MB "
            f"({m.counts.get('bytes_per_sample', store_bytes / max(index.height, 1)):.0f} "
            f"bytes per sample)"
            + (f" against {shard_bytes / 1e6:.1f} MB of raw shards "
               f"({100 * store_bytes / shard_bytes:.2f}%)." if shard_bytes else "."))
    agents = figures.histogram({s: index.filter(pl.col("split") == s)["num_agents"].to_numpy()
                                for s in splits}, "agents per sample", integer=True)
    polys = figures.histogram(
        {s: index.filter(pl.col("split") == s)["num_map_polylines"].to_numpy()
         for s in splits}, "map polylines per sample", integer=True)
    body = [meta(ctx, m), para(size), tab, mix_tab, '<div class="figs">',
            image(agents, "agents per sample"), image(polys, "polylines per sample"), "</div>",
            details("polars: these tables", _snippet(
                path, 'df.group_by("split", "maneuver").len().sort("split", "maneuver")'
                '.collect()\ndf.group_by("split").agg(pl.col("num_parked").sum() / '
                'pl.col("num_agents").sum()).collect()')),
            f"<p>Arrays: {link(ctx.href(m, 'samples.zarr'), 'samples.zarr/')} (Zarr v3, one "
            "group per split; read with <code>features.dataset.load_split</code>).</p>",
            *[details(f"dataset card ({f})", code(ctx.path(m, f).read_text()))
              for f in sorted(m.files) if f.endswith(".md")]]
    return _section("features", "The sample store", "".join(body)) + gallery(ctx, m, index)


def _pick_gallery(index: pl.DataFrame) -> pl.DataFrame:
    """The first GALLERY_PER_GROUP samples of each (split, maneuver), in split order, then
    maneuver order, then sample index."""
    picks = (index.sort("split", "sample_index")
             .group_by("split", "maneuver", maintain_order=True).head(GALLERY_PER_GROUP))
    rank = {x: i for i, x in enumerate(MANEUVERS)}
    return picks.with_columns(
        pl.col("split").map_elements(lambda s: _split_key(s)[0], pl.Int64).alias("_s"),
        pl.col("maneuver").replace_strict(rank, default=len(rank), return_dtype=pl.Int64)
        .alias("_m")).sort("_s", "split", "_m", "maneuver", "sample_index").drop("_s", "_m")


def _read_samples(group: Path, rows: list[int]) -> list[dict[str, np.ndarray]]:
    import zarr

    from features.schema import SAMPLE_ARRAY_NAMES

    g = zarr.open_group(str(group), mode="r")
    arrays = {n: g[n].get_orthogonal_selection((rows,)) for n in SAMPLE_ARRAY_NAMES if n in g}
    return [{n: a[i] for n, a in arrays.items()} for i in range(len(rows))]


def gallery(ctx: Context, m: Manifest, index: pl.DataFrame) -> str:
    picks = _pick_gallery(index)
    items = []
    for split in sorted(picks["split"].unique().to_list(), key=_split_key):
        sel = picks.filter(pl.col("split") == split)
        rows = sel["sample_index"].to_list()
        samples = _read_samples(ctx.path(m, f"samples.zarr/{split}"), rows)
        for r, sample in zip(sel.iter_rows(named=True), samples):
            uri = figures.sample_figure(sample, f"{split} #{r['sample_index']}: "
                                        f"{r['sample_id']}")
            items.append(f'<figure data-split="{escape(split)}" '
                         f'data-maneuver="{escape(r["maneuver"])}"><img src="{uri}" '
                         f'alt="sample {escape(r["sample_id"])}"><figcaption>'
                         f'{escape(r["maneuver"])}, {escape(split)} #{r["sample_index"]}'
                         "</figcaption></figure>")
    options = ["all", *[x for x in MANEUVERS if x in set(picks["maneuver"].to_list())]]
    splits = ["all", *sorted(picks["split"].unique().to_list(), key=_split_key)]

    def select(ident: str, values: list[str]) -> str:
        opts = "".join(f'<option value="{escape(v)}">{escape(v)}</option>' for v in values)
        return f'<select id="{ident}">{opts}</select>'

    body = (f"<p>Up to {GALLERY_PER_GROUP} samples per split and maneuver (the first by "
            f"sample index), in the ego frame: lanes grey, agents blue (parked: grey, "
            f"hatched; pedestrians orange; cyclists green), ego red with its history, the "
            f"future black (hollow dots: filled gaps), route and endpoint goals magenta "
            f"stars.</p><p class=\"filters\"><label>maneuver {select('filter-maneuver', options)}"
            f"</label><label>split {select('filter-split', splits)}</label>"
            f'<span id="gallery-count"></span></p><div id="gallery" class="gallery">'
            f"{''.join(items)}</div>")
    return _section("gallery", "Gallery of samples", body)


# --- stats, pca, latents ------------------------------------------------------------------

def stats(ctx: Context, m: Manifest) -> str:
    c = m.counts
    text = (f"Isotropic bounds [{fmt(c.get('min_m'), 2)}, {fmt(c.get('max_m'), 2)}] m "
            f"({c.get('method', '?')}) over {c.get('n_samples', '?')} "
            f"{m.config.get('fit_split', '?')} futures ({c.get('n_waypoints', '?')} waypoints).")
    return _section("stats", "Normalisation statistics", meta(ctx, m) + para(text))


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
        parts.append(details("polars: this table", _snippet(path, "df.collect()")))
    parts.append(artifact_images(ctx, m))
    return _section("pca", "PCA of the futures", "".join(parts))


def latents(ctx: Context, m: Manifest) -> str:
    rows = [[s, v.get("samples"), v.get("complete"), v.get("complete_inside_unit_box")]
            for s, v in sorted(m.counts.items(), key=lambda kv: _split_key(kv[0]))
            if isinstance(v, dict)]
    tab = table(["split", "samples", "complete futures", "complete, z_norm inside [-1, 1]"],
                rows, table_id="latents")
    store = link(ctx.href(m, "latents.zarr"), "latents.zarr/")
    return _section("latents", "Latents", meta(ctx, m) + tab
                    + f"<p>Arrays: {store} (<code>z_norm</code> (N, 16) and "
                      "<code>complete</code> per split, aligned with the sample index).</p>")


# --- train ------------------------------------------------------------------------------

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
    return _section("train", "Training", tab + curve + details("polars: a loss curve", snippet)
                    + "".join(parts))


# --- evaluate ---------------------------------------------------------------------------

IDENTITY = ("method", "goal", "sampler", "num_steps", "k", "n")
HEADLINE = ("min_ade", "min_fde", "miss", "mean_ade", "spread", "ms_per_scene")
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
    keys = [c for c in ("method", "goal", "sampler", "num_steps") if c in results.columns]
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
        out.append(details(f"polars: {f}", _snippet(path, "df.collect()")))
    return "".join(out)


def evaluation(ctx: Context, m: Manifest) -> str:
    from womd_curation.sources import HELDOUT_SPLIT

    root = ctx.path(m)
    split = m.counts.get("split", m.config.get("split", "?"))
    banner = (f'<p class="heldout">Scored on the <b>{escape(split)}</b> split: held out, no '
              "setting was chosen on it.</p>" if split == HELDOUT_SPLIT else
              f'<p class="warn">Scored on the <b>{escape(split)}</b> split (not the held-out '
              "split: settings may have been chosen on it).</p>")
    parts = [meta(ctx, m), banner]
    if (root / "summary.json").is_file():
        summary = json.loads((root / "summary.json").read_text())
        for name, keys in summary.get("experiments", {}).items():
            parts.append(experiment_table(name, keys, summary.get("runs", {})))
        parts.append(_json_tables(summary))
    if (root / "results.parquet").is_file():
        results = pl.read_parquet(root / "results.parquet")
        if {"maneuver", "min_ade"} <= set(results.columns):
            parts.append(_by_maneuver(results, int(m.config.get("k", 20))))
        parts.append(details("polars: the tables from results.parquet", _snippet(
            root / "results.parquet",
            'df.filter(pl.col("k") == 20).group_by("method", "goal", "num_steps").agg(\n'
            '    pl.col("min_ade", "min_fde", "miss").fill_nan(None).mean()).collect()\n'
            'df.filter(pl.col("k") == 20).group_by("method", "goal", "num_steps", "maneuver")'
            '.agg(\n    pl.col("min_ade").fill_nan(None).mean(), pl.len()).collect()')))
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
    return _section("evaluate", "Evaluation", "".join(parts))


def generic(ctx: Context, ms: list[Manifest]) -> str:
    """A stage this report does not know: manifest, counts, images and small tables."""
    body = "".join(meta(ctx, m) + code(json.dumps(m.counts, indent=2, sort_keys=True))
                   + artifact_images(ctx, m) + _parquet_tables(ctx, m) for m in ms)
    return _section(ms[0].stage, ms[0].stage, body)
