"""Predicted futures -> the WOMD motion challenge submission (``MotionChallengeSubmission``).

The challenge scores trajectories at 2 Hz in the scenario's global frame: 16 points for the
8 s future, future steps 5, 10, ..., 80 at 10 Hz (0-based indices 4, 9, ..., 79 of an
(..., 80, 2) future), up to 6 scored trajectories per object. Our predictions are in the ego
frame of each sample (origin at the ego at the current step, x along its heading), so they
are rotated by the ego's heading and translated by its position first.

    sub = build_submission(predictions, method=SubmissionInfo(unique_method_name="ev"))
    Path("predictions.binproto").write_bytes(sub.SerializeToString())

The message uses the project's schema (``womd_curation/proto/motion_submission.proto``: the
official field names and numbers), so the official ``motion_submission_pb2`` parses it.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np

from womd_curation.proto import motion_submission_pb2 as pb

FUTURE_STEPS = 80
STEPS_2HZ = np.arange(4, FUTURE_STEPS, 5)          # (16,) future indices of the 2 Hz points
MAX_TRAJECTORIES = 6


@dataclass(frozen=True)
class ObjectPrediction:
    """The scored futures of one object of one scenario.

    Attributes:
        scenario_id, object_id: the Scenario's id and the track's id.
        trajectories: (K, 16, 2) float64 global-frame x, y at the 2 Hz steps, K <= 6.
        scores: (K,) confidences.
    """

    scenario_id: str
    object_id: int
    trajectories: np.ndarray
    scores: np.ndarray


@dataclass(frozen=True)
class SubmissionInfo:
    """The submission's descriptive fields (the official message's names)."""

    account_name: str = ""
    unique_method_name: str = "efficient-virtuoso"
    authors: tuple[str, ...] = ()
    affiliation: str = ""
    description: str = ""
    method_link: str = ""
    uses_lidar_data: bool = False
    uses_camera_data: bool = False
    uses_public_model_pretraining: bool = False
    public_model_names: tuple[str, ...] = field(default_factory=tuple)
    num_model_parameters: str = ""


def ego_to_global(points: np.ndarray, origin_xy: np.ndarray, heading: np.ndarray) -> np.ndarray:
    """Ego-frame points (B, ..., 2) -> global frame, for egos at origin_xy (B, 2) heading (B,)."""
    p = np.asarray(points, np.float64)
    c, s = np.cos(np.asarray(heading, np.float64)), np.sin(np.asarray(heading, np.float64))
    shape = (len(c),) + (1,) * (p.ndim - 2)
    c, s = c.reshape(shape), s.reshape(shape)
    o = np.asarray(origin_xy, np.float64).reshape(shape + (2,))
    x = c * p[..., 0] - s * p[..., 1] + o[..., 0]
    y = s * p[..., 0] + c * p[..., 1] + o[..., 1]
    return np.stack([x, y], axis=-1)


def to_2hz(futures: np.ndarray) -> np.ndarray:
    """(..., 80, 2) 10 Hz futures -> (..., 16, 2) at future steps 5, 10, ..., 80."""
    if futures.shape[-2] != FUTURE_STEPS:
        raise ValueError(f"expected {FUTURE_STEPS} future steps, got {futures.shape[-2]}")
    return futures[..., STEPS_2HZ, :]


def endpoint_density_scores(samples: np.ndarray, keep: int, radius_m: float = 2.0) -> np.ndarray:
    """Confidences of the first `keep` of K samples (B, K, T, 2) from their final points.

    The score of a kept sample is the share of all K samples whose final point lies within
    `radius_m` of its own (itself included), normalised to sum to 1 over the kept ones: a
    mode that many samples agree on ranks first. Returns (B, keep).
    """
    end = np.asarray(samples, np.float64)[:, :, -1]                        # (B, K, 2)
    d = np.linalg.norm(end[:, :keep, None] - end[:, None, :], axis=-1)     # (B, keep, K)
    counts = (d <= radius_m).sum(-1).astype(np.float64)
    return counts / counts.sum(-1, keepdims=True)


def build_submission(predictions: Iterable[ObjectPrediction],
                     info: SubmissionInfo = SubmissionInfo(),
                     submission_type: int = pb.MotionChallengeSubmission.MOTION_PREDICTION
                     ) -> pb.MotionChallengeSubmission:
    """One MotionChallengeSubmission; objects of a scenario share its ChallengeScenarioPredictions
    (scenarios in order of first appearance, objects in the order given)."""
    sub = pb.MotionChallengeSubmission(
        account_name=info.account_name, unique_method_name=info.unique_method_name,
        authors=list(info.authors), affiliation=info.affiliation,
        description=info.description, method_link=info.method_link,
        submission_type=submission_type, uses_lidar_data=info.uses_lidar_data,
        uses_camera_data=info.uses_camera_data,
        uses_public_model_pretraining=info.uses_public_model_pretraining,
        public_model_names=list(info.public_model_names),
        num_model_parameters=info.num_model_parameters)
    by_scenario: dict[str, pb.ChallengeScenarioPredictions] = {}
    for p in predictions:
        traj = np.asarray(p.trajectories)
        if traj.ndim != 3 or traj.shape[1:] != (len(STEPS_2HZ), 2):
            raise ValueError(f"{p.scenario_id}/{p.object_id}: trajectories must be "
                             f"(K, {len(STEPS_2HZ)}, 2), got {traj.shape}")
        if not 1 <= len(traj) <= MAX_TRAJECTORIES or len(p.scores) != len(traj):
            raise ValueError(f"{p.scenario_id}/{p.object_id}: 1..{MAX_TRAJECTORIES} "
                             f"trajectories with one score each, got {len(traj)} and "
                             f"{len(p.scores)}")
        scen = by_scenario.get(p.scenario_id)
        if scen is None:
            scen = sub.scenario_predictions.add(scenario_id=p.scenario_id)
            scen.single_predictions.SetInParent()
            by_scenario[p.scenario_id] = scen
        obj = scen.single_predictions.predictions.add(object_id=int(p.object_id))
        for t, score in zip(traj, p.scores):
            scored = obj.trajectories.add(confidence=float(score))
            scored.trajectory.center_x.extend(t[:, 0].tolist())
            scored.trajectory.center_y.extend(t[:, 1].tolist())
    return sub


def read_submission(data: bytes) -> pb.MotionChallengeSubmission:
    """Parse a serialised MotionChallengeSubmission with the project's schema."""
    sub = pb.MotionChallengeSubmission()
    sub.ParseFromString(data)
    return sub


__all__ = ["MAX_TRAJECTORIES", "ObjectPrediction", "STEPS_2HZ", "SubmissionInfo",
           "build_submission", "ego_to_global", "endpoint_density_scores", "read_submission",
           "to_2hz"]

