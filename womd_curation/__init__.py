"""Reading WOMD scenario shards without TensorFlow (TFRecord framing, the Scenario schema,
decoding to arrays) and the curation filters; `womd_curation.synthetic` generates test shards."""

from womd_curation.decode import decode_scenario, scenario_from_proto
from womd_curation.errors import DecodeError, NoShardsError, ShardError, WomdError
from womd_curation.scenario import (FeatureKind, MapFeatures, ObjectType, Scenario,
                                    SignalState, Tracks, TrafficSignals)
from womd_curation.sources import (ScenarioRecord, find_shards, find_split_shards, iter_scenarios,
                                   iter_shard)
from womd_curation.tfrecord import read_records, write_records

__all__ = [
    "DecodeError", "FeatureKind", "MapFeatures", "NoShardsError", "ObjectType", "Scenario",
    "ScenarioRecord", "ShardError", "SignalState", "Tracks", "TrafficSignals", "WomdError",
    "decode_scenario", "find_shards", "find_split_shards", "iter_scenarios", "iter_shard",
    "read_records", "scenario_from_proto", "write_records",
]
