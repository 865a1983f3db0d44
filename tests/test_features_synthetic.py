"""Feature extraction on the project's synthetic scenarios, against the generator's truth."""

from __future__ import annotations

import collections

import numpy as np
import pytest

from features import FeatureConfig, extract_sample, prepare_scene, sample_summary
from features.parked import parked_flags

synthetic = pytest.importorskip("womd_curation.synthetic")
from womd_curation import scenario_from_proto  # noqa: E402

CFG = FeatureConfig()


@pytest.fixture(scope="module")
def scenes():
    config = synthetic.SyntheticConfig(num_scenarios=120, num_shards=1, seed=11, size="small",
                                       static_share=0.4)
    out = []
    for i in range(config.num_scenarios):
        msg, truth = synthetic.generate_scenario(config, i)
        out.append((scenario_from_proto(msg), truth))
    return out


def test_parked_sdc_vs_queued_sdc(scenes):
    """The generator parks a static SDC at the curb or queues it at a light: the causal
    rule tells them apart from the history alone."""
    got = collections.Counter()
    for s, truth in scenes:
        # (the flag needs the current state: an SDC with a gap over it is neither)
        if truth.is_static and truth.static_kind in ("parked", "queue") and truth.sdc_valid_at_current:
            e = s.sdc_track_index
            flag = parked_flags(s.tracks, np.array([e]), s.current_time_index, CFG,
                                map_features=s.map_features)[0]
            got[(truth.static_kind, bool(flag))] += 1
    assert got[("parked", True)] >= 5 and got[("queue", False)] >= 5
    assert got[("parked", False)] == 0 and got[("queue", True)] == 0


def test_samples_finite_deterministic_and_classified(scenes):
    n = 0
    for s, truth in scenes:
        scene = prepare_scene(s, CFG)
        egos = {int(s.sdc_track_index), *map(int, s.tracks_to_predict)}
        for e in sorted(egos):
            if not s.tracks.valid[e, s.current_time_index]:
                continue
            smp = extract_sample(s, e, CFG, scene=scene)
            again = extract_sample(s, e, CFG)
            for name, arr in smp.items():
                assert arr.tobytes() == again[name].tobytes(), name
                if arr.dtype.kind == "f":
                    assert np.isfinite(arr).all(), name
            n += 1
        if s.tracks.valid[s.sdc_track_index, s.current_time_index]:
            m = sample_summary(extract_sample(s, s.sdc_track_index, CFG, scene=scene))
            if truth.is_static:
                assert m["maneuver"] == "stationary"
            if truth.sdc_maneuver == "left_turn":
                assert m["maneuver"] in ("left", "straight")
            if truth.sdc_maneuver == "right_turn":
                assert m["maneuver"] in ("right", "straight")
    assert n > 150
