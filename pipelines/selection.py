"""Selections: a versioned list of sample ids of one features artifact, from polars.

A selection is a small artifact ``selection/<fp>/selection.parquet`` (columns ``sample_id``,
``split``, ``sample_index``, sorted by split then index). Its fingerprint is a function of its
content only: the features artifact it selects from and the sha256 of its sorted sample ids,
so two queries that pick the same samples give the same selection (the query that made it is
kept in the manifest's ``extra``, outside the fingerprint).

    from pipelines.selection import select, select_where
    sel, _ = select_where(store, features, "maneuver IN ('left', 'right')")
    sel, _ = select(store, features, my_frame.filter(...).select("sample_id"))

``train.selection`` / ``evaluate.selection`` (``--set train.selection=selection@FP``) make
those stages use only the selected samples of each split they read; the selection's
fingerprint enters theirs.
"""

from __future__ import annotations

import hashlib
import time

import numpy as np
import polars as pl

from pipelines.artifacts import ArtifactError, ArtifactStore, Manifest, fingerprint
from pipelines.stages import curate as curate_stage
from pipelines.stages import features as features_stage
from pipelines.stages.base import StageError

STAGE = "selection"
SCHEMA_VERSION = 1
FILE = "selection.parquet"
TABLES = ("index", "curation", "results")
RESULTS_FILE = "results.parquet"
_KEY = ("split", "shard", "record_index", "ego_track_index")


def _index(store: ArtifactStore, features: Manifest) -> pl.DataFrame:
    return pl.read_parquet(store.path(features_stage.STAGE, features.fingerprint)
                           / features_stage.INDEX_FILE)


def select(store: ArtifactStore, features: Manifest, ids: pl.DataFrame, *,
           query: dict | None = None) -> tuple[Manifest, bool]:
    """Commit the selection of the ``sample_id`` column of ``ids`` (duplicates collapse) from
    ``features``; (manifest, already existed). An id absent from the features artifact is a
    one-line StageError."""
    if features.stage != features_stage.STAGE:
        raise StageError(f"a selection is made from a features artifact, not {features.ref}")
    if "sample_id" not in ids.columns:
        raise StageError(f"selection: the frame has no sample_id column (it has {ids.columns})")
    wanted = ids.select(pl.col("sample_id").cast(pl.String)).unique()
    index = _index(store, features).select("sample_id", "split", "sample_index")
    absent = wanted.join(index, on="sample_id", how="anti").sort("sample_id")
    if absent.height:
        first = ", ".join(absent["sample_id"].head(3).to_list())
        raise StageError(f"selection: {absent.height} of {wanted.height} sample ids are not in "
                         f"{features.ref} (first: {first})")
    rows = index.join(wanted, on="sample_id", how="semi").sort("split", "sample_index")
    digest = hashlib.sha256("\n".join(sorted(rows["sample_id"].to_list())).encode()).hexdigest()
    config = {"samples": rows.height, "sample_ids_sha256": digest}
    inputs = {features_stage.STAGE: features.fingerprint}
    fp = fingerprint(STAGE, SCHEMA_VERSION, config, inputs)
    if store.exists(STAGE, fp):
        return store.load_manifest(STAGE, fp), True
    t0 = time.monotonic()
    with store.writer(STAGE, fp) as w:
        if w.existing is not None:
            return w.existing, True
        rows.write_parquet(w.out_dir / FILE, compression="zstd")
        by_split = dict(sorted(rows.group_by("split").len().iter_rows()))
        m = w.commit(schema_version=SCHEMA_VERSION, config=config, inputs=inputs,
                     counts={"samples": rows.height, "samples_by_split": by_split},
                     wall_time_s=time.monotonic() - t0, extra={"query": query or {}})
    return m, False


def query_frame(store: ArtifactStore, features: Manifest, table: str = "index",
                evaluate: Manifest | None = None) -> pl.DataFrame:
    """The table a ``--where`` filters, with a ``sample_id`` column: the features artifact's
    ``index.parquet``; its curate artifact's ``curation.parquet`` (kept rows, joined to
    their samples); or an evaluate artifact's ``results.parquet`` (one row per sample x run x
    K: the newest evaluate on these features unless given)."""
    if table == "index":
        return _index(store, features)
    if table == "curation":
        cur = store.path(curate_stage.STAGE, features.inputs[curate_stage.STAGE])
        try:
            report = pl.read_parquet(cur / curate_stage.REPORT_FILE)
        except (OSError, FileNotFoundError):
            raise StageError(f"{features.ref}: its curate artifact "
                             f"{curate_stage.STAGE}@{features.inputs[curate_stage.STAGE]} is "
                             f"not in the store (pull it to query curation.parquet)") from None
        keys = _index(store, features).select("sample_id", *_KEY)
        report = report.with_columns(pl.col("ego_track_index").cast(pl.Int64),
                                     pl.col("record_index").cast(pl.Int64))
        return report.join(keys, on=list(_KEY), how="inner")
    if table == "results":
        if evaluate is None:
            hits = [m for m in store.list_stage("evaluate")
                    if m.inputs.get(features_stage.STAGE) == features.fingerprint]
            if not hits:
                raise StageError(f"no evaluate artifact on {features.ref} to query "
                                 f"{RESULTS_FILE}")
            evaluate = hits[-1]
        return pl.read_parquet(store.path(evaluate.stage, evaluate.fingerprint) / RESULTS_FILE)
    raise StageError(f"selection: unknown table {table!r} (one of {', '.join(TABLES)})")


def select_where(store: ArtifactStore, features: Manifest, where: str, table: str = "index",
                 evaluate: Manifest | None = None) -> tuple[Manifest, bool]:
    """The selection of the samples of the rows where the polars SQL expression ``where``
    holds (``pl.sql_expr``, e.g. ``"maneuver IN ('left', 'right') AND split = 'training'"``)."""
    try:
        expr = pl.sql_expr(where)
    except Exception as e:  # noqa: BLE001 - polars raises several kinds: one line
        raise StageError(f"--where {where!r}: not a polars SQL expression "
                         f"({' '.join(str(e).split())})") from None
    frame = query_frame(store, features, table, evaluate)
    try:
        picked = frame.filter(expr).select("sample_id")
    except Exception as e:  # noqa: BLE001
        raise StageError(f"--where {where!r} on {table}: {' '.join(str(e).split())} (columns: "
                         f"{', '.join(frame.columns)})") from None
    query = {"where": where, "table": table} | ({"evaluate": evaluate.ref} if evaluate else {})
    return select(store, features, picked, query=query)


def resolve(store: ArtifactStore, ref: str, features: Manifest, option: str
            ) -> tuple[Manifest, pl.DataFrame] | None:
    """``option`` (e.g. "train.selection") = ``ref`` -> (its manifest, its rows), or None for
    ``""``; one-line StageError when it is not a selection of ``features`` or names samples
    that are not there."""
    if not ref:
        return None
    try:
        m = store.resolve(ref)
    except ArtifactError as e:
        raise StageError(f"{option}={ref}: {e}") from None
    if m.stage != STAGE:
        raise StageError(f"{option}={ref}: {m.ref} is not a selection")
    if m.inputs.get(features_stage.STAGE) != features.fingerprint:
        raise StageError(f"{option}={ref}: {m.ref} selects from features@"
                         f"{m.inputs.get(features_stage.STAGE)}, not {features.ref}")
    rows = pl.read_parquet(store.path(STAGE, m.fingerprint) / FILE)
    index = _index(store, features).select("sample_id", "split", "sample_index")
    absent = rows.join(index, on=["sample_id", "split", "sample_index"], how="anti")
    if absent.height:
        raise StageError(f"{option}={ref}: {absent.height} of its {rows.height} samples are not "
                         f"in {features.ref} (first: {absent['sample_id'][0]})")
    return m, rows


def split_rows(rows: pl.DataFrame, split: str) -> np.ndarray:
    """Sorted sample indices of one split in a selection's rows (int64, possibly empty)."""
    return np.sort(rows.filter(pl.col("split") == split)["sample_index"].to_numpy()
                   .astype(np.int64))


def split_mask(rows: pl.DataFrame, split: str, n: int) -> np.ndarray:
    """(n,) bool: True for the selected samples of a split of n samples."""
    mask = np.zeros(n, bool)
    mask[split_rows(rows, split)] = True
    return mask


__all__ = ["FILE", "STAGE", "TABLES", "query_frame", "resolve", "select", "select_where",
           "split_mask", "split_rows"]
