"""The features stage reads only the kept records, at the byte offsets of the curation report
(`womd_curation.tfrecord.read_records_at`), and says so when a shard changed under them."""

from __future__ import annotations

from pathlib import Path

import pytest

from pipelines.cli import main
from womd_curation.errors import ShardError
from womd_curation.synthetic import SyntheticConfig, generate_shards
from womd_curation.tfrecord import read_records, read_records_at, write_records


def test_records_at_offsets_are_the_records_of_a_full_read(tmp_path):
    (path,) = generate_shards(tmp_path, SyntheticConfig(num_scenarios=6, num_shards=1, seed=2))
    full = list(read_records(path))
    picked = [full[4], full[1], full[5]]
    got = list(read_records_at(path, [(r.index, r.offset) for r in picked]))
    assert [(r.index, r.offset, r.data) for r in got] == \
        [(r.index, r.offset, r.data) for r in picked]


@pytest.mark.parametrize("shift, cause", [(1, "length CRC mismatch"),
                                          (10**9, "offset beyond the end of the file")])
def test_a_bad_offset_is_a_shard_error_naming_record_and_offset(tmp_path, shift, cause):
    (path,) = generate_shards(tmp_path, SyntheticConfig(num_scenarios=3, num_shards=1, seed=2))
    r = list(read_records(path))[2]
    with pytest.raises(ShardError, match=cause) as e:
        list(read_records_at(path, [(2, r.offset + shift)]))
    assert (e.value.path, e.value.record_index, e.value.offset) == (str(path), 2,
                                                                     r.offset + shift)


def test_a_data_crc_mismatch_at_an_offset_is_a_shard_error(tmp_path):
    (path,) = generate_shards(tmp_path, SyntheticConfig(num_scenarios=2, num_shards=1, seed=2))
    r = list(read_records(path))[1]
    raw = bytearray(path.read_bytes())
    raw[r.offset + 12 + 5] ^= 0xFF
    path.write_bytes(bytes(raw))
    with pytest.raises(ShardError, match="data CRC mismatch"):
        list(read_records_at(path, [(1, r.offset)]))


def test_features_names_a_shard_changed_after_curation(tmp_path, capsys):
    shards = generate_shards(tmp_path / "in" / "training",
                             SyntheticConfig(num_scenarios=16, num_shards=1, seed=5))
    art = str(tmp_path / "art")
    common = ["--artifacts", art, "--workers", "1", "--no-progress"]
    assert main(["run", "curate", "--input", str(tmp_path / "in"), *common]) == 0
    records = [r.data for r in read_records(shards[0])]
    write_records(shards[0], records[:1] + records)  # one more record first: offsets move
    capsys.readouterr()
    assert main(["run", "features", *common]) == 1
    err = capsys.readouterr().err.strip().splitlines()[-1]  # after the writer's log line
    assert err.startswith("pipelines: error: ") and str(shards[0]) in err
    assert "changed after curation" in err
