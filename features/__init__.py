"""Ego-frame feature extraction (ego history, agents with a causal is_parked flag, map
polylines with traffic-signal states, goals, ground-truth future), the sample-array schema,
a PyTorch Dataset over the Zarr sample store, and sample figures.

Uses womd_curation only. The Dataset (torch, zarr) and the figures (matplotlib) are imported
from their modules (features.dataset, features.plot), not here, to keep this import light.
"""

from features.config import FUTURE_STEPS, HISTORY_STEPS, STEP_S, FeatureConfig
from features.extract import Scene, empty_sample, extract_sample, prepare_scene
from features.parked import LaneSegments, parked_flags
from features.schema import (AGENT_CHANNELS, EGO_CHANNELS, MAP_CHANNELS, SAMPLE_ARRAY_NAMES,
                             SAMPLE_ARRAYS, SCHEMA_VERSION, ArraySpec, sample_arrays)
from features.summary import MANEUVERS, classify_maneuver, sample_summary

__all__ = [
    "AGENT_CHANNELS", "EGO_CHANNELS", "FUTURE_STEPS", "HISTORY_STEPS", "MANEUVERS",
    "MAP_CHANNELS", "SAMPLE_ARRAYS", "SAMPLE_ARRAY_NAMES", "SCHEMA_VERSION", "STEP_S",
    "ArraySpec", "FeatureConfig", "LaneSegments", "Scene", "classify_maneuver", "empty_sample",
    "extract_sample", "parked_flags", "prepare_scene", "sample_arrays", "sample_summary",
]
