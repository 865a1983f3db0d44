"""Training data from the sample store and the latents: a chunk-aware, step-addressable batch
source.

The order of an epoch is a function of (seed, epoch) only: the store's chunks are permuted,
taken `buffer_chunks` at a time, and the selected rows of each group are shuffled. Batch
`step` is therefore known without replaying earlier steps, which makes a resumed run read
exactly the batches of an uninterrupted one.

Memory: the small per-sample arrays (ego history, agents, goals, future, latents; about
2.2 KB per sample with 16 agents) are held in memory for the whole split, about 0.5 GB for
WOMD's ~230k training samples. The map (43.5 KB per sample at 64 polylines x 10 points, 10 GB
for WOMD) is held in memory when the split's map fits `memory_limit_bytes`, else streamed:
only the chunks of the current and the next group are in memory (2 x buffer_chunks chunks,
each at most 4 MiB).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import zarr

from models.inputs import SCENE_ARRAYS

SMALL_ARRAYS = tuple(n for n in SCENE_ARRAYS if n not in ("map", "map_valid")) + (
    "future", "future_valid")


@dataclass(frozen=True)
class SplitData:
    """One split's samples selected for training or validation.

    Attributes:
        small: name -> (n, ...) in-memory arrays of SMALL_ARRAYS for the selected rows.
        z: (n, 16) float32 z_norm latents.
        rows: (n,) the selected rows' indices in the store (sample_index).
        map_group: the Zarr group the map is read from.
        map_in_memory: (map (n, P, K, 17), map_valid (n, P)) when held in memory, else None.
        num_map_polylines: polylines read (the P nearest; 0 = all).
    """

    small: dict[str, np.ndarray]
    z: np.ndarray
    rows: np.ndarray
    map_group: zarr.Group
    map_in_memory: tuple[np.ndarray, np.ndarray] | None
    num_map_polylines: int

    def __len__(self) -> int:
        return len(self.rows)

    @property
    def map_chunk_rows(self) -> int:
        return int(self.map_group["map"].chunks[0])


def load_split_data(group: zarr.Group, z_norm: np.ndarray, select: np.ndarray,
                    num_map_polylines: int = 0, memory_limit_bytes: int = 4 << 30
                    ) -> SplitData:
    """The rows where `select` (N,) is true of a store split, with their latents (N, 16)."""
    rows = np.flatnonzero(select)
    small = {n: np.asarray(group[n][...])[rows] for n in SMALL_ARRAYS}
    m = group["map"]
    p = num_map_polylines or m.shape[1]
    nbytes = len(rows) * p * int(np.prod(m.shape[2:])) * m.dtype.itemsize
    in_memory = None
    if nbytes <= memory_limit_bytes:
        in_memory = (gather_rows(m, rows, p), gather_rows(group["map_valid"], rows, p))
    return SplitData(small, np.asarray(z_norm, np.float32)[rows], rows, group, in_memory,
                     num_map_polylines)


def gather_rows(array: zarr.Array, rows: np.ndarray, p: int) -> np.ndarray:
    """array[rows, :p] for sorted `rows`, read one store chunk at a time (peak memory: the
    result + a chunk)."""
    out = np.empty((len(rows), p, *array.shape[2:]), array.dtype)
    step = int(array.chunks[0])
    for start in range(0, int(array.shape[0]), step):
        lo, hi = np.searchsorted(rows, [start, start + step])
        if hi > lo:
            out[lo:hi] = np.asarray(array[start:start + step, :p])[rows[lo:hi] - start]
    return out


class BatchOrder:
    """Which rows (positions into SplitData) form batch `step` (drop-last epochs)."""

    def __init__(self, data: SplitData, batch_size: int, seed: int,
                 buffer_chunks: int = 64) -> None:
        if len(data) < 1:
            raise ValueError("no samples to train on")
        self.n = len(data)
        self.batch_size = min(batch_size, self.n)
        self.seed = seed
        chunk = data.map_chunk_rows
        self.chunk_of = data.rows // chunk                        # (n,) chunk of each row
        self.num_chunks = int(self.chunk_of.max()) + 1
        self.buffer_chunks = max(1, buffer_chunks)  # the same order in memory or streamed
        self.steps_per_epoch = self.n // self.batch_size
        self._epoch: tuple[int, np.ndarray] | None = None

    def epoch_order(self, epoch: int) -> np.ndarray:
        """(n,) positions in the order of `epoch`."""
        if self._epoch is not None and self._epoch[0] == epoch:
            return self._epoch[1]
        rng = np.random.default_rng([self.seed, epoch])
        chunks = rng.permutation(self.num_chunks)
        rank = np.empty(self.num_chunks, np.int64)
        rank[chunks] = np.arange(self.num_chunks) // self.buffer_chunks   # group of each chunk
        group = rank[self.chunk_of]
        parts = []
        for g in range(int(group.max()) + 1):
            members = np.flatnonzero(group == g)
            parts.append(rng.permutation(members))
        order = np.concatenate(parts)
        self._epoch = (epoch, order)
        return order

    def batch(self, step: int) -> np.ndarray:
        """(batch_size,) positions of batch `step` (0-based), sorted within the batch by
        store row so that streamed chunks are read in order."""
        epoch, k = divmod(step, self.steps_per_epoch)
        pos = self.epoch_order(epoch)[k * self.batch_size:(k + 1) * self.batch_size]
        return np.sort(pos)


class MapReader:
    """map / map_valid for positions of a SplitData, from memory or by whole chunks."""

    def __init__(self, data: SplitData, cache_chunks: int = 128) -> None:
        self.data = data
        self.cache_chunks = cache_chunks
        self._cache: dict[int, tuple[np.ndarray, np.ndarray]] = {}

    def _chunk(self, c: int) -> tuple[np.ndarray, np.ndarray]:
        if c not in self._cache:
            if len(self._cache) >= self.cache_chunks:
                self._cache.pop(next(iter(self._cache)))
            g, cl = self.data.map_group, self.data.map_chunk_rows
            p = self.data.num_map_polylines or g["map"].shape[1]
            self._cache[c] = (np.asarray(g["map"][c * cl:(c + 1) * cl, :p]),
                              np.asarray(g["map_valid"][c * cl:(c + 1) * cl, :p]))
        return self._cache[c]

    def read(self, positions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if self.data.map_in_memory is not None:
            m, v = self.data.map_in_memory
            return m[positions], v[positions]
        rows = self.data.rows[positions]
        cl = self.data.map_chunk_rows
        out = [self._chunk(int(r // cl)) for r in rows]
        return (np.stack([o[0][r % cl] for o, r in zip(out, rows)]),
                np.stack([o[1][r % cl] for o, r in zip(out, rows)]))


def batch_arrays(data: SplitData, positions: np.ndarray, reader: MapReader
                 ) -> dict[str, np.ndarray]:
    """Store-named arrays (SCENE_ARRAYS + future, future_valid, z_norm) of `positions`."""
    out = {n: a[positions] for n, a in data.small.items()}
    out["map"], out["map_valid"] = reader.read(positions)
    out["z_norm"] = data.z[positions]
    return out
