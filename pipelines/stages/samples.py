"""Reading a committed features artifact: its splits and future trajectories, chunk by chunk."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np
import zarr

from pipelines.artifacts import ArtifactStore, Manifest
from pipelines.stages.base import StageError
from pipelines.stages.features import STAGE as FEATURES_STAGE
from pipelines.stages.features import STORE


def features_of(store: ArtifactStore, manifest: Manifest) -> Manifest:
    """The features artifact a downstream artifact (stats, pca, latents) was built from."""
    return store.resolve(f"{FEATURES_STAGE}@{manifest.inputs[FEATURES_STAGE]}")


def store_path(store: ArtifactStore, features: Manifest) -> Path:
    return store.path(FEATURES_STAGE, features.fingerprint) / STORE


def splits(store: ArtifactStore, features: Manifest) -> list[str]:
    """Splits of the sample store, in the order the features stage wrote them."""
    return list(features.counts.get("samples_by_split", {}))


def fit_split(store: ArtifactStore, features: Manifest, name: str) -> zarr.Group:
    """The split statistics are fitted on (normally "training"); a clear error if absent."""
    if name not in splits(store, features):
        raise StageError(f"{features.ref} has no {name!r} split to fit on (it has "
                         f"{splits(store, features)}); curate a folder with a {name}/ "
                         f"subfolder or use --split {name}")
    return zarr.open_group(store_path(store, features) / name, mode="r")


def open_split(store: ArtifactStore, features: Manifest, name: str) -> zarr.Group:
    return zarr.open_group(store_path(store, features) / name, mode="r")


def iter_futures(group: zarr.Group, rows: int = 65536) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """(future (n, 80, 2) float64, future_valid (n, 80)) chunks of a split, in sample order.

    The chunk size is fixed (not the worker count or the store's chunking), so everything
    fitted from these chunks is reproducible to the bit.
    """
    future, valid = group["future"], group["future_valid"]
    n = future.shape[0]
    for start in range(0, n, rows):
        stop = min(n, start + rows)
        yield np.asarray(future[start:stop], np.float64), np.asarray(valid[start:stop])
