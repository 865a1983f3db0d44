"""`pipelines run stats`: isotropic min/max of the training futures (the paper's first
normalisation, x and y together: X_norm = 2 (X - min) / (max - min) - 1)."""

from __future__ import annotations

from pipelines.artifacts import ArtifactWriter, Manifest
from pipelines.stages import samples
from pipelines.stages.base import RunContext, StageError, build_artifact
from latent.isotropic import IsotropicConfig, fit_isotropic

STAGE = "stats"
SCHEMA_VERSION = 1
STATS_FILE = "isotropic.json"


def isotropic_config(config: dict) -> IsotropicConfig:
    q = float(config["robust_quantile"])
    return IsotropicConfig(q, 1.0 - q) if q > 0 else IsotropicConfig()


def run(ctx: RunContext) -> tuple[Manifest, bool]:
    features = ctx.upstream_manifest(samples.FEATURES_STAGE)
    config = ctx.section(STAGE)
    inputs = {samples.FEATURES_STAGE: features.fingerprint}

    def build(writer: ArtifactWriter) -> dict:
        group = samples.fit_split(ctx.store, features, config["fit_split"])
        try:
            stats = fit_isotropic(samples.iter_futures(group), isotropic_config(config))
        except ValueError as e:
            raise StageError(f"stats: cannot fit on {features.ref}/{config['fit_split']}: "
                             f"{e}") from None
        stats.save_json(writer.out_dir / STATS_FILE)
        return {"min_m": stats.min, "max_m": stats.max, "n_samples": stats.n_samples,
                "n_waypoints": stats.n_waypoints, "method": stats.method}

    return build_artifact(ctx, STAGE, SCHEMA_VERSION, config, inputs, build)
