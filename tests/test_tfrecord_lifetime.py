"""The TFRecord reader's file and map lifetime (issue 25).

The reader maps a plain shard (``mmap``) and must close the map and its file descriptor once
the generator is exhausted, closed early, dropped, or collected in a reference cycle (on any
thread), and an error raised by the reader or by its consumer must not keep them open.

``mmap.close()`` fails with ``BufferError: cannot close exported pointers exist`` while any
buffer export of the map is alive (a memoryview slice, a numpy array over it). CPython frees
such an export when the function holding it returns, *unless* someone holds that function's
frame object: a traceback, a debugger, or a sampling profiler. Dask's worker samples its task
threads every 10 ms (``sys._current_frames()`` + ``distributed.profile.process``), and on a
busy machine a sample held across the end of a shard left a slice or an array of the map
alive in a returned frame: curate crashed in ``buf.close()``. :func:`_frames_held` makes that
deterministic: it keeps the frame of every Python call made while reading.
"""

from __future__ import annotations

import contextlib
import gc
import mmap
import os
import sys
import threading

import pytest

from womd_curation.errors import ShardError
from womd_curation.framing import _FOOTER, _HEADER, header_candidates
from womd_curation.tfrecord import frame_record, read_records, write_records

pytestmark = pytest.mark.skipif(not os.path.isdir("/proc/self/fd"),
                                reason="reads /proc/self/fd and /proc/self/maps")

PAYLOADS = [bytes([i]) * (300 + 50 * i) for i in range(6)]


def _open_fds(path) -> list[str]:
    target = str(path.resolve())
    out = []
    for fd in os.listdir("/proc/self/fd"):
        with contextlib.suppress(OSError):  # the listing's own fd is gone by now
            if os.readlink(f"/proc/self/fd/{fd}") == target:
                out.append(fd)
    return out


def _mappings(path) -> list[str]:
    target = str(path.resolve())
    with open("/proc/self/maps") as f:
        return [line for line in f if line.rstrip().endswith(target)]


def assert_released(path) -> None:
    assert _open_fds(path) == [], "a file descriptor of the shard is still open"
    assert _mappings(path) == [], "the shard is still mapped"


def assert_open(path) -> None:
    assert _mappings(path), "the shard is not mapped (the test does not test anything)"


@contextlib.contextmanager
def _frames_held():
    """Keep the frame object of every Python call made in this thread (what a sampling
    profiler, a debugger or a traceback does) until the block ends."""
    held = []
    previous = sys.getprofile()
    sys.setprofile(lambda frame, event, arg: held.append(frame) if event == "call" else None)
    try:
        yield held
    finally:
        sys.setprofile(previous)
        held.clear()


@pytest.fixture
def unraisable(monkeypatch):
    """Exceptions raised where nobody can catch them (a generator's finally run by the
    garbage collector): the test fails if there is any."""
    seen = []
    monkeypatch.setattr(sys, "unraisablehook", lambda u: seen.append(u.exc_value))
    yield seen
    assert seen == []


@pytest.fixture
def no_gc():
    """Only reference counting frees objects (a cycle waits for an explicit collect)."""
    was = gc.isenabled()
    gc.disable()
    yield
    if was:
        gc.enable()


def _clean(tmp_path):
    path = tmp_path / "clean.tfrecord"
    write_records(path, PAYLOADS)
    return path, [(i, p) for i, p in enumerate(PAYLOADS)]


def _corrupt_layout() -> tuple[bytes, list[int]]:
    """Record 1 has a corrupt header; behind it, garbage holding a framed record with a bad
    data CRC (a header candidate that the resync must reject) before record 2. Returns the
    bytes and the positions of the intact headers (records 0, 2..5 and the decoy)."""
    frames = [frame_record(p) for p in PAYLOADS]
    bad = bytearray(frames[1])
    bad[3] ^= 0x40  # length CRC mismatch
    decoy = bytearray(frame_record(b"decoy" * 20))
    decoy[_HEADER.size + 5] ^= 1  # data CRC mismatch
    lead = bytes(range(7, 250, 3))
    parts = [frames[0], bytes(bad), lead, bytes(decoy), b"\xee" * 37, *frames[2:]]
    starts = [sum(map(len, parts[:i])) for i in range(len(parts))]
    return b"".join(parts), [starts[0], starts[3], *starts[5:]]


def _corrupt(tmp_path):
    path = tmp_path / "corrupt.tfrecord"
    path.write_bytes(_corrupt_layout()[0])
    # read: 0, the corrupt record 1 (the resync skips to record 2), then 2..5
    return path, [(0, PAYLOADS[0]), (1, None)] + [(i, p) for i, p in enumerate(PAYLOADS)][2:]


SHARDS = {"clean": _clean, "corrupt": _corrupt}


def _check(records, expected) -> None:
    assert [r.index for r in records] == [i for i, _ in expected[:len(records)]]
    for r, (_, data) in zip(records, expected):
        if data is None:
            assert r.error is not None
            assert "bytes skipped to the next intact record" in r.error.cause
        else:
            assert r.error is None and r.data == data


@pytest.mark.parametrize("shard", SHARDS)
def test_exhausted_reader_has_closed_its_map_while_frames_are_held(tmp_path, shard, unraisable):
    path, expected = SHARDS[shard](tmp_path)
    with _frames_held() as held:
        records = read_records(path, skip_corrupt=True)
        got = list(records)
        assert held  # the hook saw the reader's calls
        assert_released(path)  # the generator is still referenced, its frames too
    _check(got, expected)
    assert len(got) == len(expected)


@pytest.mark.parametrize("where", ["here", "other thread"])
@pytest.mark.parametrize("shard", SHARDS)
def test_closed_early_with_a_record_still_referenced(tmp_path, shard, where, unraisable):
    path, expected = SHARDS[shard](tmp_path)
    with _frames_held():
        records = read_records(path, skip_corrupt=True)
        got = [next(records) for _ in range(3)]  # past the resync for "corrupt"
        view = memoryview(got[-1].data)  # a record's bytes are its own, not the map's
        assert_open(path)
        if where == "here":
            records.close()
        else:
            t = threading.Thread(target=records.close)
            t.start()
            t.join()
        assert_released(path)
    _check(got, expected)
    assert view.tobytes() == expected[2][1]


@pytest.mark.parametrize("shard", SHARDS)
def test_dropped_mid_shard(tmp_path, shard, no_gc, unraisable):
    path, expected = SHARDS[shard](tmp_path)
    with _frames_held():
        records = read_records(path, skip_corrupt=True)
        got = [next(records), next(records)]
        assert_open(path)
        del records
        assert_released(path)
    _check(got, expected)


@pytest.mark.parametrize("shard", SHARDS)
def test_collected_mid_record_in_a_cycle_on_another_thread(tmp_path, shard, no_gc, unraisable):
    path, expected = SHARDS[shard](tmp_path)
    with _frames_held():
        cycle = {"records": read_records(path, skip_corrupt=True)}
        cycle["self"] = cycle
        got = [next(cycle["records"]) for _ in range(3)]
        del cycle
        assert_open(path)  # garbage, but only a collection frees it
        # the reader's finally runs in the collector, on whichever thread happens to collect
        t = threading.Thread(target=gc.collect)
        t.start()
        t.join()
        assert_released(path)
    _check(got, expected)


@pytest.mark.parametrize("shard", SHARDS)
def test_consumer_raising_between_two_records(tmp_path, shard, unraisable):
    path, expected = SHARDS[shard](tmp_path)

    def consume():
        for record in read_records(path, skip_corrupt=True):
            if record.index == 2:
                raise RuntimeError("the consumer failed")

    with _frames_held():
        with pytest.raises(RuntimeError) as e:
            consume()
        # the exception and its traceback (the consumer's frame) are alive: the map is not
        assert e.value.__traceback__ is not None
        assert_released(path)


def test_error_raised_by_the_reader_closes_the_map_first(tmp_path, unraisable):
    """--on-error fail: the ShardError leaves the generator with its traceback (held by Dask
    to report it); the map must not live as long as that exception."""
    path, _ = _corrupt(tmp_path)
    with _frames_held():
        records = read_records(path)
        assert next(records).data == PAYLOADS[0]
        with pytest.raises(ShardError, match="record 1 at byte") as e:
            next(records)
        assert e.value.__traceback__ is not None
        assert_released(path)


def test_header_candidates_keeps_no_view_of_the_buffer(tmp_path, unraisable):
    """The resync's vectorised search: suspended between candidates, or done, it holds no
    export of the map (the caller may close it at any time), whoever holds its frames."""
    path, _ = _corrupt(tmp_path)
    size = path.stat().st_size
    with open(path, "rb") as f, _frames_held():
        m = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)
        found = header_candidates(m, 1, size - _HEADER.size - _FOOTER.size)
        first = next(found)
        m.close()  # raised BufferError while the generator held a numpy array over the map
        assert first > 0
        m = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)
        everything = list(header_candidates(m, 0, size - _HEADER.size - _FOOTER.size))
        m.close()
    headers = _corrupt_layout()[1]
    assert first == headers[1]  # the decoy
    assert everything == headers
