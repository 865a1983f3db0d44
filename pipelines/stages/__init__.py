"""The stage graph, in run order. Each stage module has `STAGE`, `SCHEMA_VERSION` and
`run(ctx) -> (Manifest, cache_hit)`."""

from __future__ import annotations

from pipelines.stages import curate, evaluate, features, latents, pca, stats, train

STAGES = {m.STAGE: m for m in (curate, features, stats, pca, latents, train, evaluate)}
