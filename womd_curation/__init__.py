"""Reading WOMD scenario shards without TensorFlow (TFRecord framing, the Scenario schema,
decoding to arrays) and the curation filters; `womd_curation.synthetic` generates test shards.

The names below are imported on first use (PEP 562), so that importing a light submodule
(`womd_curation.storage`, `womd_curation.errors`) does not compile the decoder.
"""

from __future__ import annotations

import importlib

_WHERE = {
    "decode_scenario": "decode", "scenario_from_proto": "decode",
    "DecodeError": "errors", "NoShardsError": "errors", "ShardError": "errors",
    "WomdError": "errors",
    "FeatureKind": "scenario", "MapFeatures": "scenario", "ObjectType": "scenario",
    "Scenario": "scenario", "SignalState": "scenario", "Tracks": "scenario",
    "TrafficSignals": "scenario",
    "ScenarioRecord": "sources", "find_shards": "sources", "find_split_shards": "sources",
    "iter_scenarios": "sources", "iter_shard": "sources",
    "read_records": "tfrecord", "write_records": "tfrecord",
}

__all__ = sorted(_WHERE)


def __getattr__(name: str):
    module = _WHERE.get(name)
    if module is None:
        raise AttributeError(f"module 'womd_curation' has no attribute {name!r}")
    value = getattr(importlib.import_module(f"womd_curation.{module}"), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_WHERE))
