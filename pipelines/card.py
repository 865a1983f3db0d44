"""The dataset card of a features artifact: ``CARD.md`` for people, ``card.json`` for programs.

Written by the features stage into the artifact (so it travels with it: push, pull, a copy)
and printed by ``pipelines show features``. Everything on it is a function of the artifact's
inputs and config, never of the machine or the time (no paths, no dates): the card's bytes are
as reproducible as the samples' (``tests/test_pinned_chain.py`` pins them).
"""

from __future__ import annotations

import hashlib
import json
from typing import Any

from features.config import FUTURE_STEPS, HISTORY_STEPS, STEP_S
from features.schema import (AGENT_CHANNELS, EGO_CHANNELS, MAP_CHANNELS, SCHEMA_VERSION,
                             sample_arrays)

CARD_MD = "CARD.md"
CARD_JSON = "card.json"
LICENCE = (
    "Samples derived from the Waymo Open Motion Dataset (WOMD) remain subject to the Waymo "
    "Dataset License Agreement for Non-Commercial Use (https://waymo.com/open/terms): "
    "non-commercial use only, no redistribution of the dataset or of data derived from it "
    "except as that agreement allows, and its attribution. These terms travel with this "
    "artifact and anything built from it. (Synthetic shards from `pipelines synth` carry no "
    "such terms.)")
FRAME = ("ego frame at the current step (t = 1.0 s, step 10 of 91): origin at the ego's "
         "centre, x along its heading, y to its left; metres, m/s, radians; padding is zeros")
_UNITS = {
    "ego_history": f"steps current-{HISTORY_STEPS - 1}..current at {STEP_S:g} s; channels "
                   f"{', '.join(EGO_CHANNELS)} (m, -, -, m/s)",
    "agents": f"nearest agents in the box, channels {', '.join(AGENT_CHANNELS)} "
              "(m, m/s, -, m, flags)",
    "map": f"nearest polylines x points, channels {', '.join(MAP_CHANNELS)} (m, unit vector, "
           "flags and codes)",
    "goal_route": "route points (x, y) in m",
    "goal_endpoint": "endpoint (x, y) in m",
    "future": f"steps current+1..current+{FUTURE_STEPS} at {STEP_S:g} s: (x, y) in m",
    "future_heading": "heading relative to the ego's current heading, rad in [-pi, pi)",
    "eval_agents_future": "scoring only, never a model input: the logged future of each "
                          "`agents` slot, (x, y) in m",
    "eval_agents_future_heading": "scoring only: that future's heading relative to the ego's, "
                                  "rad",
    "eval_ego_size": "scoring only: the ego's (length, width) in m",
    "eval_lanes": "scoring only: nearest drivable lane-centreline pieces, (x, y) in m",
    "eval_road_edges": "scoring only: nearest road-edge pieces, (x, y) in m, the road on "
                       "their left",
    "eval_road_edges_z": "scoring only: each road-edge point's height above the ego's ground "
                         "(centre z minus half its height, current step), m",
    "eval_road_edges_ends": "scoring only: (x, y, height) of the point before each road-edge "
                            "piece and after it on its polyline, m",
    "eval_road_edges_ends_valid": "scoring only: whether that point exists",
    "eval_map_radius": "scoring only: (lanes, road edges) every piece nearer than this (m) "
                       "is stored",
}


def _shards_summary(shards: list[dict[str, Any]]) -> dict[str, Any]:
    """Count, bytes and one root digest over every shard's (path, size, content identity)."""
    leaves = sorted(f"{s['path']}\t{s['size']}\t{s.get('digest') or s.get('identity')}"
                    for s in shards)
    by_split: dict[str, int] = {}
    for s in shards:
        by_split[s.get("split", "?")] = by_split.get(s.get("split", "?"), 0) + 1
    return {"count": len(shards), "bytes": sum(int(s["size"]) for s in shards),
            "by_split": dict(sorted(by_split.items())),
            "digests_root": hashlib.sha256("\n".join(leaves).encode()).hexdigest(),
            "digests_root_rule": "sha256 of the sorted lines 'path<TAB>size<TAB>digest' of the "
                                 "shards (digest: sha256, or the object store's identity)"}


def card_data(curate: Any, features_config: dict[str, Any], counts: dict[str, Any],
              feature_cfg: Any) -> dict[str, Any]:
    """The card as JSON-able data. ``curate``: the consumed curate manifest; ``counts``: the
    features artifact's counts; ``feature_cfg``: its FeatureConfig."""
    shards = curate.inputs.get("shards", [])
    schema = [{"name": s.name, "shape": ["N", *s.shape], "dtype": str(s.dtype),
               "meaning": _UNITS.get(s.name, "validity mask (True = real data)"
                                     if s.name.endswith("_valid") else "")}
              for s in sample_arrays(feature_cfg)]
    sets = " ".join(f"--set 'curate.{k}={json.dumps(v)}'" for k, v in sorted(curate.config.items()))
    fsets = " ".join(f"--set 'features.{k}={json.dumps(v)}'"
                     for k, v in sorted(features_config.items()))
    return {
        "card_version": 1,
        "source_shards": _shards_summary(shards),
        "curation": {"artifact": curate.ref, "thresholds": curate.config,
                     "records": curate.counts.get("records"), "kept": curate.counts.get("kept"),
                     "rejected_by_reason": curate.counts.get("rejected_by_reason", {}),
                     "corrupt": curate.counts.get("corrupt", 0),
                     "kept_by_split": curate.counts.get("kept_by_split", {})},
        "ego_mode": curate.config.get("ego"),
        "features_config": features_config,
        "frame": FRAME,
        "sample_schema_version": SCHEMA_VERSION,
        "schema": schema,
        "splits": counts.get("samples_by_split", {}),
        "samples": counts.get("samples"),
        "maneuvers": counts.get("maneuvers", {}),
        "store_bytes": counts.get("store_bytes"),
        "bytes_per_sample": counts.get("bytes_per_sample"),
        "licence": LICENCE,
        "rebuild": [f"pipelines run curate --input SHARDS {sets}",
                    f"pipelines run features {fsets}"],
        "rebuild_note": "SHARDS: a folder or URL holding the shards listed in the curate "
                        "manifest (same relative paths and digests); the same inputs and "
                        "config give the same fingerprints and bytes",
    }


def card_markdown(card: dict[str, Any], ref: str) -> str:
    src, cur = card["source_shards"], card["curation"]
    reasons = "".join(f"| {r} | {n} |\n" for r, n in cur["rejected_by_reason"].items())
    schema = "".join(f"| `{s['name']}` | {' x '.join(map(str, s['shape']))} | {s['dtype']} | "
                     f"{s['meaning']} |\n" for s in card["schema"])
    splits = "".join(f"| {k} | {v} |\n" for k, v in card["splits"].items())
    man = ", ".join(f"{k} {v}" for k, v in card["maneuvers"].items())
    thresholds = ", ".join(f"`{k} = {json.dumps(v)}`" for k, v in cur["thresholds"].items())
    return (
        f"# Dataset card: {ref}\n\n"
        f"Ego-frame samples for motion planning (sample schema v{card['sample_schema_version']})"
        f", one per kept (scenario, ego); ego mode `{card['ego_mode']}`.\n\n"
        f"## Source\n\n{src['count']} shards, {src['bytes']:,} bytes "
        f"({', '.join(f'{k}: {v}' for k, v in src['by_split'].items())}); digests' root "
        f"`{src['digests_root']}` ({src['digests_root_rule']}).\n\n"
        f"## Curation ({cur['artifact']})\n\nThresholds: {thresholds}.\n"
        f"{cur['records']} records, {cur['kept']} kept, {cur['corrupt']} corrupt.\n\n"
        f"| rejected because | rows |\n|---|---|\n{reasons}\n"
        f"## Splits\n\n| split | samples |\n|---|---|\n{splits}\n"
        f"Maneuvers: {man}.\nStore: {card['store_bytes']:,} bytes "
        f"({card['bytes_per_sample']} per sample).\n\n"
        f"## Schema\n\nFrame: {card['frame']}.\n\n| array | shape | dtype | meaning |\n"
        f"|---|---|---|---|\n{schema}\n"
        f"## Licence\n\n{card['licence']}\n\n"
        f"## Rebuild\n\n```sh\n" + "\n".join(card["rebuild"]) + "\n```\n\n"
        f"{card['rebuild_note']}.\n")


def write_card(out_dir: Any, ref: str, card: dict[str, Any]) -> None:
    """``CARD.md`` and ``card.json`` into an artifact folder being built."""
    (out_dir / CARD_JSON).write_text(json.dumps(card, sort_keys=True, indent=1) + "\n")
    (out_dir / CARD_MD).write_text(card_markdown(card, ref))
