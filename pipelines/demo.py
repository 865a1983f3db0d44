"""`pipelines demo`: synthetic shards -> every stage -> a short summary.

The embedded default is small enough for a laptop: a few dozen synthetic scenarios in a
training and a validation split, the whole chain on a 2-worker LocalCluster.
"""

from __future__ import annotations

from pathlib import Path

import polars as pl

from pipelines.artifacts import ArtifactStore
from pipelines.config import load_config
from pipelines.execution import Execution
from pipelines.stages import STAGES
from pipelines.stages.base import RunContext
from womd_curation.synthetic import SyntheticConfig, generate_shards


def _make_shards(root: Path, scenarios: int) -> Path:
    splits = {"training": (scenarios, 4, 0), "validation": (max(scenarios // 4, 4), 1, 1)}
    for split, (n, shards, seed) in splits.items():
        if not any((root / split).glob("*.tfrecord*")):
            generate_shards(root / split, SyntheticConfig(num_scenarios=n, num_shards=shards,
                                                          seed=seed))
    return root


def _summary(ctx: RunContext, manifests: dict) -> list[str]:
    lines = []
    cur = manifests.get("curate")
    if cur is not None:
        c = cur.counts
        reasons = ", ".join(f"{r} {n}" for r, n in c["rejected_by_reason"].items()) or "none"
        lines.append(f"curate   {c['records']} records read: {c['kept']} kept, "
                     f"{c['rejected']} rejected ({reasons}), {c['corrupt']} corrupt")
        report = ctx.store.path("curate", cur.fingerprint) / "curation.parquet"
        per_split = (pl.read_parquet(report).group_by("split")
                     .agg(pl.col("kept").sum().alias("kept"), pl.len().alias("rows"))
                     .sort("split"))
        for split, kept, rows in per_split.iter_rows():
            lines.append(f"         {split}: {kept}/{rows} kept")
        lines.append(f"         report: {report}")
    return lines


def run_demo(out: Path, scenarios: int = 64, workers: int = 2) -> int:
    out.mkdir(parents=True, exist_ok=True)
    shards = _make_shards(out / "shards", scenarios)
    config = load_config(None, [])
    ctx = RunContext(store=ArtifactStore(out / "artifacts"), config=config,
                     execution=Execution(workers=workers), input=str(shards))
    manifests = {}
    for name, stage in STAGES.items():
        manifest, hit = stage.run(ctx)
        manifests[name] = manifest
        print(f"{manifest.ref}: {'cache hit' if hit else f'built in {manifest.wall_time_s:.1f} s'}")
    print("\nsummary")
    for line in _summary(ctx, manifests):
        print(line)
    return 0
