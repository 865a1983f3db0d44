"""`pipelines export-predictions`: an evaluate artifact's samples as the official WOMD motion
challenge submission (``MotionChallengeSubmission``, binary protobuf).

The evaluate artifact stores metrics, not trajectories, so the samples are drawn again from
the models it evaluated (its lineage: ``train.<variant>`` inputs), with its configuration
(sampler, N, eta, clipping, initial-noise scale, guidance, K, seed, scenes per batch): batch
b's noise is seeded with seed + its first row, exactly as in evaluate, so on the same device
and torch build the trajectories are the ones evaluate scored. The command checks that: the K = 6 minADE of the
re-drawn samples against evaluate's `results.parquet` (it says so, and warns when they
differ). Nothing is written to the artifact store, so no fingerprint changes.

Per sample (the SDC, or with curate.ego = "tracks_to_predict" each predicted vehicle that
curation kept): the first `evaluate.k_womd` (6) of the K samples, at 2 Hz (future steps 5, 10,
..., 80), moved from the ego frame into the scenario's global frame (the ego's position and
heading at the current step, read again from the shards the curate artifact names), scored by
endpoint density among all K samples (`--scores density`) or uniformly. BC-MLP and constant
velocity give one trajectory with score 1.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl
import torch

from features.dataset import load_split
from models.checkpoint import CheckpointError, load_checkpoint, restore_model
from models.evaluation import (EVAL_ARRAYS, Predict, bc_predict, constant_velocity_predict,
                               diffusion_predict)
from models.inputs import scene_batch
from models.metrics import displacement_metrics
from models.planner import Planner
from pipelines.artifacts import ArtifactStore, Manifest
from pipelines.stages.base import StageError
from womd_curation.decode import decode_scenario
from womd_curation.submission import (ObjectPrediction, SubmissionInfo, build_submission,
                                      ego_to_global, endpoint_density_scores, to_2hz)
from womd_curation import storage
from womd_curation.tfrecord import read_records

log = logging.getLogger("pipelines")
# evaluate's methods: variant -> (results.parquet method, goal as reported)
METHODS = {"diffusion_route": ("diffusion", "route"),
           "diffusion_endpoint": ("diffusion", "endpoint"),
           "bc_mlp": ("bc_mlp", "route"),
           "constant_velocity": ("constant_velocity", "none")}
INDEX_COLUMNS = ["split", "sample_index", "sample_id", "scenario_id", "shard", "record_index",
                 "ego_track_index", "ego_object_id"]


@dataclass(frozen=True)
class ExportResult:
    """What was written: counts and the reproduction check against evaluate's results."""

    path: Path
    split: str
    model: str
    scenarios: int
    objects: int
    trajectories: int
    bytes: int
    check_samples: int            # samples compared with results.parquet (0: not checked)
    check_max_abs_diff_m: float   # largest |minADE(K=6) re-drawn - evaluate's|


def _lineage(store: ArtifactStore, evaluate: Manifest) -> tuple[Manifest, Manifest]:
    features = store.resolve(f"features@{evaluate.inputs['features']}")
    curate = store.resolve(f"curate@{features.inputs['curate']}")
    return features, curate


def _predictor(store: ArtifactStore, evaluate: Manifest, variant: str, device: torch.device
               ) -> tuple[Predict, str, int, int]:
    """(predict, goal, num_map_polylines, trajectories per sample) for a variant."""
    config = evaluate.config
    if variant == "constant_velocity":
        return constant_velocity_predict, "route", 0, 1
    key = f"train.{variant}"
    if key not in evaluate.inputs:
        have = sorted(k.removeprefix("train.") for k in evaluate.inputs if k.startswith("train."))
        raise StageError(f"{evaluate.ref} did not evaluate {variant} (it has "
                         f"{have + ['constant_velocity']})")
    train = store.resolve(f"train@{evaluate.inputs[key]}")
    try:
        model, codec = restore_model(load_checkpoint(store.path("train", train.fingerprint)
                                                     / "best.pt"), device)
    except (CheckpointError, KeyError, RuntimeError) as e:
        raise StageError(f"{train.ref}: {e}") from None
    mcfg = train.config["model"]
    if variant == "bc_mlp":
        return bc_predict(model, "use"), mcfg["goal"], mcfg["num_map_polylines"], 1
    num_steps = (config["num_steps"] if config["sampler"] == "ddim"
                 else mcfg["num_train_timesteps"])
    planner = Planner(model, codec, config["sampler"], config["eta"], config["clip_sample"])
    # .get: evaluate artifacts written before these options sampled with 1.0 and 0.0;
    # cfg_weight was called guidance_weight before cost guidance
    return (diffusion_predict(planner, config["k"], num_steps, config["seed"], "use",
                              config.get("init_noise_scale", 1.0),
                              config.get("cfg_weight", config.get("guidance_weight", 0.0))),
            mcfg["goal"], mcfg["num_map_polylines"], config["k_womd"])


def _ego_poses(curate: Manifest, index: pl.DataFrame) -> tuple[np.ndarray, np.ndarray]:
    """(origin (n, 2), heading (n,)) of each index row's ego at the current step, global frame,
    read from the shards of the curate artifact."""
    root = str(curate.extra["input_root"])
    origin = np.zeros((index.height, 2))
    heading = np.zeros(index.height)
    rows = index.with_row_index("_pos")
    for (shard,), part in rows.group_by("shard", maintain_order=True):
        want: dict[int, list[dict[str, Any]]] = {}
        for r in part.iter_rows(named=True):
            want.setdefault(int(r["record_index"]), []).append(r)
        path = storage.join(root, shard)
        if not storage.is_url(path) and not Path(path).is_file():
            raise StageError(f"{path}: shard of {curate.ref} not found (moved since curation?)")
        found = 0
        for raw in read_records(path, skip_corrupt=True):
            if raw.index not in want:
                continue
            if raw.error is not None:
                raise StageError(f"{raw.error} (a sample's record: was the shard changed?)")
            s = decode_scenario(raw.data, path=str(path), offset=raw.offset,
                                record_index=raw.index, with_map=False)
            cur = s.current_time_index
            wrapped = s.tracks.wrapped_heading()
            for r in want[raw.index]:
                e = int(r["ego_track_index"])
                if s.scenario_id != r["scenario_id"] or \
                        int(s.tracks.object_id[e]) != int(r["ego_object_id"]):
                    raise StageError(f"{path} record {raw.index}: not the scenario / object of "
                                     f"sample {r['sample_id']} (was the shard changed?)")
                origin[r["_pos"]] = (s.tracks.x[e, cur], s.tracks.y[e, cur])
                heading[r["_pos"]] = wrapped[e, cur]
                found += 1
        if found != part.height:
            raise StageError(f"{path}: {part.height - found} samples' records are missing")
    return origin, heading


def _check(results_path: Path, variant: str, config: Mapping[str, Any], index: pl.DataFrame,
           ade6: np.ndarray) -> tuple[int, float]:
    """Compare re-drawn K = k_womd minADE with evaluate's rows of the same run."""
    method, goal = METHODS[variant]
    flt = (pl.col("method") == method) & (pl.col("goal") == goal) & \
        (pl.col("k") == config["k_womd"])
    if method == "diffusion":
        flt &= (pl.col("sampler") == config["sampler"])
        if config["sampler"] == "ddim":
            flt &= pl.col("num_steps") == config["num_steps"]
    ref = (pl.read_parquet(results_path, columns=["method", "goal", "sampler", "num_steps",
                                                  "k", "sample_index", "min_ade"])
           .filter(flt).select("sample_index", "min_ade"))
    mine = pl.DataFrame({"sample_index": index["sample_index"], "mine": ade6})
    both = mine.join(ref, on="sample_index", how="inner")
    if both.height == 0:
        return 0, float("nan")
    diff = np.abs(both["mine"].to_numpy() - both["min_ade"].to_numpy())
    return both.height, float(np.nanmax(diff)) if np.isfinite(diff).any() else 0.0


def export_predictions(store: ArtifactStore, out: Path, ref: str = "evaluate",
                       variant: str = "diffusion_route", split: str | None = None,
                       scores: str = "density", info: SubmissionInfo = SubmissionInfo()
                       ) -> ExportResult:
    """Write the submission for one evaluated model; see the module docstring."""
    evaluate = store.resolve(ref)
    if evaluate.stage != "evaluate":
        raise StageError(f"{evaluate.ref} is not an evaluate artifact")
    if variant not in METHODS:
        raise StageError(f"unknown model {variant!r}: one of {sorted(METHODS)}")
    config = evaluate.config
    split = split or config["split"]
    features, curate = _lineage(store, evaluate)
    group = store.path("features", features.fingerprint) / "samples.zarr" / split
    if not (group / "zarr.json").is_file():
        raise StageError(f"{features.ref} has no {split!r} split")
    arrays = load_split(group, EVAL_ARRAYS)
    index = (pl.read_parquet(store.path("features", features.fingerprint) / "index.parquet",
                             columns=INDEX_COLUMNS)
             .filter(pl.col("split") == split).sort("sample_index"))
    limit = config["max_samples"] if split == config["split"] else 0
    if limit > 0:
        arrays = {k: v[:limit] for k, v in arrays.items()}
        index = index.head(limit)
    n = len(arrays["future"])
    if n == 0:
        raise StageError(f"{features.ref}/{split}: no samples to export")
    device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    predict, goal, polylines, keep = _predictor(store, evaluate, variant, device)
    origin, heading = _ego_poses(curate, index)
    log.info("export-predictions: %s on %s/%s, %d samples", variant, evaluate.ref, split, n)
    objects: list[ObjectPrediction] = []
    ade6 = np.full(n, np.nan)
    sample_ids = index["scenario_id"].to_list()
    object_ids = index["ego_object_id"].to_list()
    for start in range(0, n, config["batch_scenes"]):
        rows = slice(start, min(n, start + config["batch_scenes"]))
        batch = scene_batch(arrays, rows, goal, polylines, device)
        pred = predict(batch, arrays, start)                          # (B, K, 80, 2) ego frame
        kept = pred[:, :keep]
        if split == config["split"]:
            ade6[rows] = displacement_metrics(kept, arrays["future"][rows].astype(np.float64),
                                              arrays["future_valid"][rows])["min_ade"]
        conf = (endpoint_density_scores(pred, keep) if scores == "density" and keep > 1
                else np.full((len(kept), keep), 1.0 / keep))
        world = to_2hz(ego_to_global(kept, origin[rows], heading[rows]))  # (B, keep, 16, 2)
        for j in range(len(kept)):
            i = start + j
            objects.append(ObjectPrediction(sample_ids[i], int(object_ids[i]), world[j],
                                            conf[j]))
    submission = build_submission(objects, info)
    data = submission.SerializeToString()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp-{os.getpid()}")
    tmp.write_bytes(data)
    os.replace(tmp, out)
    checked, diff = (0, float("nan"))
    if split == config["split"]:
        checked, diff = _check(store.path("evaluate", evaluate.fingerprint) / "results.parquet",
                               variant, config, index, ade6)
    return ExportResult(out, split, variant, len(submission.scenario_predictions), len(objects),
                        sum(len(o.trajectories) for o in objects), len(data), checked, diff)
