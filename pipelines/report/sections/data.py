"""The sections of the data stages: curation, the sample store and its gallery."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import polars as pl

from pipelines.artifacts import Manifest
from pipelines.report import figures
from pipelines.report.html import code, details, escape, image, link, para, table
from pipelines.report.sections.common import (GALLERY_PER_GROUP, MANEUVERS, Context, meta,
                                              section, snippet, split_key)


def curation(ctx: Context, m: Manifest) -> str:
    path = ctx.path(m, "curation.parquet")
    report = pl.read_parquet(path).with_columns(  # every "corrupt: <cause>" in one column
        pl.when(pl.col("reject_reason").str.starts_with("corrupt"))
        .then(pl.lit("corrupt")).otherwise(pl.col("reject_reason")).alias("reject_reason"))
    reasons = sorted(r for r in report["reject_reason"].drop_nulls().unique().to_list())
    splits = sorted(report["split"].unique().to_list(), key=split_key)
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
            details("polars: this table", snippet(
                path, 'df.group_by("split", "reject_reason").len().sort("split", "len")'
                '.collect()'))]
    return section("curate", "Curation", "".join(body))


def _speed_histogram(ctx: Context) -> str:
    features = ctx.chain.one("features")
    if features is None:
        return ""
    index = pl.read_parquet(ctx.path(features, "index.parquet"),
                            columns=["split", "ego_speed_mps"])
    groups = {s: index.filter(pl.col("split") == s)["ego_speed_mps"].to_numpy()
              for s in sorted(index["split"].unique().to_list(), key=split_key)}
    return image(figures.histogram(groups, "ego speed at the current step (m/s)"),
                 "ego speed histogram", "Ego speed at the current step of the kept samples "
                 f"per split (from {features.ref}'s index; the curation report has no speed)")


# --- features ---------------------------------------------------------------------------

def sample_store(ctx: Context, m: Manifest) -> str:
    path = ctx.path(m, "index.parquet")
    index = pl.read_parquet(path)
    splits = sorted(index["split"].unique().to_list(), key=split_key)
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
            details("polars: these tables", snippet(
                path, 'df.group_by("split", "maneuver").len().sort("split", "maneuver")'
                '.collect()\ndf.group_by("split").agg(pl.col("num_parked").sum() / '
                'pl.col("num_agents").sum()).collect()')),
            f"<p>Arrays: {link(ctx.href(m, 'samples.zarr'), 'samples.zarr/')} (Zarr v3, one "
            "group per split; read with <code>features.dataset.load_split</code>).</p>",
            *[details(f"dataset card ({f})", code(ctx.path(m, f).read_text()))
              for f in sorted(m.files) if f.endswith(".md")]]
    return section("features", "The sample store", "".join(body)) + gallery(ctx, m, index)


def _pick_gallery(index: pl.DataFrame) -> pl.DataFrame:
    """The first GALLERY_PER_GROUP samples of each (split, maneuver), in split order, then
    maneuver order, then sample index."""
    picks = (index.sort("split", "sample_index")
             .group_by("split", "maneuver", maintain_order=True).head(GALLERY_PER_GROUP))
    rank = {x: i for i, x in enumerate(MANEUVERS)}
    return picks.with_columns(
        pl.col("split").map_elements(lambda s: split_key(s)[0], pl.Int64).alias("_s"),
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
    for split in sorted(picks["split"].unique().to_list(), key=split_key):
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
    splits = ["all", *sorted(picks["split"].unique().to_list(), key=split_key)]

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
    return section("gallery", "Gallery of samples", body)
