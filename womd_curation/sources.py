"""Finding shards and iterating the scenarios in them."""

from __future__ import annotations

import glob
import os
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

from womd_curation import storage
from womd_curation.decode import decode_scenario
from womd_curation.errors import NoShardsError, ShardError
from womd_curation.scenario import Scenario
from womd_curation.tfrecord import read_records

# WOMD names shards `training.tfrecord-00000-of-01000`; plain `*.tfrecord` files and GZIP
# shards (`*.tfrecord.gz`, `*.tfrecord-...gz`) are shards too.
SHARD_PATTERN = "*.tfrecord*"
WOMD_SPLITS = ("training", "validation", "testing")
HELDOUT_SPLIT = "heldout"
"""A split scored only for the reported tables, no setting chosen on it: the demo writes one
(synthetic scenarios from another seed); on WOMD, move some validation shards there."""
SPLITS = WOMD_SPLITS + (HELDOUT_SPLIT,)


@dataclass(frozen=True)
class ScenarioRecord:
    """A decoded scenario and where it came from."""

    shard: str
    record_index: int
    byte_offset: int
    scenario: Scenario


def _is_shard(path: Path) -> bool:
    return path.is_file() and ".tfrecord" in path.name and not path.name.startswith((".", "_"))


def find_shards(spec: str | os.PathLike) -> list[Path]:
    """The shards named by a file, a folder (searched recursively) or a glob, sorted.

    An fsspec URL (``s3://``, ``gs://``, ...) gives shard URLs (str) instead of Paths.

    Raises:
        NoShardsError: nothing matches.
    """
    if storage.is_url(spec):
        return [u for v in find_url_split_shards(str(spec))[1].values() for u in v]
    spec = storage.local_path(spec)
    path = Path(spec)
    if path.is_file():
        return [path]
    if path.is_dir():
        shards = sorted(p for p in path.rglob(SHARD_PATTERN) if _is_shard(p))
    elif glob.has_magic(spec):
        shards = sorted(Path(p) for p in glob.glob(spec, recursive=True) if _is_shard(Path(p)))
    elif not path.exists():
        raise NoShardsError(f"{spec}: no such file or folder")
    else:
        shards = []
    if not shards:
        raise NoShardsError(f"{spec}: no TFRecord shards ({SHARD_PATTERN}) found")
    return shards


def find_split_shards(spec: str | os.PathLike, split: str | None = None) -> dict[str, list[Path]]:
    """Shards grouped by split.

    A folder whose subfolders are splits (WOMD's `training/`, `validation/`, `testing/`, and
    `heldout/`) gives one entry per split present; anything else is one split, named by
    `split` or else by the folder (or the shard's folder) it is in. A URL: see :func:`find_url_split_shards`.
    """
    if storage.is_url(spec):
        return find_url_split_shards(str(spec), split)[1]
    spec = storage.local_path(spec)
    path = Path(spec)
    if path.is_dir() and split is None:
        subsplits = {s: path / s for s in SPLITS if (path / s).is_dir()}
        if subsplits:
            return {s: find_shards(p) for s, p in subsplits.items()}
    shards = find_shards(spec)
    if split is None:
        split = (path if path.is_dir() else shards[0].parent).resolve().name or "default"
    return {split: shards}


def _is_shard_name(name: str) -> bool:
    return ".tfrecord" in name and not name.startswith((".", "_"))


def find_url_split_shards(url: str, split: str | None = None) -> tuple[str, dict[str, list[str]]]:
    """The input root URL and the shard URLs by split of an object, a prefix or a glob in
    object storage: the rules of :func:`find_split_shards` (a prefix whose sub-prefixes are
    WOMD splits gives one entry per split present). Only the listing is read.

    Raises:
        NoShardsError: nothing matches, or the listing fails (missing bucket, 403), naming
            the URL.
    """
    objects = storage.list_objects(url)
    base = url.rstrip("/")
    shards = sorted(u for u in objects if _is_shard_name(u.rsplit("/", 1)[-1]))
    name = storage.redact(url)
    if base in objects and not storage.has_magic(base):  # one object
        if not shards:
            raise NoShardsError(f"{name}: not a TFRecord shard ({SHARD_PATTERN})")
        root = base.rsplit("/", 1)[0]
        return root, {split or root.rsplit("/", 1)[-1] or "default": shards}
    if not shards:
        raise NoShardsError(f"{name}: no TFRecord shards ({SHARD_PATTERN}) found")
    if storage.has_magic(base):
        root = shards[0].rsplit("/", 1)[0]
        return root, {split or root.rsplit("/", 1)[-1] or "default": shards}
    if split is None:
        subsplits = {s: [u for u in shards if u.startswith(f"{base}/{s}/")] for s in SPLITS}
        subsplits = {s: v for s, v in subsplits.items() if v}
        if subsplits:
            return base, subsplits
    return base, {split or base.rsplit("/", 1)[-1] or "default": shards}


def iter_shard(shard: str | os.PathLike) -> Iterator[ScenarioRecord]:
    """Decode every record of a shard in order.

    Raises:
        ShardError / DecodeError: naming the shard, record index and byte offset.
    """
    shard = str(shard)
    for raw in read_records(shard):
        yield ScenarioRecord(shard, raw.index, raw.offset,
                             decode_scenario(raw.data, path=shard, offset=raw.offset,
                                             record_index=raw.index))


def iter_scenarios(spec: str | os.PathLike) -> Iterator[ScenarioRecord]:
    """Every scenario of every shard named by `spec` (file, folder or glob), in shard order."""
    for shard in find_shards(spec):
        yield from iter_shard(shard)


__all__ = ["ScenarioRecord", "ShardError", "find_shards", "find_split_shards",
           "find_url_split_shards", "iter_shard",
           "iter_scenarios"]
