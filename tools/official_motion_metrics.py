"""The official WOMD motion metrics of a submission written by `pipelines export-predictions`.

Runs in its OWN environment, with Waymo's package and its pins (TF 2.12/2.13, numpy 1.23),
never in the project's venv; it imports neither this project nor zarr/torch:

    python3 -m venv /tmp/wod && /tmp/wod/bin/pip install "waymo-open-dataset-tf-2-12-0==1.6.7"
    /tmp/wod/bin/python tools/official_motion_metrics.py \
        --submission predictions.binproto --scenarios womd/validation/ [--json metrics.json]

It parses the submission with the official ``motion_submission_pb2``, reads the ground truth
from the scenario shards (``tf.data.TFRecordDataset``, GZIP detected) with the official
``scenario_pb2``, and calls the official op ``py_metrics_ops.motion_metrics`` with the
challenge's ``MotionMetricsConfig`` (10 Hz tracks, 2 Hz predictions, 10 + 1 history and 80
future steps, measurement steps 3 / 5 / 8 s, at most 6 predictions). Only scenarios present
in the submission are scored; each predicted object is its own group (marginal prediction).
Prints minADE, minFDE, MissRate, OverlapRate and mAP per breakdown (object type x horizon).
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import sys

import numpy as np
import tensorflow as tf
from waymo_open_dataset.metrics.ops import py_metrics_ops
from waymo_open_dataset.metrics.python import config_util_py as config_util
from waymo_open_dataset.protos import motion_metrics_pb2, motion_submission_pb2, scenario_pb2

# (2 Hz measurement step index, lateral, longitudinal miss thresholds in metres)
STEPS = ((5, 1.0, 2.0), (9, 1.8, 3.6), (15, 3.0, 6.0))


def challenge_config() -> motion_metrics_pb2.MotionMetricsConfig:
    c = motion_metrics_pb2.MotionMetricsConfig(
        track_steps_per_second=10, prediction_steps_per_second=2, track_history_samples=10,
        track_future_samples=80, speed_lower_bound=1.4, speed_upper_bound=11.0,
        speed_scale_lower=0.5, speed_scale_upper=1.0, max_predictions=6)
    for step, lat, lon in STEPS:
        c.step_configurations.add(measurement_step=step, lateral_miss_threshold=lat,
                                  longitudinal_miss_threshold=lon)
    return c


def read_submission(paths: list[str]) -> dict[str, list]:
    """scenario_id -> [(object_id, trajectories (K, 16, 2), scores (K,))]."""
    out: dict[str, list] = {}
    for path in paths:
        sub = motion_submission_pb2.MotionChallengeSubmission()
        with open(path, "rb") as f:
            sub.ParseFromString(f.read())
        for sp in sub.scenario_predictions:
            for p in sp.single_predictions.predictions:
                traj = np.array([np.stack([t.trajectory.center_x, t.trajectory.center_y], -1)
                                 for t in p.trajectories], np.float32)
                score = np.array([t.confidence for t in p.trajectories], np.float32)
                out.setdefault(sp.scenario_id, []).append((p.object_id, traj, score))
    return out


def shard_paths(spec: str) -> list[str]:
    if os.path.isdir(spec):
        return sorted(p for p in glob.glob(os.path.join(spec, "*")) if ".tfrecord" in p)
    return sorted(glob.glob(spec)) or [spec]


def records(path: str):
    with open(path, "rb") as f:
        gz = f.read(2) == b"\x1f\x8b"
    return tf.data.TFRecordDataset(path, compression_type="GZIP" if gz else "")


def build_batch(predictions: dict[str, list], shards: list[str]) -> dict[str, np.ndarray]:
    """The op's inputs for every submitted scenario found in the shards, padded to the most
    objects per scenario (A) and the most trajectories per object (K)."""
    rows = []
    for path in shards:
        for raw in records(path):
            s = scenario_pb2.Scenario()
            s.ParseFromString(raw.numpy())
            if s.scenario_id not in predictions:
                continue
            by_id = {t.id: t for t in s.tracks}
            objs = predictions[s.scenario_id]
            missing = [o for o, _, _ in objs if o not in by_id]
            if missing:
                raise SystemExit(f"{s.scenario_id}: objects {missing} are not in the scenario")
            rows.append((s.scenario_id, [(by_id[o], traj, score) for o, traj, score in objs]))
    if not rows:
        raise SystemExit("no scenario of the submission was found in the shards")
    a = max(len(objs) for _, objs in rows)
    k = max(len(traj) for _, objs in rows for _, traj, _ in objs)
    b, steps = len(rows), 91
    gt = np.zeros((b, a, steps, 7), np.float32)
    gt_valid = np.zeros((b, a, steps), bool)
    pred = np.zeros((b, a, k, 1, 16, 2), np.float32)
    score = np.zeros((b, a, k), np.float32)
    index = np.tile(np.arange(a, dtype=np.int64)[None, :, None], (b, 1, 1))
    mask = np.zeros((b, a, 1), bool)
    obj_type = np.zeros((b, a), np.int64)
    obj_id = np.zeros((b, a), np.int64)
    for i, (_, objs) in enumerate(rows):
        for j, (track, traj, sc) in enumerate(objs):
            st = track.states
            gt[i, j] = [[x.center_x, x.center_y, x.length, x.width, x.heading, x.velocity_x,
                         x.velocity_y] for x in st]
            gt_valid[i, j] = [x.valid for x in st]
            n = len(traj)
            pred[i, j, :n, 0] = traj
            pred[i, j, n:, 0] = traj[0]          # padding: copies of the first, score 0
            score[i, j, :n] = sc
            mask[i, j, 0] = True
            obj_type[i, j] = track.object_type
            obj_id[i, j] = track.id
    return {"prediction_trajectory": pred, "prediction_score": score,
            "ground_truth_trajectory": gt, "ground_truth_is_valid": gt_valid,
            "prediction_ground_truth_indices": index,
            "prediction_ground_truth_indices_mask": mask, "object_type": obj_type,
            "object_id": obj_id,
            "scenario_id": np.array([sid.encode() for sid, _ in rows])}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--submission", required=True, action="append",
                        help="a MotionChallengeSubmission binproto (repeatable)")
    parser.add_argument("--scenarios", required=True,
                        help="scenario shards of the split: a folder, a glob or a file")
    parser.add_argument("--json", help="also write the metrics as JSON")
    args = parser.parse_args(argv)
    config = challenge_config()
    predictions = read_submission(args.submission)
    batch = build_batch(predictions, shard_paths(args.scenarios))
    values = py_metrics_ops.motion_metrics(config=config.SerializeToString(),
                                           **{k: tf.constant(v) for k, v in batch.items()})
    names = config_util.get_breakdown_names_from_motion_config(config)
    table = {}
    for i, name in enumerate(names):
        table[name] = {m: float(v[i]) for m, v in zip(
            ("minADE", "minFDE", "MissRate", "OverlapRate", "mAP"), values)}
    print(f"{len(batch['scenario_id'])} scenarios, "
          f"{int(batch['prediction_ground_truth_indices_mask'].sum())} objects")
    print(f"{'breakdown':<28} {'minADE':>8} {'minFDE':>8} {'MissRate':>9} {'Overlap':>8} "
          f"{'mAP':>7}")
    for name, row in table.items():
        if row["minADE"] >= 0:      # -1: no object of that type
            print(f"{name:<28} {row['minADE']:8.3f} {row['minFDE']:8.3f} "
                  f"{row['MissRate']:9.3f} {row['OverlapRate']:8.3f} {row['mAP']:7.3f}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(table, f, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
