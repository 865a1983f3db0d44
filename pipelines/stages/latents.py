"""`pipelines run latents`: z_norm (N, 16) for every sample of every split, encoded with the
codec fitted on the training split, aligned with the features stage's sample index."""

from __future__ import annotations

import numpy as np
import zarr
from zarr.codecs import BloscCodec

from latent.codec import TrajectoryCodec
from pipelines.artifacts import ArtifactWriter, Manifest
from pipelines.stages import pca, samples
from pipelines.stages.base import RunContext, build_artifact

STAGE = "latents"
SCHEMA_VERSION = 1
STORE = "latents.zarr"
ROWS = 65536


def run(ctx: RunContext) -> tuple[Manifest, bool]:
    pca_manifest = ctx.upstream_manifest(pca.STAGE)
    features = ctx.store.resolve(f"{samples.FEATURES_STAGE}@"
                                 f"{pca_manifest.inputs[samples.FEATURES_STAGE]}")
    config = ctx.section(STAGE)
    inputs = {pca.STAGE: pca_manifest.fingerprint, samples.FEATURES_STAGE: features.fingerprint}

    def build(writer: ArtifactWriter) -> dict:
        codec = TrajectoryCodec.load(ctx.store.path(pca.STAGE, pca_manifest.fingerprint)
                                     / pca.CODEC_DIR)
        root = zarr.open_group(writer.out_dir / STORE, mode="w")
        counts: dict = {}
        for split in samples.splits(ctx.store, features):
            group = samples.open_split(ctx.store, features, split)
            n = group["future"].shape[0]
            out = root.create_group(split)
            z = out.create_array("z_norm", shape=(n, codec.n_components), dtype="float32",
                                 chunks=(max(1, min(n, ROWS)), codec.n_components),
                                 compressors=BloscCodec(cname="zstd", clevel=5), fill_value=0)
            complete = out.create_array("complete", shape=(n,), dtype="bool",
                                        chunks=(max(1, min(n, ROWS)),), fill_value=False)
            inside = 0
            for start, (future, valid) in zip(range(0, n, ROWS), samples.iter_futures(group, ROWS)):
                latent = codec.encode(future)
                z[start:start + len(future)] = latent.astype(np.float32)
                full = valid.all(axis=1)
                complete[start:start + len(future)] = full
                inside += int((np.abs(latent[full]) <= 1.0 + 1e-9).all(axis=1).sum())
            counts[split] = {"samples": n, "complete": int(np.asarray(complete[:]).sum()),
                             "complete_inside_unit_box": inside}
        return counts

    return build_artifact(ctx, STAGE, SCHEMA_VERSION, config, inputs, build)
