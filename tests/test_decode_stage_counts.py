"""The curate and features stages count the records that took the reference decoder."""

from __future__ import annotations

import json
from pathlib import Path

from pipelines.cli import main
from womd_curation.synthetic import SyntheticConfig, generate_shards
from womd_curation.tfrecord import read_records, write_records

# tracks_to_predict {track_index: 0, difficulty: 9}: 9 is no DifficultyLevel, so protobuf
# keeps it as an unknown field and the wire decoder leaves the record to the reference path.
UNKNOWN_ENUM = b"\x5a\x04\x08\x00\x10\x09"


def _counts(art: Path, stage: str) -> dict:
    (d,) = [p for p in (art / stage).iterdir() if not p.name.startswith(".")]
    return json.loads((d / "manifest.json").read_text())["counts"]


def test_reference_path_records_are_counted(tmp_path, capsys):
    (shard,) = generate_shards(tmp_path / "in" / "training",
                               SyntheticConfig(num_scenarios=6, num_shards=1, seed=3))
    records = [r.data for r in read_records(shard)]
    write_records(shard, [d + UNKNOWN_ENUM if i % 2 else d for i, d in enumerate(records)])
    art = tmp_path / "art"
    args = ["--artifacts", str(art), "--workers", "1", "--no-progress"]
    assert main(["run", "curate", "--input", str(tmp_path / "in"), *args]) == 0
    curate = _counts(art, "curate")
    assert curate["records"] == 6 and curate["reference_path_records"] == 3
    assert main(["run", "features", *args]) == 0
    features = _counts(art, "features")
    assert 0 < features["reference_path_records"] <= 3
    assert main(["run", "curate", "--input", str(tmp_path / "in"), *args]) == 0  # cache hit
    assert '"reference_path_records": 3' in capsys.readouterr().out
