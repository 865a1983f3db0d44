"""`pipelines plot samples`: PNG figures of samples from a committed features artifact."""

from __future__ import annotations

from pathlib import Path

import polars as pl

from features.dataset import SampleDataset
from features.plot import plot_samples
from pipelines.artifacts import ArtifactStore, Manifest
from pipelines.stages import features as features_stage
from pipelines.stages.base import StageError


def plot_store_samples(store: ArtifactStore, manifest: Manifest, out: Path, n: int = 6,
                       split: str | None = None) -> list[Path]:
    """The first sample of each maneuver class first, then the next ones, up to n figures."""
    root = store.path(features_stage.STAGE, manifest.fingerprint)
    index = pl.read_parquet(root / features_stage.INDEX_FILE)
    split = split or (index["split"][0] if index.height else None)
    rows = index.filter(pl.col("split") == split) if split else index
    if rows.height == 0:
        raise StageError(f"{manifest.ref} has no samples in split {split!r}")
    firsts = rows.group_by("maneuver", maintain_order=True).first()["sample_index"].to_list()
    rest = [i for i in rows["sample_index"].to_list() if i not in firsts]
    picks = (firsts + rest)[:n]
    dataset = SampleDataset(root / features_stage.STORE / split, return_index=False)
    by_index = {r["sample_index"]: r for r in rows.iter_rows(named=True)}
    titles = [f"{split} #{i}: {by_index[i]['sample_id']} ({by_index[i]['maneuver']})"
              for i in picks]
    return plot_samples([dataset[i] for i in picks], out, titles=titles)
