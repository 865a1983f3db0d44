"""TFRecord framing: CRCs, GZIP, TF-identical writing, and every kind of broken shard."""

from __future__ import annotations

import gzip

import pytest

from womd_curation.errors import ShardError
from womd_curation.tfrecord import frame_record, masked_crc32c, read_records, write_records


def test_masked_crc_known_value():
    # crc32c("123456789") = 0xE3069283 (the standard check value); masked per TF's formula.
    crc = 0xE3069283
    assert masked_crc32c(b"123456789") == (((crc >> 15) | (crc << 17)) + 0xA282EAD8) & 0xFFFFFFFF


def test_writer_reproduces_the_real_shard_byte_for_byte(real_sample_path, real_record_bytes, tmp_path):
    out = tmp_path / "copy.tfrecord"
    write_records(out, [real_record_bytes])
    assert out.read_bytes() == real_sample_path.read_bytes()


def test_round_trip_plain_and_gzip(tmp_path):
    records = [b"", b"a", bytes(range(256)) * 40]
    for gz in (False, True):
        path = tmp_path / f"x{gz}.tfrecord"
        assert write_records(path, records, gzip_compress=gz) == 3
        got = list(read_records(path))
        assert [r.data for r in got] == records
        assert [r.index for r in got] == [0, 1, 2]
        assert [r.offset for r in got] == [0, 16, 33]
    assert gzip.decompress((tmp_path / "xTrue.tfrecord").read_bytes()) == \
        (tmp_path / "xFalse.tfrecord").read_bytes()


def test_empty_file_yields_nothing(tmp_path):
    path = tmp_path / "empty.tfrecord"
    path.write_bytes(b"")
    assert list(read_records(path)) == []


def _shard(tmp_path, payloads=(b"first record", b"second record")):
    path = tmp_path / "s.tfrecord"
    path.write_bytes(b"".join(frame_record(p) for p in payloads))
    return path


@pytest.mark.parametrize("cut, message", [
    (5, "truncated record header"),          # inside the first header
    (20, "truncated record: 12 data bytes"),  # inside the first record's data
    (28 + 6, "truncated record header"),      # inside the second header
])
def test_truncation_names_file_record_and_offset(tmp_path, cut, message):
    path = _shard(tmp_path)
    path.write_bytes(path.read_bytes()[:cut])
    with pytest.raises(ShardError) as e:
        list(read_records(path))
    assert message in str(e.value)
    assert str(path) in str(e.value)
    assert "\n" not in str(e.value)
    expected_offset = 0 if cut < 28 else 28
    assert e.value.offset == expected_offset
    assert f"at byte {expected_offset}" in str(e.value)


@pytest.mark.parametrize("byte, cause", [(2, "length CRC mismatch"), (14, "data CRC mismatch"),
                                         (9, "length CRC mismatch"), (26, "data CRC mismatch")])
def test_flipped_bit_is_a_crc_error(tmp_path, byte, cause):
    path = _shard(tmp_path)
    data = bytearray(path.read_bytes())
    data[byte] ^= 0x10
    path.write_bytes(bytes(data))
    with pytest.raises(ShardError, match=cause) as e:
        list(read_records(path))
    assert e.value.record_index == 0


def test_flipped_bit_in_second_record_reports_its_offset(tmp_path):
    path = _shard(tmp_path)
    data = bytearray(path.read_bytes())
    data[28 + 14] ^= 1
    path.write_bytes(bytes(data))
    records = read_records(path)
    assert next(records).data == b"first record"
    with pytest.raises(ShardError, match=r"record 1 at byte 28: data CRC mismatch"):
        next(records)


def test_unreadable_file(tmp_path):
    with pytest.raises(ShardError, match="cannot read"):
        list(read_records(tmp_path / "missing.tfrecord"))
    folder = tmp_path / "dir.tfrecord"
    folder.mkdir()
    with pytest.raises(ShardError, match="cannot read"):
        list(read_records(folder))


def test_corrupt_gzip(tmp_path):
    path = tmp_path / "g.tfrecord.gz"
    write_records(path, [b"x" * 1000], gzip_compress=True)
    path.write_bytes(path.read_bytes()[:30])
    with pytest.raises(ShardError, match="corrupt GZIP"):
        list(read_records(path))
