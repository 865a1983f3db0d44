"""Curation filters: which (scenario, ego) pairs make training samples, and why not.

Every filter is a small frozen dataclass with its threshold and a `reason`; it reads the
measured values of one candidate ego (`EgoMeasures`) and says whether it rejects it. The
measured values are kept whatever the verdict, so a report can be re-thresholded later
without reading the shards again.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Protocol

import numpy as np

from womd_curation.scenario import ObjectType, Scenario

EGO_MODES = ("sdc", "tracks_to_predict")
# Largest |x|, |y| (m) of a position, and |velocity_x|, |velocity_y| (m/s), that is data
# rather than corruption. WOMD positions lie within a few km of the scene origin and speeds
# under 100 m/s; a value beyond this is a corrupt one (a finite 1e39 m position would turn
# into inf in the float32 sample store once moved into the ego frame).
MAX_ABS_COORDINATE = 1e7


@dataclass(frozen=True)
class EgoMeasures:
    """Measured values of one candidate ego track.

    Attributes:
        ego_track_index: index in `scenario.tracks` (as named by the record; may be out of range).
        ego_object_id: the track's id, None when the track is missing.
        ego_object_type: ObjectType code, None when missing.
        ego_present: the index names a track.
        ego_num_valid: number of valid states.
        ego_valid_at_current: valid at `current_time_index`.
        ego_displacement_m: first to last valid position (NaN with < 1 valid state).
        ego_path_length_m: summed distance between consecutive valid positions.
        max_consecutive_invalid: longest run of invalid states between the first and the
            last valid one (the track's absence before it appears or after it leaves is not a
            gap); the whole track length when no state is valid.
        ego_finite: every valid state has finite x, y, heading and velocity, and
            |x|, |y|, |velocity_x|, |velocity_y| <= MAX_ABS_COORDINATE.
        ego_num_states_ok: the track has one state per timestamp.
    """

    ego_track_index: int
    ego_object_id: int | None
    ego_object_type: int | None
    ego_present: bool
    ego_num_valid: int
    ego_valid_at_current: bool
    ego_displacement_m: float
    ego_path_length_m: float
    max_consecutive_invalid: int
    ego_finite: bool
    ego_num_states_ok: bool


def _longest_interior_gap(valid: np.ndarray) -> int:
    idx = np.flatnonzero(valid)
    if len(idx) == 0:
        return int(len(valid))
    if len(idx) == 1:
        return 0
    return int(np.diff(idx).max() - 1)


def measure_ego(scenario: Scenario, track_index: int) -> EgoMeasures:
    t = scenario.tracks
    if not 0 <= track_index < t.num_tracks:
        return EgoMeasures(track_index, None, None, False, 0, False, float("nan"), 0.0, 0,
                           True, False)
    valid = t.valid[track_index]
    xy = t.positions()[track_index][valid]
    finite = bool((np.abs(xy) <= MAX_ABS_COORDINATE).all()  # False for NaN too
                  and np.isfinite(t.heading[track_index][valid]).all()
                  and (np.abs(t.velocity_x[track_index][valid]) <= MAX_ABS_COORDINATE).all()
                  and (np.abs(t.velocity_y[track_index][valid]) <= MAX_ABS_COORDINATE).all())
    if not finite:
        displacement = path = float("nan")
    elif len(xy) == 0:
        displacement, path = float("nan"), 0.0
    else:
        displacement = float(np.linalg.norm(xy[-1] - xy[0]))
        path = float(np.linalg.norm(np.diff(xy, axis=0), axis=1).sum())
    current = scenario.current_time_index
    return EgoMeasures(
        ego_track_index=int(track_index),
        ego_object_id=int(t.object_id[track_index]),
        ego_object_type=int(t.object_type[track_index]),
        ego_present=True,
        ego_num_valid=int(valid.sum()),
        ego_valid_at_current=bool(0 <= current < len(valid) and valid[current]),
        ego_displacement_m=displacement,
        ego_path_length_m=path,
        max_consecutive_invalid=_longest_interior_gap(valid),
        ego_finite=finite,
        ego_num_states_ok=int(t.num_states[track_index]) == len(scenario.timestamps_seconds),
    )


class Filter(Protocol):
    reason: str

    def rejects(self, m: EgoMeasures) -> bool: ...


@dataclass(frozen=True)
class EgoPresent:
    """The ego index names a track (sdc_track_index / track_index in range)."""

    reason: str = "ego_missing"

    def rejects(self, m: EgoMeasures) -> bool:
        return not m.ego_present


@dataclass(frozen=True)
class WellFormed:
    """The ego track has one state per timestamp and finite values of a plausible magnitude
    (see MAX_ABS_COORDINATE) where valid."""

    reason: str = "malformed_track"

    def rejects(self, m: EgoMeasures) -> bool:
        return not (m.ego_num_states_ok and m.ego_finite)


@dataclass(frozen=True)
class VehicleEgo:
    """For ego = tracks_to_predict: one sample per predicted *vehicle*."""

    reason: str = "ego_not_vehicle"

    def rejects(self, m: EgoMeasures) -> bool:
        return m.ego_object_type != ObjectType.VEHICLE


@dataclass(frozen=True)
class ValidAtCurrent:
    reason: str = "ego_invalid_at_current"

    def rejects(self, m: EgoMeasures) -> bool:
        return not m.ego_valid_at_current


@dataclass(frozen=True)
class MaxGap:
    """Data quality: no run of more than `max_consecutive_invalid` invalid ego states."""

    max_consecutive_invalid: int = 4
    reason: str = "gap_too_long"

    def rejects(self, m: EgoMeasures) -> bool:
        return m.max_consecutive_invalid > self.max_consecutive_invalid


@dataclass(frozen=True)
class MinDisplacement:
    """Static scenario: the ego moves less than `min_displacement_m` over its whole track."""

    min_displacement_m: float = 1.0
    reason: str = "static"

    def rejects(self, m: EgoMeasures) -> bool:
        return not m.ego_displacement_m >= self.min_displacement_m


@dataclass(frozen=True)
class CurationConfig:
    """The curate stage's parameters (section [curate] of pipeline.toml)."""

    min_displacement_m: float = 1.0
    max_consecutive_invalid: int = 4
    ego: str = "sdc"
    require_valid_at_current: bool = True

    def __post_init__(self) -> None:
        if self.ego not in EGO_MODES:
            raise ValueError(f"curate.ego must be one of {EGO_MODES}, not {self.ego!r}")

    def filters(self) -> tuple[Filter, ...]:
        """The filters in the order their reasons take precedence."""
        chain: list[Filter] = [EgoPresent(), WellFormed()]
        if self.ego == "tracks_to_predict":
            chain.append(VehicleEgo())
        if self.require_valid_at_current:
            chain.append(ValidAtCurrent())
        chain += [MaxGap(self.max_consecutive_invalid), MinDisplacement(self.min_displacement_m)]
        return tuple(chain)


NO_CANDIDATE = "no_candidate_ego"


def candidate_egos(scenario: Scenario, ego: str) -> list[int]:
    """Track indices of the candidate egos: the SDC, or every entry of tracks_to_predict."""
    if ego == "sdc":
        return [scenario.sdc_track_index]
    return [int(i) for i in scenario.tracks_to_predict]


def curate_scenario(scenario: Scenario, config: CurationConfig) -> list[dict]:
    """One row per candidate ego (one row with reason `no_candidate_ego` when there is none).

    Each row holds the scenario's counts, the ego's measured values, `kept` and
    `reject_reason` (the first rejecting filter's reason, None when kept).
    """
    base = {"scenario_id": scenario.scenario_id, "num_tracks": scenario.num_tracks,
            "num_map_features": scenario.num_map_features}
    candidates = candidate_egos(scenario, config.ego)
    if not candidates:
        return [base | _empty_measures() | {"kept": False, "reject_reason": NO_CANDIDATE}]
    rows = []
    filters = config.filters()
    for index in candidates:
        m = measure_ego(scenario, index)
        reason = next((f.reason for f in filters if f.rejects(m)), None)
        row = base | asdict(m)
        del row["ego_present"], row["ego_finite"], row["ego_num_states_ok"]
        rows.append(row | {"kept": reason is None, "reject_reason": reason})
    return rows


def _empty_measures() -> dict:
    return {"ego_track_index": None, "ego_object_id": None, "ego_object_type": None,
            "ego_num_valid": None, "ego_valid_at_current": None, "ego_displacement_m": None,
            "ego_path_length_m": None, "max_consecutive_invalid": None}
