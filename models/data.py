"""Training data from the sample store and the latents: a chunk-aware, step-addressable batch
source, and the input pipeline that turns a step into this process's tensors.

The order of an epoch is a function of (seed, epoch) only: the store's chunks are permuted,
taken `buffer_chunks` at a time, and the selected rows of each group are shuffled. Batch
`step` is therefore known without replaying earlier steps, which makes a resumed run read
exactly the batches of an uninterrupted one, and lets every torch.distributed rank take its
contiguous slice of the same global batch (:class:`InputPipeline`).

Memory: the small per-sample arrays (ego history, agents, goals, future, latents, the map's
validity mask; about 2.2 KB per sample with 16 agents) are held in memory for the whole
split, about 0.5 GB for WOMD's ~230k training samples. The map (43.5 KB per sample at 64
polylines x 10 points, 10 GB for WOMD) is held in memory when the split's map fits
`memory_limit_bytes` (the train stage: a share of the available memory, divided by the
processes of the node: :func:`map_memory_budget`), else streamed: only the chunks of the
current and the next group are in memory (2 x buffer_chunks chunks, each at most 4 MiB).
"""

from __future__ import annotations

import os
import shutil
import tempfile
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, replace

import numpy as np
import torch
import zarr
from torch import Tensor

from models.config import ModelConfig
from models.draws import shard_slices
from models.inputs import SCENE_ARRAYS, scene_batch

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
        map_valid: (n, P) bool, always in memory (every rank needs the global batch's
            used map slots).
        map_spilled: map_in_memory's map is a np.memmap of an uncompressed local spill file
            (read through the page cache), not process memory.
    """

    small: dict[str, np.ndarray]
    z: np.ndarray
    rows: np.ndarray
    map_group: zarr.Group
    map_in_memory: tuple[np.ndarray, np.ndarray] | None
    num_map_polylines: int
    map_valid: np.ndarray
    map_spilled: bool = False

    def __len__(self) -> int:
        return len(self.rows)

    @property
    def map_chunk_rows(self) -> int:
        return int(self.map_group["map"].chunks[0])


DEFAULT_MAP_MEMORY_SHARE = 0.5


def map_memory_budget(share: float = DEFAULT_MAP_MEMORY_SHARE, processes: int = 1) -> int:
    """Bytes of map one process may hold in memory: `share` of the memory available now
    (psutil), divided by the training processes of this machine."""
    import psutil
    return int(share * psutil.virtual_memory().available / max(1, processes))


def load_split_data(group: zarr.Group, z_norm: np.ndarray, select: np.ndarray,
                    num_map_polylines: int = 0, memory_limit_bytes: int | None = None,
                    spill_dir: str | os.PathLike | None = None) -> SplitData:
    """The rows where `select` (N,) is true of a store split, with their latents (N, 16).

    The map is held in memory when it fits `memory_limit_bytes` (None: map_memory_budget());
    else, with `spill_dir`, decompressed once into an unlinked uncompressed file there (a
    np.memmap, read through the page cache; removed by the OS when the process ends, even
    on kill -9) when the disk has room; else streamed by compressed chunks (MapReader)."""
    rows = np.flatnonzero(select)
    small = {n: np.asarray(group[n][...])[rows] for n in SMALL_ARRAYS}
    m = group["map"]
    p = num_map_polylines or m.shape[1]
    shape = (len(rows), p, *m.shape[2:])
    nbytes = int(np.prod(shape, dtype=np.int64)) * m.dtype.itemsize
    limit = map_memory_budget() if memory_limit_bytes is None else memory_limit_bytes
    map_valid = gather_rows(group["map_valid"], rows, p)
    in_memory, spilled = None, False
    if nbytes <= limit:
        in_memory = (gather_rows(m, rows, p), map_valid)
    elif spill_dir is not None and nbytes > 0 and _has_room(spill_dir, nbytes):
        with tempfile.TemporaryFile(dir=spill_dir, prefix="map-spill-") as f:
            f.truncate(nbytes)
            spill = np.memmap(f, dtype=m.dtype, mode="r+", shape=shape)
        in_memory, spilled = (gather_rows(m, rows, p, out=spill), map_valid), True
    return SplitData(small, np.asarray(z_norm, np.float32)[rows], rows, group, in_memory,
                     num_map_polylines, map_valid, spilled)


def _has_room(directory: str | os.PathLike, nbytes: int) -> bool:
    """Whether `directory` has nbytes free with 10% to spare."""
    try:
        return shutil.disk_usage(directory).free > 1.1 * nbytes
    except OSError:
        return False


def gather_rows(array: zarr.Array, rows: np.ndarray, p: int, out: np.ndarray | None = None
                ) -> np.ndarray:
    """array[rows, :p] for sorted `rows`, read one store chunk at a time (peak memory: the
    result + a chunk), into `out` when given (e.g. a np.memmap)."""
    if out is None:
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
    """map / map_valid for positions of a SplitData, from memory or by whole chunks (the
    `cache_chunks` most recently decoded ones are kept; the chunks a read misses are decoded
    by `threads` threads at once: Blosc releases the GIL)."""

    def __init__(self, data: SplitData, cache_chunks: int = 128, threads: int | None = None
                 ) -> None:
        self.data = data
        self.cache_chunks = cache_chunks
        self._cache: dict[int, np.ndarray] = {}
        self._array = data.map_group["map"]                  # one handle (opening costs ms)
        self._chunk_rows = int(self._array.chunks[0])
        self._p = data.num_map_polylines or int(self._array.shape[1])
        self.threads = threads or min(4, os.cpu_count() or 1)
        self._pool: ThreadPoolExecutor | None = None

    def _decode(self, c: int) -> np.ndarray:
        cl = self._chunk_rows
        return np.asarray(self._array[c * cl:(c + 1) * cl, :self._p])

    def _chunks(self, chunks: np.ndarray) -> dict[int, np.ndarray]:
        """Chunk index -> decoded map rows, for every index in `chunks` (unique)."""
        missing = [int(c) for c in chunks if int(c) not in self._cache]
        if len(missing) > 1 and self.threads > 1:
            if self._pool is None:
                self._pool = ThreadPoolExecutor(self.threads, thread_name_prefix="map-decode")
            decoded = list(self._pool.map(self._decode, missing))
        else:
            decoded = [self._decode(c) for c in missing]
        for c, a in zip(missing, decoded):
            self._cache[c] = a
        got = {int(c): self._cache[int(c)] for c in chunks}
        while len(self._cache) > max(self.cache_chunks, len(chunks)):
            self._cache.pop(next(iter(self._cache)))         # the oldest first
        return got

    def read(self, positions: np.ndarray, polylines: int | None = None
             ) -> tuple[np.ndarray, np.ndarray]:
        """(map (b, P', K, C), map_valid (b, P')) of `positions`; P' = `polylines` (None: all
        read). Streamed positions are gathered chunk by chunk (vectorised per chunk)."""
        p = self.data.map_valid.shape[1] if polylines is None else polylines
        valid = self.data.map_valid[positions, :p]
        if self.data.map_in_memory is not None:
            return self.data.map_in_memory[0][positions, :p], valid
        rows = self.data.rows[positions]
        cl = self._chunk_rows
        chunks = rows // cl
        unique = np.unique(chunks)
        decoded = self._chunks(unique)
        out = np.empty((len(rows), p, *self._array.shape[2:]), self._array.dtype)
        for c in unique:
            sel = np.flatnonzero(chunks == c)
            out[sel] = decoded[int(c)][rows[sel] - c * cl, :p]
        return out, valid


def batch_arrays(data: SplitData, positions: np.ndarray, reader: MapReader
                 ) -> dict[str, np.ndarray]:
    """Store-named arrays (SCENE_ARRAYS + future, future_valid, z_norm) of `positions`."""
    out = {n: a[positions] for n, a in data.small.items()}
    out["map"], out["map_valid"] = reader.read(positions)
    out["z_norm"] = data.z[positions]
    return out


def used_slots(valid: np.ndarray) -> int:
    """1 + the last entity slot any row of valid (b, E) uses (at least 1)."""
    used = np.flatnonzero(valid.any(axis=0))
    return int(used[-1]) + 1 if len(used) else 1


@dataclass(frozen=True)
class StepBatch:
    """This process's rows [lo, hi) of step `step`'s global batch of `total` rows.

    scene: the scene batch (models.inputs), its agent and map slots trimmed to those the
    global batch uses; target: z_norm (b, 16), future (b, 80, 2), future_valid (b, 80);
    weight: multiplies this process's loss so that the mean over the processes (what DDP's
    gradient average computes) is the global batch's loss.
    """

    step: int
    lo: int
    hi: int
    total: int
    scene: dict[str, Tensor]
    target: dict[str, Tensor]
    weight: float

    def to(self, device: torch.device) -> StepBatch:
        """On `device` (non-blocking copies: the tensors are pinned when bound for CUDA)."""
        def move(d: dict[str, Tensor]) -> dict[str, Tensor]:
            return {k: v.to(device, non_blocking=True) for k, v in d.items()}
        return replace(self, scene=move(self.scene), target=move(self.target))


class InputPipeline:
    """Step -> this rank's StepBatch of the seeded global batch (BatchOrder), on the host.

    Thread-safe for one consumer thread at a time (the prefetch thread)."""

    def __init__(self, data: SplitData, order: BatchOrder, config: ModelConfig,
                 rank: int = 0, world_size: int = 1, pin_memory: bool = False) -> None:
        self.data, self.order, self.cfg = data, order, config
        self.rank, self.world_size, self.pin = rank, world_size, pin_memory
        self.reader = MapReader(data)
        self.slices = shard_slices(order.batch_size, world_size)
        if self.slices[rank][0] == self.slices[rank][1]:
            raise ValueError(f"batch size {order.batch_size} is smaller than the "
                             f"{world_size} processes: rank {rank} would get no samples")

    def host_batch(self, step: int) -> StepBatch:
        pos = self.order.batch(step)
        lo, hi = self.slices[self.rank]
        mine = pos[lo:hi]
        p = self.cfg.num_map_polylines or self.data.map_valid.shape[1]
        n_agents = used_slots(self.data.small["agents_valid"][pos])
        n_map = used_slots(self.data.map_valid[pos, :p])
        arrays = {n: a[mine] for n, a in self.data.small.items()}
        arrays["agents"] = arrays["agents"][:, :n_agents]
        arrays["agents_valid"] = arrays["agents_valid"][:, :n_agents]
        arrays["map"], arrays["map_valid"] = self.reader.read(mine, n_map)
        scene = scene_batch(arrays, slice(None), self.cfg.goal)
        target = {"z_norm": torch.from_numpy(self.data.z[mine]),
                  "future": torch.from_numpy(arrays["future"]),
                  "future_valid": torch.from_numpy(arrays["future_valid"])}
        if self.pin:
            scene = {k: v.pin_memory() for k, v in scene.items()}
            target = {k: v.pin_memory() for k, v in target.items()}
        return StepBatch(step, lo, hi, len(pos), scene, target, self._weight(pos, mine))

    def _weight(self, pos: np.ndarray, mine: np.ndarray) -> float:
        w = self.world_size
        if self.cfg.model == "bc_mlp":   # its loss is a mean over the valid future steps
            fv = self.data.small["future_valid"]
            total = int(fv[pos].sum())
            if total > 0:
                return w * max(int(fv[mine].sum()), 1) / total
        return w * len(mine) / len(pos)
