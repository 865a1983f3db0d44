"""`pipelines run pca`: PCA of the normalised training futures (float64, streamed), the
latent min/max, the trajectory codec, and the latent-space analysis (table + figures)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import polars as pl

from latent.analysis import DEFAULT_KS, format_table, records_to_columns, \
    reconstruction_table_from_chunks
from latent.codec import TrajectoryCodec
from latent.fit import fit_latent_range, fit_pca_stream
from latent.isotropic import IsotropicStats
from latent.pca import PCAConfig
from pipelines.artifacts import ArtifactWriter, Manifest
from pipelines.execution import Execution, map_tasks
from pipelines.stages import samples, stats
from pipelines.stages.base import RunContext, StageError, build_artifact

STAGE = "pca"
# What its Dask tasks import (the local workers' forkserver imports it beforehand).
WORKER_MODULES = ("pipelines.stages.pca", "latent.figures")
SCHEMA_VERSION = 1
CODEC_DIR = "codec"
ANALYSIS_FILE = "analysis.parquet"


def run(ctx: RunContext) -> tuple[Manifest, bool]:
    stats_manifest = ctx.upstream_manifest(stats.STAGE)
    features = samples.features_of(ctx.store, stats_manifest)
    config = ctx.section(STAGE)
    inputs = {stats.STAGE: stats_manifest.fingerprint,
              samples.FEATURES_STAGE: features.fingerprint}
    fit_split = stats_manifest.config["fit_split"]

    def build(writer: ArtifactWriter) -> dict:
        iso = IsotropicStats.load_json(ctx.store.path(stats.STAGE, stats_manifest.fingerprint)
                                       / stats.STATS_FILE)
        group = samples.fit_split(ctx.store, features, fit_split)
        chunk = int(config["chunk_size"])
        pca_cfg = PCAConfig(n_components=int(config["n_components"]), whiten=bool(config["whiten"]))
        try:
            basis = fit_pca_stream(samples.iter_futures(group, chunk), iso, pca_cfg)
        except ValueError as e:
            raise StageError(f"pca: cannot fit on {features.ref}/{fit_split}: {e}") from None
        latent_range = fit_latent_range(samples.iter_futures(group, chunk), iso, basis)
        codec = TrajectoryCodec(iso, basis, latent_range)
        codec.save(writer.out_dir / CODEC_DIR)
        counts = {"n_components": basis.n_components, "fit_samples": basis.n_samples,
                  "variance_kept": basis.cumulative_explained_variance_ratio(basis.n_components)}
        ks = [k for k in DEFAULT_KS if k <= basis.n_features]
        tables, skipped = [], []
        figures: list[tuple[str, tuple]] = []  # (file name, arguments)
        for split in samples.splits(ctx.store, features):
            split_group = samples.open_split(ctx.store, features, split)
            if not _has_complete_future(split_group, chunk):
                # Nothing to analyse: WOMD's testing split has no future at all, and a tiny
                # split may have no sample with all 80 steps valid.
                skipped.append(split)
                (writer.out_dir / f"analysis_{split}.md").write_text(
                    f"No sample of {split!r} has all {basis.n_features // 2} future steps "
                    f"valid: nothing to analyse.\n")
                continue
            records = reconstruction_table_from_chunks(
                samples.iter_futures(split_group, chunk),
                iso, basis, ks, complete_only=True)
            tables.append(pl.DataFrame(records_to_columns(records)).with_columns(
                pl.lit(split).alias("split")))
            (writer.out_dir / f"analysis_{split}.md").write_text(format_table(records) + "\n")
            at_k = next(r for r in records if r.n_components == basis.n_components) \
                if basis.n_components in ks else None
            if at_k is not None:
                counts[f"{split}_mean_error_m"] = at_k.mean_error_m
                counts[f"{split}_max_error_m"] = at_k.max_error_m
            if split == fit_split:
                figures = [("reconstruction.png", (records, basis.n_components))]
        pl.concat(tables).write_parquet(writer.out_dir / ANALYSIS_FILE)
        if skipped:
            counts["analysis_skipped_splits"] = skipped
        future = group["future"][: min(group["future"].shape[0], 4096)]
        valid = group["future_valid"][: future.shape[0]]
        figures.append(("latent_anatomy.png", (codec, future, valid)))
        # The two figures (~1 s of matplotlib each) are drawn side by side where local
        # workers run (their forkserver imported matplotlib); with --scheduler here, where a
        # worker's first matplotlib import would cost what drawing saves.
        where = Execution(workers=1) if ctx.execution.scheduler else ctx.execution
        for (name, _), png in zip(figures, map_tasks("pca-figures", render_figure, figures,
                                                     where)):
            (writer.out_dir / name).write_bytes(png)
        return counts

    return build_artifact(ctx, STAGE, SCHEMA_VERSION, config, inputs, build)


def render_figure(figure: tuple[str, tuple]) -> bytes:
    """One figure of the artifact, (file name, arguments) -> its PNG bytes (a Dask task)."""
    import tempfile

    from latent.figures import plot_latent_anatomy, plot_reconstruction  # matplotlib: slow

    name, args = figure
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / name
        if name == "reconstruction.png":
            records, mark_k = args
            plot_reconstruction(records, path, mark_k=mark_k)
        else:
            codec, future, valid = args
            plot_latent_anatomy(codec, future, path, valid)
        return path.read_bytes()


def _has_complete_future(group, rows: int) -> bool:
    """Whether any sample of the split has all its future steps valid (read in chunks)."""
    valid = group["future_valid"]
    return any(bool(np.asarray(valid[start:start + rows]).all(axis=1).any())
               for start in range(0, valid.shape[0], rows))
