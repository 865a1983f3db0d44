"""`pipelines run features`: kept curation rows -> sample store (Zarr) + sample index (Parquet).

Artifact layout::

    samples.zarr/<split>/<array>    one Zarr v3 array per name of features.schema, (N, ...)
    index.parquet                   one row per sample, aligned with the arrays of its split
    CARD.md, card.json              the dataset card (pipelines.card)

Shards are Dask tasks (or run in this process, see `pipelines.execution`); a task reads only
the kept records of its shard, at the byte offsets the curation report holds, and returns its
samples, which the driver keeps as a partial (uncompressed .npz, no pickle) so a killed run
resumes. Assembly streams the partials in (split, shard, record, ego) order into the store, so
peak memory is one shard's samples.
"""

from __future__ import annotations

import io
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import polars as pl
import pyarrow as pa
import pyarrow.parquet as pq
import zarr
from zarr.codecs import BloscCodec

from features.config import FeatureConfig
from features.extract import extract_sample, prepare_scene
from features.schema import SCHEMA_VERSION as SAMPLE_SCHEMA_VERSION
from features.schema import sample_arrays
from features.summary import sample_summary
from features.warm import warm_up as _warm_extraction
from pipelines.artifacts import ArtifactWriter, Manifest
from pipelines.card import card_data, write_card
from pipelines.config import ConfigError
from pipelines.execution import Assembly, run_tasks, start_local_workers
from pipelines.stages import curate
from pipelines.stages.curate import REFERENCE_KEY, ipc_bytes, read_ipc, reference_path_records
from pipelines.stages.base import RunContext, StageError, build_artifact
from womd_curation import storage
from womd_curation.decode import DecodeTally, decode_scenario
from womd_curation.decode import warm_up as _warm_decoder
from womd_curation.errors import ShardError
from womd_curation.framing import RawRecord
from womd_curation.tfrecord import read_records, read_records_at

STAGE = "features"
SCHEMA_VERSION = 3  # 2: the evaluation-only arrays (features.schema); 3: road-edge heights, ends
STORE = "samples.zarr"
INDEX_FILE = "index.parquet"
# Largest uncompressed chunk: a chunk holds a multiple of samples_per_chunk samples.
CHUNK_BYTES = 4 * 2**20
_CODEC = BloscCodec(cname="zstd", clevel=5, shuffle="shuffle")


@dataclass(frozen=True)
class FeatureTask:
    """The kept (record, ego) pairs of one shard, in report order."""

    split: str
    shard: str
    path: str
    records: tuple[int, ...]
    egos: tuple[int, ...]
    offsets: tuple[int, ...] = ()  # byte offsets of `records` (empty: scan the shard)
    scenario_ids: tuple[str, ...] = ()  # the report's scenario_id of each of `records`


def features_shard(task: FeatureTask, config: dict
                   ) -> tuple[dict[str, np.ndarray], list[dict], int]:
    """Samples of one shard: stacked arrays (n, ...), their index rows, and the number of
    records the reference decoder read (a Dask task)."""
    cfg = FeatureConfig.from_mapping(config)
    tally = DecodeTally()
    wanted: dict[int, list[int]] = {}
    for record, ego in zip(task.records, task.egos):
        wanted.setdefault(record, []).append(ego)
    expected = dict(zip(task.records, task.scenario_ids))
    samples, rows = [], []
    for raw in _kept_records(task, wanted):
        scenario = decode_scenario(raw.data, path=task.path, offset=raw.offset,
                                   record_index=raw.index, tally=tally)
        where = f"{task.path} record {raw.index} at byte {raw.offset}"
        expect = expected.get(raw.index, scenario.scenario_id)
        if scenario.scenario_id != expect:  # another record where the report had this one
            raise StageError(f"{where}: scenario {scenario.scenario_id}, the curation report "
                             f"has {expect} (was the shard changed after curation?)")
        try:
            scene = prepare_scene(scenario, cfg, eval_arrays=True)
        except ValueError as e:
            raise StageError(f"{where}: {e}") from None
        for ego in wanted[raw.index]:
            try:
                sample = extract_sample(scenario, ego, cfg, scene)
            except ValueError as e:
                raise StageError(f"{where}: ego track {ego}: {e}") from None
            _check_finite(sample, f"{where}: ego track {ego}")
            samples.append(sample)
            rows.append({"scenario_id": scenario.scenario_id, "shard": task.shard,
                         "record_index": raw.index, "byte_offset": raw.offset,
                         "ego_track_index": ego,
                         "ego_object_id": int(scenario.tracks.object_id[ego])}
                        | sample_summary(sample))
    missing = len(task.records) - len(rows)
    if missing:
        raise StageError(f"{task.path}: {missing} kept records of the curation report are "
                         f"not in the shard (was it changed after curation?)")
    specs = sample_arrays(cfg)
    arrays = {s.name: (np.stack([x[s.name] for x in samples]) if samples
                       else np.zeros((0, *s.shape), s.dtype)) for s in specs}
    return arrays, rows, tally.reference


def features_partial(task: FeatureTask, config: dict) -> tuple[bytes, bytes]:
    """`features_shard` with its result as the two partial files (arrays as .npz, index rows
    as Arrow IPC with the reference-path count in its metadata), made where the task runs:
    the driver receives two compact buffers and only writes them (a Dask task)."""
    arrays, rows, slow = features_shard(task, config)
    table = pa.Table.from_pylist(rows)
    return _npz_bytes(arrays), ipc_bytes(table.replace_schema_metadata(
        {REFERENCE_KEY: str(slow).encode()}))


def _kept_records(task: FeatureTask, wanted: dict[int, list[int]]) -> Iterator[RawRecord]:
    """The kept records of a shard, in record order: a local shard is read only at their
    byte offsets (each CRC-checked); an object is streamed whole, the others skipped."""
    changed = "(a kept record of the curation report: was the shard changed after curation?)"
    if task.offsets and not storage.is_url(task.path):
        where = sorted(dict(zip(task.records, task.offsets)).items())
        try:
            yield from read_records_at(task.path, where)
        except ShardError as e:
            raise StageError(f"{e} {changed}") from None
        return
    # Corrupt records the curation report accounts for (--on-error skip) are stepped over
    # exactly as curation stepped over them, so record indices agree.
    for raw in read_records(task.path, skip_corrupt=True):
        if raw.index not in wanted:
            continue
        if raw.error is not None:
            raise StageError(f"{raw.error} {changed}")
        yield raw


def _check_finite(sample: dict[str, np.ndarray], where: str) -> None:
    """The sample store never holds NaN or inf: a sample with one is an error, not data."""
    for name, a in sample.items():
        if a.dtype.kind == "f" and not np.isfinite(a).all():
            raise StageError(f"{where}: non-finite values in {name!r} (corrupt input that "
                             f"curation did not reject)")


def _npz_bytes(arrays: dict[str, np.ndarray]) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


def _load_npz(data: bytes) -> dict[str, np.ndarray]:
    with np.load(io.BytesIO(data), allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def plan_tasks(report: pl.DataFrame, input_root: Path | str) -> list[FeatureTask]:
    """One task per shard of the report (in report order), with its kept (record, ego) pairs."""
    kept = (report.filter(pl.col("kept")).group_by("split", "shard", maintain_order=True)
            .agg("record_index", "ego_track_index", "byte_offset", "scenario_id"))
    pairs = {(split, shard): lists for split, shard, *lists in kept.iter_rows()}
    return [FeatureTask(split, shard, storage.join(str(input_root), shard),
                        *(tuple(v) for v in pairs.get((split, shard), ((), (), (), ()))))
            for split, shard in report.select("split", "shard").unique(maintain_order=True)
            .iter_rows()]


def _chunk_rows(spec, samples_per_chunk: int) -> int:
    per_sample = int(np.prod(spec.shape, dtype=np.int64)) * spec.dtype.itemsize
    return samples_per_chunk * max(1, CHUNK_BYTES // max(1, per_sample * samples_per_chunk))


class _ChunkAligned:
    """Appends rows to a Zarr array in whole chunks: rows are buffered until they fill the
    next chunk boundary, so every chunk is encoded once (a shard's samples rarely end on a
    boundary; writing them as they come would decode and re-encode the shared chunk)."""

    def __init__(self, array: zarr.Array) -> None:
        self.array = array
        self.rows = array.chunks[0]
        self.start = 0  # first buffered row; always on a chunk boundary
        self.pending: list[np.ndarray] = []
        self.count = 0

    def append(self, block: np.ndarray) -> None:
        self.pending.append(block)
        self.count += len(block)
        if self.count >= self.rows:
            self._write(self.count - self.count % self.rows)

    def flush(self) -> None:
        if self.count:
            self._write(self.count)

    def _write(self, n: int) -> None:
        data = np.concatenate(self.pending) if len(self.pending) > 1 else self.pending[0]
        self.array[self.start:self.start + n] = data[:n]
        rest = data[n:]
        self.pending, self.count = ([rest], len(rest)) if len(rest) else ([], 0)
        self.start += n


def _write_store(writer: ArtifactWriter, tasks: list[FeatureTask], keys: list[str],
                 cfg: FeatureConfig, wait: Callable[[str], None] = lambda key: None
                 ) -> tuple[pl.DataFrame, int]:
    """Stream the partials into samples.zarr, in task order (`wait(key)` returns once a
    partial is committed); return the sample index and the number of records the reference
    decoder read."""
    specs = sample_arrays(cfg)
    root = zarr.open_group(writer.out_dir / STORE, mode="w")
    root.attrs["sample_schema_version"] = SAMPLE_SCHEMA_VERSION
    sizes = Counter()
    for task, key in zip(tasks, keys):
        sizes[task.split] += len(task.records)
    arrays = {}
    for split in sizes:
        group = root.create_group(split)
        group.attrs["num_samples"] = sizes[split]
        for s in specs:
            arrays[split, s.name] = group.create_array(
                s.name, shape=(sizes[split], *s.shape), dtype=s.dtype,
                chunks=(min(max(sizes[split], 1), _chunk_rows(s, cfg.samples_per_chunk)),
                        *s.shape), compressors=_CODEC, fill_value=0)
    slabs = {k: _ChunkAligned(a) for k, a in arrays.items()}
    index, filled = [], Counter()
    slow = 0
    for task, key in zip(tasks, keys):
        wait(key)
        shard_arrays = _load_npz(writer.read_partial_bytes(f"{key}.npz"))
        table = read_ipc(writer.read_partial_bytes(f"{key}.rows"))
        slow += reference_path_records(table)
        rows = table.to_pylist()
        start = filled[task.split]
        if rows:
            for s in specs:
                slabs[task.split, s.name].append(shard_arrays[s.name])
        for i, row in enumerate(rows):
            index.append({"sample_id": f"{row['scenario_id']}-{row['ego_object_id']}",
                          "split": task.split, "sample_index": start + i} | row)
        filled[task.split] += len(rows)
    for slab in slabs.values():
        slab.flush()
    frame = pl.DataFrame(index, schema_overrides={"sample_index": pl.Int64}) if index else \
        pl.DataFrame(schema={"sample_id": pl.String, "split": pl.String,
                             "sample_index": pl.Int64})
    return frame, slow


def warm_up() -> None:
    """Load what a task runs compiled (the decoder, the map kernels): the forkserver of the
    local workers runs it (`pipelines.worker_warm`)."""
    _warm_decoder()
    _warm_extraction()


def check_config(config: dict) -> FeatureConfig:
    """The [features] section as a FeatureConfig; ConfigError (exit 2) naming the key."""
    try:
        return FeatureConfig.from_mapping(config)
    except (TypeError, ValueError) as e:
        raise ConfigError(f"features.{e}") from None


def run(ctx: RunContext) -> tuple[Manifest, bool]:
    config = ctx.section(STAGE)
    cfg = check_config(config)  # before anything else: a bad value is the first thing said
    upstream = ctx.upstream_manifest(curate.STAGE)
    if not upstream.config.get("require_valid_at_current", True):
        # The ego frame is defined by the ego's state at the current step.
        raise StageError(f"features needs egos valid at the current step, but {upstream.ref} "
                         f"was curated with curate.require_valid_at_current=false; curate "
                         f"with it true (or pass --from curate@FINGERPRINT)")
    input_root = upstream.extra["input_root"]  # a folder, or an object-store URL
    report = pl.read_parquet(ctx.store.path(curate.STAGE, upstream.fingerprint)
                             / curate.REPORT_FILE)
    tasks = plan_tasks(report, input_root)
    start_local_workers(ctx.execution, len(tasks))
    for t in tasks:
        if not storage.is_url(t.path) and not Path(t.path).is_file():  # URLs: the task says
            raise StageError(f"{t.path}: shard of {upstream.ref} not found "
                             f"(moved since curation?)")
    inputs = {curate.STAGE: upstream.fingerprint}
    keys = [f"{i:06d}" for i in range(len(tasks))]

    def build(writer: ArtifactWriter) -> dict:
        def commit(key: str, result: tuple[bytes, bytes]) -> int:
            npz, rows = result
            writer.write_partial_bytes(f"{key}.npz", npz)
            writer.write_partial_bytes(f"{key}.rows", rows)  # last: marks the shard done
            assembly.committed(key)
            return read_ipc(rows).num_rows  # zero-copy: only the footer is parsed

        def done(key: str) -> bool:
            return writer.has_partial(f"{key}.rows")

        # The store is written beside the tasks, shard after shard as they are committed.
        with Assembly(lambda wait: _write_store(writer, tasks, keys, cfg, wait),
                      done) as assembly:
            run_tasks(STAGE, features_partial, tasks, keys, done, commit, ctx.execution,
                      config=config)
        index, slow = assembly.result()
        pq.write_table(index.to_arrow(), writer.out_dir / INDEX_FILE, compression="zstd")
        store_bytes = sum(f.stat().st_size for f in (writer.out_dir / STORE).rglob("*")
                          if f.is_file())
        input_bytes = sum(s["size"] for s in upstream.inputs["shards"])
        n = index.height
        maneuvers = (dict(sorted(Counter(index["maneuver"].to_list()).items()))
                     if n else {})
        counts = {"samples": n,
                "samples_by_split": dict(sorted(Counter(index["split"].to_list()).items())),
                "maneuvers": maneuvers, "store_bytes": store_bytes,
                "bytes_per_sample": round(store_bytes / n, 1) if n else 0,
                "store_to_input_ratio": round(store_bytes / input_bytes, 5) if input_bytes else 0,
                "reference_path_records": slow}
        write_card(writer.out_dir, writer.ref, card_data(upstream, config, counts, cfg))
        return counts

    return build_artifact(ctx, STAGE, SCHEMA_VERSION, config, inputs, build)


__all__ = ["FeatureTask", "INDEX_FILE", "STAGE", "STORE", "check_config", "features_partial",
           "features_shard", "run", "warm_up"]
