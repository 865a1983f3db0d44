"""Curation filters: measured values and reasons, on hand-built and real scenarios."""

from __future__ import annotations

import math

import numpy as np
import pytest

from womd_curation.curation import CurationConfig, curate_scenario, measure_ego
from womd_curation.decode import decode_scenario
from womd_curation.proto import scenario_pb2 as pb
from womd_curation.sources import iter_scenarios


def _scenario(ego_xs, valid=None, sdc=0, ttp=(), other_type=1, steps=91):
    """A scenario whose track 0 moves along x through `ego_xs` (one per step)."""
    s = pb.Scenario(scenario_id="t", current_time_index=10, sdc_track_index=sdc)
    s.timestamps_seconds.extend(np.arange(steps) * 0.1)
    valid = np.ones(steps, bool) if valid is None else np.asarray(valid)
    ego = s.tracks.add(id=100, object_type=1)
    for x, v in zip(ego_xs, valid):
        if v:
            ego.states.add(center_x=float(x), center_y=2.0, center_z=0.0, length=4.5, width=2.0,
                           height=1.5, heading=0.0, velocity_x=1.0, velocity_y=0.0, valid=True)
        else:
            ego.states.add(center_z=-1.0, valid=False)
    other = s.tracks.add(id=200, object_type=other_type)
    for _ in range(steps):
        other.states.add(center_x=5.0, center_y=5.0, center_z=0.0, length=1.0, width=1.0,
                         height=1.0, heading=0.0, velocity_x=0.0, velocity_y=0.0, valid=True)
    for i in ttp:
        s.tracks_to_predict.add(track_index=i, difficulty=1)
    return decode_scenario(s.SerializeToString())


def _only_row(scenario, **cfg):
    (row,) = curate_scenario(scenario, CurationConfig(**cfg))
    return row


def test_moving_ego_is_kept_with_its_measures():
    row = _only_row(_scenario(np.arange(91) * 0.5))
    assert row["kept"] and row["reject_reason"] is None
    assert row["ego_displacement_m"] == pytest.approx(45.0)
    assert row["ego_path_length_m"] == pytest.approx(45.0)
    assert row["max_consecutive_invalid"] == 0 and row["ego_num_valid"] == 91
    assert (row["ego_object_id"], row["num_tracks"]) == (100, 2)


def test_static_threshold_is_the_config_value():
    xs = np.linspace(0.0, 0.9, 91)
    assert _only_row(_scenario(xs))["reject_reason"] == "static"
    assert _only_row(_scenario(xs), min_displacement_m=0.5)["kept"]


def test_path_length_counts_back_and_forth():
    xs = np.concatenate([np.linspace(0, 10, 46), np.linspace(10, 0.5, 45)])
    row = _only_row(_scenario(xs))
    assert row["ego_displacement_m"] == pytest.approx(0.5)
    assert row["ego_path_length_m"] == pytest.approx(19.5)
    assert row["reject_reason"] == "static"


@pytest.mark.parametrize("gap, kept", [(1, True), (4, True), (5, False), (12, False)])
def test_gap_filter(gap, kept):
    valid = np.ones(91, bool)
    valid[40:40 + gap] = False
    row = _only_row(_scenario(np.arange(91.0), valid))
    assert row["max_consecutive_invalid"] == gap
    assert row["kept"] is kept
    assert row["reject_reason"] == (None if kept else "gap_too_long")


def test_absence_before_and_after_the_track_is_not_a_gap():
    valid = np.zeros(91, bool)
    valid[5:80] = True
    row = _only_row(_scenario(np.arange(91.0), valid))
    assert row["max_consecutive_invalid"] == 0 and row["kept"]


def test_invalid_at_current_step():
    valid = np.ones(91, bool)
    valid[10] = False
    row = _only_row(_scenario(np.arange(91.0), valid))
    assert row["reject_reason"] == "ego_invalid_at_current"
    assert _only_row(_scenario(np.arange(91.0), valid), require_valid_at_current=False)["kept"]


@pytest.mark.parametrize("sdc", [2, -1, 1000])
def test_missing_ego_has_its_own_reason(sdc):
    row = _only_row(_scenario(np.arange(91.0), sdc=sdc))
    assert row["reject_reason"] == "ego_missing" and row["ego_object_id"] is None
    assert row["ego_track_index"] == sdc


def test_non_finite_positions_are_malformed():
    xs = np.arange(91.0)
    xs[30] = math.nan
    row = _only_row(_scenario(xs))
    assert row["reject_reason"] == "malformed_track"


def test_tracks_to_predict_gives_one_row_per_candidate_and_keeps_records_without_one():
    s = _scenario(np.arange(91.0), ttp=(0, 1), other_type=2)
    rows = curate_scenario(s, CurationConfig(ego="tracks_to_predict"))
    assert [(r["ego_track_index"], r["kept"], r["reject_reason"]) for r in rows] == \
        [(0, True, None), (1, False, "ego_not_vehicle")]
    (none,) = curate_scenario(_scenario(np.arange(91.0)), CurationConfig(ego="tracks_to_predict"))
    assert none["reject_reason"] == "no_candidate_ego" and none["ego_track_index"] is None


def test_precedence_of_reasons():
    valid = np.ones(91, bool)
    valid[10:20] = False  # invalid at current AND a long gap AND static
    row = _only_row(_scenario(np.zeros(91), valid))
    assert row["reject_reason"] == "ego_invalid_at_current"


def test_real_sample(real_sample_path):
    (rec,) = list(iter_scenarios(real_sample_path))
    (sdc,) = curate_scenario(rec.scenario, CurationConfig())
    assert sdc["reject_reason"] == "static" and sdc["ego_displacement_m"] < 1e-3
    rows = curate_scenario(rec.scenario, CurationConfig(ego="tracks_to_predict"))
    got = {r["ego_track_index"]: (round(r["ego_displacement_m"], 1), r["reject_reason"])
           for r in rows}
    assert got == {72: (12.9, "ego_not_vehicle"), 43: (120.4, None), 42: (37.2, None)}
    m43 = measure_ego(rec.scenario, 43)
    assert m43.ego_num_valid == 79 and m43.max_consecutive_invalid == 3


def test_config_rejects_unknown_ego_mode():
    with pytest.raises(ValueError, match="curate.ego"):
        CurationConfig(ego="everyone")
