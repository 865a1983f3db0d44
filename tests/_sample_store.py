"""A small random sample store for the reader tests: schema arrays, chunked differently."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import zarr

from features import FeatureConfig, sample_arrays

CFG = FeatureConfig(num_agents=4, num_map_polylines=6)
# Rows per chunk, as the features stage does it: the bigger the sample, the shorter the chunk
# (the map shortest); sizes chosen so that the longer chunks are not multiples of the map's.
CHUNKS = {"map": 4, "agents": 6, "agents_valid": 10, "map_valid": 10}
DEFAULT_CHUNK = 16


def random_arrays(n: int, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    out = {}
    for spec in sample_arrays(CFG):
        shape = (n, *spec.shape)
        out[spec.name] = (rng.random(shape) < 0.5 if spec.dtype == np.bool_
                          else rng.normal(size=shape).astype(spec.dtype))
    return out


def write_store(root: Path, split: str, arrays: dict[str, np.ndarray]) -> Path:
    """Write `arrays` as `root/samples.zarr/<split>`; returns the samples.zarr path."""
    store = root / "samples.zarr"
    group = zarr.open_group(str(store), mode="a").require_group(split)
    for name, arr in arrays.items():
        c = CHUNKS.get(name, DEFAULT_CHUNK)
        group.create_array(name, shape=arr.shape, chunks=(c, *arr.shape[1:]), dtype=arr.dtype,
                           compressors=zarr.codecs.ZstdCodec(level=3), fill_value=0)
        group[name][...] = arr
    return store
