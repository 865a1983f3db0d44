"""`pipelines run latents`: z_norm (N, 16) for every sample of every split, encoded with the
codec fitted on the training split, aligned with the features stage's sample index.

Each block of ROWS samples of a split is encoded into a partial result (a plain .npz), so a
killed run resumes with the blocks it had not finished; the store is assembled from the
partials in (split, block) order.
"""

from __future__ import annotations

import logging

import numpy as np
import zarr
from zarr.codecs import BloscCodec

from latent.codec import TrajectoryCodec
from latent.npz import load_npz, save_npz
from pipelines.artifacts import ArtifactWriter, Manifest
from pipelines.stages import pca, samples
from pipelines.stages.base import RunContext, build_artifact

STAGE = "latents"
SCHEMA_VERSION = 1
STORE = "latents.zarr"
ROWS = 65536
log = logging.getLogger("pipelines")


def _block_key(split_index: int, start: int) -> str:
    return f"{split_index:03d}-{start // ROWS:06d}.npz"


def run(ctx: RunContext) -> tuple[Manifest, bool]:
    pca_manifest = ctx.upstream_manifest(pca.STAGE)
    features = samples.features_of(ctx.store, pca_manifest)
    config = ctx.section(STAGE)
    inputs = {pca.STAGE: pca_manifest.fingerprint, samples.FEATURES_STAGE: features.fingerprint}

    def build(writer: ArtifactWriter) -> dict:
        codec = TrajectoryCodec.load(ctx.store.path(pca.STAGE, pca_manifest.fingerprint)
                                     / pca.CODEC_DIR)
        names = samples.splits(ctx.store, features)
        groups = {split: samples.open_split(ctx.store, features, split) for split in names}
        blocks = [(i, split, start) for i, split in enumerate(names)
                  for start in range(0, groups[split]["future"].shape[0], ROWS)]
        done = sum(writer.has_partial(_block_key(i, start)) for i, _, start in blocks)
        if done:
            log.info("%s: resuming, %d of %d blocks already done", STAGE, done, len(blocks))
        for i, split, start in blocks:
            key = _block_key(i, start)
            if writer.has_partial(key):
                continue
            group = groups[split]
            stop = min(group["future"].shape[0], start + ROWS)
            future = np.asarray(group["future"][start:stop], np.float64)
            full = np.asarray(group["future_valid"][start:stop]).all(axis=1)
            latent = codec.encode(future)
            inside = int((np.abs(latent[full]) <= 1.0 + 1e-9).all(axis=1).sum())
            arrays = {"z_norm": latent.astype(np.float32), "complete": full,
                      "complete_inside_unit_box": np.array(inside, np.int64)}
            writer.commit_partial(key, lambda tmp, a=arrays: save_npz(tmp, a))

        root = zarr.open_group(writer.out_dir / STORE, mode="w")
        counts: dict = {}
        for i, split in enumerate(names):
            n = groups[split]["future"].shape[0]
            out = root.create_group(split)
            z = out.create_array("z_norm", shape=(n, codec.n_components), dtype="float32",
                                 chunks=(max(1, min(n, ROWS)), codec.n_components),
                                 compressors=BloscCodec(cname="zstd", clevel=5), fill_value=0)
            complete = out.create_array("complete", shape=(n,), dtype="bool",
                                        chunks=(max(1, min(n, ROWS)),), fill_value=False)
            num_complete = inside = 0
            for start in range(0, n, ROWS):
                block = load_npz(writer.partial_path(_block_key(i, start)),
                                 required=("z_norm", "complete", "complete_inside_unit_box"))
                latent, full = block["z_norm"], block["complete"]
                z[start:start + len(latent)] = latent
                complete[start:start + len(latent)] = full
                num_complete += int(full.sum())
                inside += int(block["complete_inside_unit_box"])
            counts[split] = {"samples": n, "complete": num_complete,
                             "complete_inside_unit_box": inside}
        return counts

    return build_artifact(ctx, STAGE, SCHEMA_VERSION, config, inputs, build)
