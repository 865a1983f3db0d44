"""Kept egos of real or synthetic shards, for the tests that score logged driving (the safety
floor, the closed-loop metrics and rollouts): the curation filters pick them, as the stages
do."""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

import numpy as np
import pytest

from womd_curation import iter_scenarios
from womd_curation.curation import CurationConfig, curate_scenario
from womd_curation.scenario import Scenario

SAMPLES = Path(__file__).resolve().parents[2] / "shared" / "womd_samples"
SCENARIONET = SAMPLES / "scenarionet"


def real_paths() -> list[Path]:
    """The five real WOMD scenario files; skips the test where they are absent."""
    paths = [SAMPLES / "motion_data_one_scenario.tfrecord",
             *sorted(SCENARIONET.glob("*.tfrecord"))]
    if len(paths) < 5 or not all(p.exists() for p in paths):
        pytest.skip(f"the real WOMD samples are not at {SAMPLES} (see its README.md)")
    return paths


def kept_egos(paths: Iterable[Path], ego: str) -> list[tuple[Scenario, int]]:
    """(scenario, ego track index) of every ego curation keeps (curate.ego = `ego`)."""
    return [(rec.scenario, int(row["ego_track_index"]))
            for p in paths for rec in iter_scenarios(str(p))
            for row in curate_scenario(rec.scenario, CurationConfig(ego=ego)) if row["kept"]]


def stack(samples: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """Samples (dicts of arrays) stacked along a new first axis."""
    return {k: np.stack([s[k] for s in samples]) for k in samples[0]}
