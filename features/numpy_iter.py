"""Seeded, shuffled, batched numpy iteration over a sample store, with neither torch nor TF.

    from features.numpy_iter import batches
    for batch in batches("artifacts/features/<fp>/samples.zarr", "training", batch_size=256,
                         seed=0):
        batch["future"]            # (256, 80, 2) float32, ego frame
        jax.device_put(batch)      # a JAX user's step: the batch is a dict of numpy arrays

Items carry the names, per-sample shapes and dtypes of the store (``features.schema``: float32
features, bool masks), exactly what :class:`features.dataset.SampleDataset` returns as
tensors, plus ``index`` (int64, the sample's row in the split). ``features.tf_data`` wraps the
same iterator in a ``tf.data.Dataset``.

Streaming. The unit read is a *block*: one store chunk of the array with the shortest chunks
among those read (the map, at ~96 samples per 4 MiB chunk). An epoch's order is a function of
(seed, epoch) only: the blocks are permuted, taken ``buffer_blocks`` at a time, and the rows of
each group are shuffled together; batches run on across groups, so only the epoch's last batch
can be short. Arrays chunked like the block are read block by block (at most ``buffer_blocks``
of their chunks in memory, plus the batch being assembled). Arrays with longer chunks (the
small per-sample arrays: ego history, agents, goals, future, masks, together about 2.2 KB per
sample) keep every chunk they have decoded, so each of their chunks is decompressed once per
iterator, when ``resident_bytes`` allows it (default 1 GiB per array); an array larger than
that keeps only its last 4 decoded chunks. Without shuffling, blocks are read in store order.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import zarr

from features.schema import SAMPLE_ARRAY_NAMES

STORE_DIR = "samples.zarr"
INDEX_NAME = "index"


def split_group_path(store_path: str | Path, split: str | None) -> Path | str:
    """The Zarr group of one split.

    `store_path` is a features artifact folder (holding ``samples.zarr``), a ``samples.zarr``
    folder, or (with ``split=None``) the split's group itself; or the fsspec URL of one of
    those (a pushed artifact read in place, e.g. ``s3://bucket/store/features/<fp>``), for
    which a URL is returned.
    """
    from womd_curation import storage

    if storage.is_url(store_path):
        url = str(store_path).rstrip("/")
        fs, root = storage.filesystem(url)
        if fs.exists(f"{root}/{STORE_DIR}/zarr.json"):
            url = storage.join(url, STORE_DIR)
        if split is not None:
            url = storage.join(url, split)
        if not fs.exists(storage.filesystem(url)[1] + "/zarr.json"):
            raise FileNotFoundError(f"no sample-store split group at {storage.redact(url)}")
        return url
    path = Path(store_path)
    if (path / STORE_DIR).is_dir():
        path = path / STORE_DIR
    if split is not None:
        path = path / split
    if not (path / "zarr.json").is_file():
        where = f"{store_path!s}" + (f" (split {split!r})" if split else "")
        raise FileNotFoundError(f"no sample-store split group at {path} from {where}")
    return path


@dataclass(frozen=True)
class ArrayInfo:
    """One array of the split: per-sample shape, dtype, rows per store chunk."""

    name: str
    shape: tuple[int, ...]
    dtype: np.dtype
    chunk_rows: int


class SplitReader:
    """Rows of a split's arrays, block by block (see the module docstring)."""

    def __init__(self, group_path: str | Path, names: Sequence[str] | None = None,
                 resident_bytes: int = 1 << 30) -> None:
        self.group_path = group_path  # a folder, or an fsspec URL (read in place)
        group = zarr.open_group(str(group_path), mode="r")
        present = set(group.array_keys())
        if names is None:
            known = [n for n in SAMPLE_ARRAY_NAMES if n in present]
            names = known + sorted(present - set(known))
        missing = [n for n in names if n not in present]
        if missing:
            raise KeyError(f"{missing[0]}: no such array in the sample store")
        self.names = tuple(names)
        self._arrays = {n: group[n] for n in self.names}
        lengths = {n: int(a.shape[0]) for n, a in self._arrays.items()}
        if len(set(lengths.values())) > 1:
            raise ValueError(f"sample store arrays disagree on the number of samples: {lengths}")
        self.num_samples = next(iter(lengths.values()), 0)
        self.info = {n: ArrayInfo(n, tuple(int(s) for s in a.shape[1:]), np.dtype(a.dtype),
                                  max(1, int(a.chunks[0]))) for n, a in self._arrays.items()}
        self.block_rows = min((i.chunk_rows for i in self.info.values()), default=1)
        self.num_blocks = -(-self.num_samples // self.block_rows)
        self._resident = {n: int(np.prod((self.num_samples, *i.shape), dtype=np.int64))
                          * i.dtype.itemsize <= resident_bytes for n, i in self.info.items()}
        self._chunks: dict[str, OrderedDict[int, np.ndarray]] = {n: OrderedDict()
                                                                 for n in self.names}

    def block_range(self, block: int) -> tuple[int, int]:
        lo = block * self.block_rows
        return lo, min(lo + self.block_rows, self.num_samples)

    def _chunk(self, name: str, c: int) -> np.ndarray:
        cache = self._chunks[name]
        if c in cache:
            cache.move_to_end(c)
            return cache[c]
        cl = self.info[name].chunk_rows
        data = np.asarray(self._arrays[name][c * cl:min((c + 1) * cl, self.num_samples)])
        cache[c] = data
        if not self._resident[name] and len(cache) > 4:
            cache.popitem(last=False)
        return data

    def read_block(self, name: str, block: int) -> np.ndarray:
        """Rows of `block` of one array: (rows, *shape), the stored dtype."""
        lo, hi = self.block_range(block)
        info = self.info[name]
        if info.chunk_rows == self.block_rows:
            return np.asarray(self._arrays[name][lo:hi])
        cl = info.chunk_rows
        parts = []
        for c in range(lo // cl, (hi - 1) // cl + 1):
            chunk = self._chunk(name, c)
            parts.append(chunk[max(lo, c * cl) - c * cl:min(hi, (c + 1) * cl) - c * cl])
        return parts[0] if len(parts) == 1 else np.concatenate(parts)


def epoch_blocks(num_blocks: int, seed: int, epoch: int, shuffle: bool,
                 num_shards: int = 1, shard_index: int = 0) -> np.ndarray:
    """The blocks of one epoch, in reading order (this shard's share: every num_shards-th)."""
    if shuffle:
        order = np.random.default_rng([seed, epoch]).permutation(num_blocks)
    else:
        order = np.arange(num_blocks)
    return order[shard_index::num_shards]


def _iter_groups(reader: SplitReader, blocks: np.ndarray, buffer_blocks: int,
                 rng: np.random.Generator | None, with_index: bool
                 ) -> Iterator[dict[str, np.ndarray]]:
    """Groups of `buffer_blocks` blocks: their rows, shuffled together when rng is given."""
    for start in range(0, len(blocks), buffer_blocks):
        group = [int(b) for b in blocks[start:start + buffer_blocks]]
        cols = {n: np.concatenate([reader.read_block(n, b) for b in group])
                for n in reader.names}
        if with_index:
            cols[INDEX_NAME] = np.concatenate([np.arange(*reader.block_range(b), dtype=np.int64)
                                               for b in group])
        if rng is not None:
            perm = rng.permutation(len(next(iter(cols.values()))))
            cols = {n: a[perm] for n, a in cols.items()}
        yield cols


def batches(store_path: str | Path, split: str | None = None, batch_size: int | None = 32,
            *, names: Sequence[str] | None = None, shuffle: bool = True, seed: int = 0,
            epoch: int = 0, num_epochs: int | None = 1, drop_remainder: bool = False,
            buffer_blocks: int = 16, return_index: bool = True, num_shards: int = 1,
            shard_index: int = 0, resident_bytes: int = 1 << 30
            ) -> Iterator[dict[str, np.ndarray]]:
    """Batches of a sample-store split as dicts name -> numpy array (B, *per-sample shape).

    Args:
        store_path, split: see :func:`split_group_path`.
        batch_size: samples per batch; None yields single samples (name -> per-sample array).
        names: the arrays to read (default: every array of the group, schema order).
        shuffle: permute blocks and rows (module docstring); False reads in store order.
        seed, epoch: the order of epoch e is a function of (seed, e) only.
        num_epochs: epochs to run, starting at `epoch` (None: forever); each reshuffles.
        drop_remainder: drop the short last batch of each epoch.
        buffer_blocks: blocks whose rows are shuffled together (memory: that many chunks of
            each streamed array; more blocks, a more thorough shuffle).
        return_index: add "index" (int64, each sample's row in the split).
        num_shards, shard_index: read only every num_shards-th block of each epoch's order,
            from shard_index (data-parallel hosts: disjoint shares, together the whole split).
        resident_bytes: arrays up to this size keep every chunk they decoded (see above).
    """
    if batch_size is not None and batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    if buffer_blocks < 1:
        raise ValueError(f"buffer_blocks must be >= 1, got {buffer_blocks}")
    if not 0 <= shard_index < num_shards:
        raise ValueError(f"shard_index must be in [0, {num_shards}), got {shard_index}")
    reader = SplitReader(split_group_path(store_path, split), names, resident_bytes)
    e = epoch
    while num_epochs is None or e < epoch + num_epochs:
        blocks = epoch_blocks(reader.num_blocks, seed, e, shuffle, num_shards, shard_index)
        rng = np.random.default_rng([seed, e, 1]) if shuffle else None
        groups = _iter_groups(reader, blocks, buffer_blocks, rng, return_index)
        if batch_size is None:
            for cols in groups:
                for i in range(len(next(iter(cols.values())))):
                    yield {n: a[i] for n, a in cols.items()}
        else:
            yield from _rebatch(groups, batch_size, drop_remainder)
        e += 1


def _rebatch(groups: Iterator[dict[str, np.ndarray]], batch_size: int, drop_remainder: bool
             ) -> Iterator[dict[str, np.ndarray]]:
    """Fixed-size batches from variable-size groups of rows (batches span groups)."""
    pending: list[dict[str, np.ndarray]] = []
    have = 0
    for cols in groups:
        n = len(next(iter(cols.values())))
        pos = 0
        while pos < n:
            take = min(batch_size - have, n - pos)
            pending.append({k: a[pos:pos + take] for k, a in cols.items()})
            have += take
            pos += take
            if have == batch_size:
                yield _concat(pending)
                pending, have = [], 0
    if pending and not drop_remainder:
        yield _concat(pending)


def _concat(parts: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    if len(parts) == 1:
        return {k: np.ascontiguousarray(a) for k, a in parts[0].items()}
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def element_spec(store_path: str | Path, split: str | None = None,
                 names: Sequence[str] | None = None, return_index: bool = True
                 ) -> dict[str, tuple[tuple[int, ...], np.dtype]]:
    """name -> (per-sample shape, dtype) of the items :func:`batches` yields."""
    reader = SplitReader(split_group_path(store_path, split), names)
    spec = {n: (i.shape, i.dtype) for n, i in reader.info.items()}
    if return_index:
        spec[INDEX_NAME] = ((), np.dtype(np.int64))
    return spec


def num_samples(store_path: str | Path, split: str | None = None) -> int:
    """Samples in a split."""
    return SplitReader(split_group_path(store_path, split)).num_samples
