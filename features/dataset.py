"""Reading a sample store: a PyTorch Dataset over a Zarr v3 group, and a whole-split loader.

The store is a Zarr group with one array per sample-array name (``features.schema``), each
(N, *per-sample shape), chunked along N. :class:`SampleDataset` opens the group lazily in the
process that reads it (re-opened after a fork: DataLoader workers each get their own handle)
and keeps the chunk that item i falls in, per array, so reading items in order decompresses
every chunk once. Random access touches one chunk per array and item: for shuffled training
of a split that fits in memory, use :func:`load_split` (or a sampler that shuffles chunks,
then items within a chunk).

Every reader here takes a local folder or the fsspec URL of a pushed artifact's split group
(``s3://bucket/store/features/<fp>/samples.zarr/training``): the chunks are then fetched by
zarr's FsspecStore on demand, read-only, with the same one-chunk-per-array cache.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
import zarr
from torch.utils.data import Dataset

from features.schema import SAMPLE_ARRAY_NAMES


def _open(path: str | Path) -> zarr.Group:
    """A split group, read-only: a folder, or an fsspec URL (``s3://``, ``gs://``, ...) of a
    pushed artifact's group, read in place through zarr's FsspecStore (credentials and
    endpoint from the filesystem library's environment, as for ``--input``)."""
    return zarr.open_group(str(path), mode="r")


def scan_table(path: str | Path, storage_options: dict[str, Any] | None = None):
    """A Parquet table of an artifact (``index.parquet``, ``curation.parquet``,
    ``results.parquet``) as a polars LazyFrame, from a path or an object-store URL (polars'
    own reader; ``storage_options`` as polars takes them, default: its environment)."""
    import polars as pl

    return pl.scan_parquet(str(path), storage_options=storage_options)


def _names(group: zarr.Group, names: Sequence[str] | None) -> tuple[str, ...]:
    present = set(group.array_keys())
    if names is None:
        known = [n for n in SAMPLE_ARRAY_NAMES if n in present]
        return tuple(known + sorted(present - set(known)))
    missing = [n for n in names if n not in present]
    if missing:
        raise KeyError(f"{missing[0]}: no such array in the sample store")
    return tuple(names)


def _length(group: zarr.Group, names: Sequence[str]) -> int:
    lengths = {n: int(group[n].shape[0]) for n in names}
    if len(set(lengths.values())) > 1:
        raise ValueError(f"sample store arrays disagree on the number of samples: {lengths}")
    return next(iter(lengths.values()), 0)


def load_split(group_path: str | Path, names: Sequence[str] | None = None
               ) -> dict[str, np.ndarray]:
    """Every array of a sample store (or those in `names`) read into memory.

    Returns:
        name -> (N, *per-sample shape) numpy array with the stored dtype.
    """
    group = _open(group_path)
    names = _names(group, names)
    _length(group, names)
    return {n: np.asarray(group[n][...]) for n in names}


class SampleDataset(Dataset):
    """Item i of a sample store as a dict name -> tensor (float32 features, bool masks).

    Args:
        group_path: the Zarr group of the sample store.
        names: the arrays to return (default: every array of the group, schema order).
        transform: optional function applied to each item dict.
        return_index: add "index" (int64 scalar tensor, the item's position in the store).
    """

    def __init__(self, group_path: str | Path, names: Sequence[str] | None = None,
                 transform: Callable[[dict[str, torch.Tensor]], Any] | None = None,
                 return_index: bool = True) -> None:
        self.group_path = str(group_path)
        self.transform = transform
        self.return_index = return_index
        group = _open(self.group_path)
        self.names = _names(group, names)
        self._len = _length(group, self.names)
        self._reset()

    def _reset(self) -> None:
        self._pid: int | None = None
        self._arrays: dict[str, zarr.Array] = {}
        self._chunk_len: dict[str, int] = {}
        self._cache: dict[str, tuple[int, np.ndarray]] = {}

    def _ensure_open(self) -> None:
        pid = os.getpid()
        if self._pid == pid:
            return
        self._reset()
        group = _open(self.group_path)
        self._arrays = {n: group[n] for n in self.names}
        self._chunk_len = {n: max(1, int(a.chunks[0])) for n, a in self._arrays.items()}
        self._pid = pid

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        for k in ("_pid", "_arrays", "_chunk_len", "_cache"):
            state.pop(k, None)
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._reset()

    def __len__(self) -> int:
        return self._len

    def _row(self, name: str, i: int) -> np.ndarray:
        cl = self._chunk_len[name]
        c = i // cl
        cached = self._cache.get(name)
        if cached is None or cached[0] != c:
            arr = self._arrays[name]
            cached = (c, np.asarray(arr[c * cl:min((c + 1) * cl, self._len)]))
            self._cache[name] = cached
        return cached[1][i - c * cl]

    def __getitem__(self, i: int) -> Any:
        i = int(i)
        if i < 0:
            i += self._len
        if not 0 <= i < self._len:
            raise IndexError(f"sample {i} out of range (0..{self._len - 1})")
        self._ensure_open()
        item: dict[str, torch.Tensor] = {n: torch.from_numpy(np.array(self._row(n, i)))
                                         for n in self.names}
        if self.return_index:
            item["index"] = torch.tensor(i, dtype=torch.int64)
        return self.transform(item) if self.transform is not None else item
