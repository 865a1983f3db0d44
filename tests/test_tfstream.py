"""The stream reader (object storage) gives the records, offsets and errors of the file reader,
for every framing fault of the corrupt-input matrix, plain and GZIP, whatever the chunk size;
a dropped connection is retried, then a one-line error naming the URL and the byte.

fsspec's in-memory filesystem stands in for a bucket here (fast, in-process); the tests
against a real S3 HTTP server are in test_object_store.py."""

from __future__ import annotations

import gzip

import fsspec
import numpy as np
import pytest

from tests._corrupt_cases import framing_cases, kept_scenarios
from womd_curation import storage
from womd_curation.errors import ShardError
from womd_curation.tfrecord import frame_record, read_records


@pytest.fixture(scope="module")
def cases() -> dict[str, bytes]:
    out = {name: (c.data, c.file_name) for name, c in framing_cases(kept_scenarios()).items()}
    rng = np.random.default_rng(3)
    frames = [frame_record(rng.bytes(n)) for n in (10, 0, 70000, 5)]
    junk = rng.bytes(300_000)
    stretch = frames[0] + frames[1][:7] + junk + frames[1] + frames[2] + junk[:999] + frames[3]
    out["stretch"] = (stretch, "s.tfrecord")
    out["stretch_gz"] = (gzip.compress(stretch, mtime=0), "s.tfrecord.gz")
    out["sound_gz"] = (gzip.compress(b"".join(frames), mtime=0) + bytes(10)
                       + gzip.compress(frames[0], mtime=0), "m.tfrecord.gz")
    out["empty"] = (b"", "e.tfrecord")
    return out


def _read(path, **kw) -> list[tuple]:
    return [(r.index, r.offset, r.data, None if r.error is None else
             (r.error.record_index, r.error.offset, r.error.cause))
            for r in read_records(path, **kw)]


def _put(name: str, data: bytes) -> str:
    url = f"memory://bucket/{name}"
    fsspec.filesystem("memory").pipe(url, data)
    return url


@pytest.mark.parametrize("chunk", [13, 997, 65536, 1 << 20])
def test_stream_reader_equals_file_reader_on_every_framing_case(cases, tmp_path, monkeypatch,
                                                                 chunk):
    monkeypatch.setattr(storage, "CHUNK_BYTES", chunk)
    for name, (data, file_name) in cases.items():
        if chunk == 13 and len(data) > 20_000:
            continue  # 13 bytes per request: only the small cases
        local = tmp_path / f"{name}-{file_name}"
        local.write_bytes(data)
        url = _put(f"{name}/{file_name}", data)
        for check_crc in (True, False):
            want = _read(local, skip_corrupt=True, check_crc=check_crc)
            got = _read(url, skip_corrupt=True, check_crc=check_crc)
            assert got == want, (name, chunk, check_crc)
        try:
            want = _read(local)
        except ShardError as e:
            with pytest.raises(ShardError) as got_e:
                _read(url)
            assert (got_e.value.record_index, got_e.value.offset, got_e.value.cause) == \
                (e.record_index, e.offset, e.cause)
            assert str(got_e.value).startswith(f"{url} record ")
        else:
            assert _read(url) == want


def test_file_url_is_a_local_path(cases, tmp_path):
    data, _ = cases["flipped_bit_in_data"]
    p = tmp_path / "x.tfrecord"
    p.write_bytes(data)
    assert _read(f"file://{p}", skip_corrupt=True) == _read(p, skip_corrupt=True)


class _FlakyFile:
    """A file object whose reads fail (ConnectionResetError) at given object offsets."""

    def __init__(self, data: bytes, offset: int, fail_at: list[int]) -> None:
        self.data, self.pos, self.fail_at = data, offset, fail_at

    def seek(self, pos: int) -> None:
        self.pos = pos

    def read(self, n: int) -> bytes:
        if self.fail_at and self.pos + n > self.fail_at[0] >= self.pos:
            self.fail_at.pop(0)
            raise ConnectionResetError(104, "Connection reset by peer")
        out = self.data[self.pos:self.pos + n]
        self.pos += len(out)
        return out

    def close(self) -> None:
        pass


def _flaky(monkeypatch, data: bytes, fail_at: list[int]) -> None:
    def _open(self, offset):
        return _FlakyFile(data, offset, fail_at)

    monkeypatch.setattr(storage.ChunkReader, "_open", _open)
    monkeypatch.setattr(storage, "BACKOFF_S", 0.0)
    monkeypatch.setattr(storage, "CHUNK_BYTES", 4096)


def test_a_dropped_connection_is_retried_and_reading_goes_on(cases, monkeypatch):
    data, _ = cases["stretch"]
    url = _put("flaky/s.tfrecord", data)
    want = _read(url, skip_corrupt=True)
    _flaky(monkeypatch, data, [5000, 5001, 200_000])
    assert _read(url, skip_corrupt=True) == want


def test_a_connection_that_stays_down_ends_the_shard_with_the_url_and_byte(cases, monkeypatch):
    data, _ = cases["stretch"]
    url = _put("down/s.tfrecord", data)
    want = _read(url, skip_corrupt=True)
    _flaky(monkeypatch, data, [100_000] * 10)
    *before, (index, offset, _, error) = _read(url, skip_corrupt=True)
    assert error is not None and index == len(before) and offset < 98304
    assert before == want[:len(before)]  # nothing lost before the break, nothing made up
    assert "Connection reset by peer (after 4 tries), reading object byte 98304" in error[2]
    with pytest.raises(ShardError, match=r"^memory://bucket/down/s.tfrecord record 0 at byte 0: "
                                         r"read failed.*reading object byte"):
        _flaky(monkeypatch, data, [0])
        _read(url)  # --on-error fail: no retries, the first drop is the error


def test_a_missing_object_raises_naming_the_url():
    with pytest.raises(ShardError, match=r"^memory://bucket/nope.tfrecord at byte 0: no such "):
        _read("memory://bucket/nope.tfrecord", skip_corrupt=True)
