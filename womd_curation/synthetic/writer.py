"""Shards and the truth file: `generate_shards` writes a dataset, shard by shard."""

from __future__ import annotations

import os
from dataclasses import fields, replace
from pathlib import Path

from womd_curation.proto import scenario_pb2 as pb
from womd_curation.synthetic.config import (TRUTH_FILE, ScenarioTruth, SyntheticConfig, shard_name,
                                            shard_ranges)
from womd_curation.synthetic.scene import generate_scenario
from womd_curation.tfrecord import write_records


def make_scenario(config: SyntheticConfig, index: int) -> pb.Scenario:
    """Scenario `index` of the dataset described by `config`."""
    return generate_scenario(config, index)[0]


# ---------------------------------------------------------------- shards and truth


def generate_shard(out_dir: str | os.PathLike, config: SyntheticConfig, shard: int
                   ) -> tuple[Path, list[ScenarioTruth]]:
    """Write shard `shard` (atomically) and return its path and its scenarios' truth rows.

    Shards are independent: any order, any process, same bytes.
    """
    if not 0 <= shard < config.num_shards:
        raise ValueError(f"shard must be in [0, {config.num_shards}), not {shard}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rows: list[ScenarioTruth] = []

    def records():
        for index in shard_ranges(config)[shard]:
            scenario, truth = generate_scenario(config, index)
            data = scenario.SerializeToString(deterministic=True)
            rows.append(replace(truth, record_bytes=len(data)))
            yield data

    path = out / shard_name(config, shard)
    write_records(path, records(), gzip_compress=config.compress)
    return path, rows


def write_truth(out_dir: str | os.PathLike, rows: list[ScenarioTruth]) -> Path:
    """The truth sidecar (Parquet, one row per scenario, sorted by scenario_index)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    rows = sorted(rows, key=lambda r: r.scenario_index)
    cols = {f.name: [getattr(r, f.name) for r in rows] for f in fields(ScenarioTruth)}
    types = {f.name: {"int": pa.int64(), "str": pa.string(), "bool": pa.bool_(),
                      "float": pa.float64()}[f.type] for f in fields(ScenarioTruth)}
    table = pa.table({k: pa.array(v, type=types[k]) for k, v in cols.items()})
    path = Path(out_dir) / TRUTH_FILE
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    pq.write_table(table, tmp)
    os.replace(tmp, path)
    return path


def read_truth(path: str | os.PathLike) -> list[ScenarioTruth]:
    """Rows of a truth file (or of the one in directory `path`)."""
    import pyarrow.parquet as pq

    p = Path(path)
    if p.is_dir():
        p = p / TRUTH_FILE
    table = pq.read_table(p)
    names = [f.name for f in fields(ScenarioTruth)]
    return [ScenarioTruth(**{k: row[k] for k in names}) for row in table.to_pylist()]


def generate_shards(out_dir: str | os.PathLike, config: SyntheticConfig) -> list[Path]:
    """Write `config.num_shards` shards and the truth file into `out_dir`; the shard paths."""
    paths, rows = [], []
    for shard in range(config.num_shards):
        path, r = generate_shard(out_dir, config, shard)
        paths.append(path)
        rows += r
    write_truth(out_dir, rows)
    return paths
