"""Cross-check: tf.data.TFRecordDataset and womd_curation.tfrecord.read_records read the same
records, byte for byte, from synthetic shards (plain and GZIP) and the real WOMD sample.
Needs the [tf] extra (tensorflow-cpu); skipped where it is absent."""

from __future__ import annotations

import hashlib
from pathlib import Path

import pytest

tf = pytest.importorskip("tensorflow", reason="TensorFlow not installed: pip install "
                         "'efficient-virtuoso[tf]' (tensorflow-cpu) to run the TFRecord "
                         "cross-check against tf.data")

from womd_curation.synthetic import SyntheticConfig, generate_shards  # noqa: E402
from womd_curation.tfrecord import read_records, write_records  # noqa: E402

REAL_SHA256 = "953f907b38e009ed5dfd34f8d33c3bfec3f815ddc66e68ac37eda6fec6510be3"


def _tf_records(path: Path, compression: str = "") -> list[bytes]:
    return [r.numpy() for r in tf.data.TFRecordDataset(str(path), compression_type=compression)]


def _ours(path: Path) -> list[bytes]:
    return [r.data for r in read_records(path)]


@pytest.fixture(scope="module")
def shards(tmp_path_factory) -> dict[str, list[Path]]:
    root = tmp_path_factory.mktemp("tfrec")
    plain = generate_shards(root / "plain", SyntheticConfig(num_scenarios=12, num_shards=3,
                                                            seed=31))
    gz = generate_shards(root / "gzip", SyntheticConfig(num_scenarios=6, num_shards=2, seed=32,
                                                        compress=True))
    return {"plain": [p for p in plain if p.suffix != ".parquet"],
            "gzip": [p for p in gz if p.suffix != ".parquet"]}


def test_synthetic_shards_byte_identical(shards):
    total = 0
    for path in shards["plain"]:
        ours = _ours(path)
        assert ours and _tf_records(path) == ours, path
        total += len(ours)
    assert total == 12


def test_gzip_shards_byte_identical(shards):
    total = 0
    for path in shards["gzip"]:
        assert path.read_bytes()[:2] == b"\x1f\x8b"   # really GZIP
        ours = _ours(path)
        assert ours and _tf_records(path, "GZIP") == ours, path
        total += len(ours)
    assert total == 6


def test_real_womd_sample_byte_identical(real_sample_path):
    assert hashlib.sha256(real_sample_path.read_bytes()).hexdigest() == REAL_SHA256
    ours = _ours(real_sample_path)
    assert len(ours) == 1 and len(ours[0]) > 900_000
    assert _tf_records(real_sample_path) == ours


def test_tf_reads_what_our_writer_writes(tmp_path, real_record_bytes):
    records = [b"", b"x", real_record_bytes, bytes(range(256)) * 64]
    for gz, comp in ((False, ""), (True, "GZIP")):
        path = tmp_path / f"w{int(gz)}.tfrecord"
        write_records(path, records, gzip_compress=gz)
        assert _tf_records(path, comp) == records
    # and TF's writer writes exactly our bytes
    tf_path = tmp_path / "tf.tfrecord"
    with tf.io.TFRecordWriter(str(tf_path)) as w:
        for r in records:
            w.write(r)
    assert tf_path.read_bytes() == (tmp_path / "w0.tfrecord").read_bytes()
