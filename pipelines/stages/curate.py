"""`pipelines run curate`: raw shards -> curation report (Parquet, one row per record x ego).

Rows = records read, always: a kept or rejected scenario has one row per candidate ego (one
for ego = "sdc"), a record with no candidate has one row with reason `no_candidate_ego`, and
with `--on-error skip` a corrupt record has one row with reason `corrupt: ...`.
"""

from __future__ import annotations

import io
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from pipelines.artifacts import ArtifactWriter, Manifest
from pipelines.config import ConfigError
from pipelines.execution import input_hasher, run_tasks, start_local_workers
from pipelines.stages.base import RunContext, StageError, build_artifact
from womd_curation import storage
from womd_curation.curation import CurationConfig, curate_scenario
from womd_curation.decode import DecodeTally, decode_scenario
from womd_curation.decode import warm_up as _warm_decoder
from womd_curation.errors import DecodeError, ShardError
from womd_curation.sources import SPLITS, find_split_shards, find_url_split_shards
from womd_curation.tfrecord import read_records

STAGE = "curate"
SCHEMA_VERSION = 1
REPORT_FILE = "curation.parquet"
# Schema metadata of a shard's partial table: its records the reference decoder read.
REFERENCE_KEY = b"reference_path_records"

SCHEMA = pa.schema([
    ("split", pa.string()),
    ("shard", pa.string()),
    ("record_index", pa.int64()),
    ("byte_offset", pa.int64()),
    ("scenario_id", pa.string()),
    ("ego_track_index", pa.int32()),
    ("ego_object_id", pa.int64()),
    ("ego_object_type", pa.int8()),
    ("num_tracks", pa.int32()),
    ("num_map_features", pa.int32()),
    ("ego_num_valid", pa.int32()),
    ("ego_valid_at_current", pa.bool_()),
    ("ego_displacement_m", pa.float64()),
    ("ego_path_length_m", pa.float64()),
    ("max_consecutive_invalid", pa.int32()),
    ("kept", pa.bool_()),
    ("reject_reason", pa.string()),
])


@dataclass(frozen=True)
class ShardTask:
    """One shard to curate: its split, its path relative to the input root, its real path."""

    split: str
    shard: str
    path: str


def curate_shard(task: ShardTask, config: dict, on_error: str) -> pa.Table:
    """The report rows of one shard, in record order (a Dask task: pure, picklable); the
    number of records that took the reference decoder is the table's REFERENCE_KEY metadata."""
    cfg = CurationConfig(**config)
    tally = DecodeTally()
    rows: list[dict] = []
    for raw in read_records(task.path, skip_corrupt=on_error == "skip"):
        where = {"split": task.split, "shard": task.shard, "record_index": raw.index,
                 "byte_offset": raw.offset}
        if raw.error is not None:
            rows.append(where | _corrupt(raw.error.cause))
            continue
        try:
            scenario = decode_scenario(raw.data, path=task.path, offset=raw.offset,
                                       record_index=raw.index, with_map=False, tally=tally)
        except DecodeError as e:
            if on_error != "skip":
                raise
            rows.append(where | _corrupt(e.cause))
            continue
        rows.extend(where | row for row in curate_scenario(scenario, cfg))
    return pa.Table.from_pylist(rows, schema=SCHEMA.with_metadata(
        {REFERENCE_KEY: str(tally.reference).encode()}))


def reference_path_records(table: pa.Table) -> int:
    """Records of a partial table that took the reference decoder (0 for older partials)."""
    return int((table.schema.metadata or {}).get(REFERENCE_KEY, b"0"))


def _corrupt(cause: str) -> dict:
    return {"kept": False, "reject_reason": f"corrupt: {cause}"}


def _split_order(split: str) -> tuple[int, str]:
    return (SPLITS.index(split) if split in SPLITS else len(SPLITS), split)


def plan_tasks(input_spec: str, split: str | None) -> tuple[Path | str, list[ShardTask]]:
    """The input root and the shard tasks, in the report's order (split, then path); for an
    object-store URL the root is a URL (only the listing is read)."""
    if storage.is_url(input_spec):
        root_url, groups = find_url_split_shards(input_spec, split)
        return root_url, [ShardTask(name, u[len(root_url) + 1:], u)
                          for name in sorted(groups, key=_split_order) for u in groups[name]]
    input_spec = storage.local_path(input_spec)
    groups = find_split_shards(input_spec, split)
    spec = Path(input_spec)
    root = spec if spec.is_dir() else next(iter(groups.values()))[0].parent
    tasks = [ShardTask(name, Path(p).resolve().relative_to(root.resolve()).as_posix(), str(p))
             for name in sorted(groups, key=_split_order) for p in groups[name]]
    return root, tasks


def ipc_bytes(table: pa.Table) -> bytes:
    sink = io.BytesIO()
    with pa.ipc.new_file(sink, table.schema) as w:
        w.write_table(table)
    return sink.getvalue()


def read_ipc(data: bytes) -> pa.Table:
    return pa.ipc.open_file(pa.BufferReader(data)).read_all()


def _counts(table: pa.Table) -> dict:
    reasons = Counter(r for r in table.column("reject_reason").to_pylist() if r is not None)
    corrupt = sum(n for r, n in reasons.items() if r.startswith("corrupt"))
    by_reason = {r: n for r, n in sorted(reasons.items()) if not r.startswith("corrupt")}
    records = len({(s, i) for s, i in zip(table.column("shard").to_pylist(),
                                          table.column("record_index").to_pylist())})
    kept = table.column("kept").to_pylist()
    splits = Counter(s for s, k in zip(table.column("split").to_pylist(), kept) if k)
    return {"records": records, "rows": table.num_rows, "kept": sum(kept),
            "rejected": table.num_rows - sum(kept) - corrupt, "corrupt": corrupt,
            "rejected_by_reason": by_reason, "kept_by_split": dict(sorted(splits.items()))}


def warm_up() -> None:
    """Load what a task runs compiled (the decoder): the forkserver of the local workers
    runs it (`pipelines.worker_warm`)."""
    _warm_decoder()


def check_config(config: dict) -> CurationConfig:
    """The [curate] section as a CurationConfig; ConfigError (exit 2) naming the key."""
    try:
        return CurationConfig(**config)
    except (TypeError, ValueError) as e:
        raise ConfigError(f"curate: {e}") from None


def run(ctx: RunContext) -> tuple[Manifest, bool]:
    if not ctx.input:
        raise StageError("curate needs --input PATH (a shard, a folder of shards or a glob)")
    config = ctx.section(STAGE)
    check_config(config)
    root, tasks = plan_tasks(ctx.input, ctx.split)
    start_local_workers(ctx.execution, len(tasks))  # beside the hashing below
    shards = ctx.store.describe_inputs([t.path for t in tasks], base=root, hasher=input_hasher(
        ctx.execution, remote=isinstance(root, str)))
    by_path = {s["path"]: s for s in shards}
    inputs = {"shards": [by_path[t.shard] | {"split": t.split} for t in tasks]}
    keys = [f"{i:06d}" for i in range(len(tasks))]

    def build(writer: ArtifactWriter) -> dict:
        def commit(key: str, table: pa.Table) -> int:
            writer.write_partial_bytes(key, ipc_bytes(table))
            return table.num_rows

        run_tasks(STAGE, curate_shard, tasks, keys, writer.has_partial, commit, ctx.execution,
                  config=config, on_error=ctx.on_error)
        parts = [read_ipc(writer.read_partial_bytes(k)) for k in keys]
        slow = sum(reference_path_records(p) for p in parts)
        table = pa.concat_tables([p.replace_schema_metadata(None) for p in parts])
        _fail_on_corrupt(ctx, table, tasks)  # partials resumed from a --on-error skip run
        pq.write_table(table, writer.out_dir / REPORT_FILE, compression="zstd")
        return _counts(table) | {"reference_path_records": slow}

    manifest, hit = build_artifact(ctx, STAGE, SCHEMA_VERSION, config, inputs, build,
                                   extra={"input_root": root if isinstance(root, str)
                                          else str(root.resolve()),
                                          "on_error": ctx.on_error})
    if hit and manifest.counts.get("corrupt"):  # built by a --on-error skip run
        _fail_on_corrupt(ctx, pq.read_table(ctx.store.path(STAGE, manifest.fingerprint)
                                            / REPORT_FILE), tasks)
    return manifest, hit


def _fail_on_corrupt(ctx: RunContext, table: pa.Table, tasks: list[ShardTask]) -> None:
    """With --on-error fail, a corrupt row (from partials or an artifact made with skip) is the
    error a fresh run would have stopped at: the first one, in report order."""
    if ctx.on_error != "fail":
        return
    reasons = table.column("reject_reason").to_pylist()
    first = next((i for i, r in enumerate(reasons) if r and r.startswith("corrupt: ")), None)
    if first is None:
        return
    row = table.slice(first, 1).to_pylist()[0]
    path = next(t.path for t in tasks if (t.split, t.shard) == (row["split"], row["shard"]))
    raise ShardError(path, f"{reasons[first].removeprefix('corrupt: ')} (recorded by an "
                     f"earlier --on-error skip run, which that option accepts)",
                     row["byte_offset"], row["record_index"])


__all__ = ["REPORT_FILE", "SCHEMA", "STAGE", "ShardTask", "check_config",
           "curate_shard", "run", "warm_up"]
