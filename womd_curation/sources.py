"""Finding shards and iterating the scenarios in them."""

from __future__ import annotations

import glob
import os
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

from womd_curation.decode import decode_scenario
from womd_curation.errors import NoShardsError, ShardError
from womd_curation.scenario import Scenario
from womd_curation.tfrecord import read_records

# WOMD names shards `training.tfrecord-00000-of-01000`; plain `*.tfrecord` files and GZIP
# shards (`*.tfrecord.gz`, `*.tfrecord-...gz`) are shards too.
SHARD_PATTERN = "*.tfrecord*"
WOMD_SPLITS = ("training", "validation", "testing")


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

    Raises:
        NoShardsError: nothing matches.
    """
    spec = str(spec)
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

    A folder whose subfolders are WOMD splits (`training/`, `validation/`, `testing/`) gives
    one entry per split present; anything else is one split, named by `split` or else by
    the folder (or the shard's folder) it is in.
    """
    path = Path(spec)
    if path.is_dir() and split is None:
        subsplits = {s: path / s for s in WOMD_SPLITS if (path / s).is_dir()}
        if subsplits:
            return {s: find_shards(p) for s, p in subsplits.items()}
    shards = find_shards(spec)
    if split is None:
        split = (path if path.is_dir() else shards[0].parent).resolve().name or "default"
    return {split: shards}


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


__all__ = ["ScenarioRecord", "ShardError", "find_shards", "find_split_shards", "iter_shard",
           "iter_scenarios"]
