"""TFRecord framing without TensorFlow.

A record is `uint64 length | uint32 masked_crc32c(length) | data | uint32 masked_crc32c(data)`,
little endian; the mask is TensorFlow's `((crc >> 15) | (crc << 17)) + 0xa282ead8` (mod 2**32).
Both CRCs are checked. GZIP-compressed shards (TFRecordOptions(compression_type="GZIP")) are
read transparently, detected by their magic bytes; the writer produces byte-identical framing
to `tf.io.TFRecordWriter`.

Corruption never silently ends a shard. A bad data CRC spoils one record (its length header
was intact, so reading goes on behind it). A bad header or a truncation leaves the reader
without the next record's position: when asked to go on (`skip_corrupt`), it resynchronises
on the next position that holds an intact record (header CRC and data CRC both match; a
chance match of two CRC32Cs is ~2**-64), so every intact record after a corrupt stretch is
still read. A truncated or corrupt GZIP stream yields the records of what could be
decompressed, then the error.

Open files: a plain shard is read through an ``mmap`` (which keeps its own descriptor; the
file itself is closed once mapped). The map is closed when the generator ends (exhausted,
closed, dropped or collected) and before an error raised by the reader propagates. It is
never exported beyond a call (records are bytes; see ``framing``), so closing it cannot fail,
however long a traceback or a profiler keeps the reader's frames.
"""

from __future__ import annotations

import gzip
import mmap
import os
import struct
import zlib
from collections.abc import Iterable, Iterator
from pathlib import Path

from womd_curation import storage
from womd_curation.errors import ShardError
from womd_curation.framing import (_FOOTER, _GZIP_MAGIC, _HEADER, RawRecord, _header_at,
                                   header_candidates, masked_crc32c)
from womd_curation.tfstream import read_stream_records

_GZIP_FEED = 1 << 16  # compressed bytes per decompress call


def _gunzip(f) -> tuple[bytes, str | None]:
    """Decompress a (multi-member) GZIP stream: (everything that decompresses, error or None).

    Unlike `gzip.decompress`, a truncated or corrupt stream keeps what came before the damage
    (to the byte: a failing block is fed again in small pieces from a copy of the decompressor).
    """
    out: list[bytes] = []
    d = None
    while chunk := f.read(_GZIP_FEED):
        while chunk:
            if d is None:
                chunk = chunk.lstrip(b"\x00")  # zero padding between/after members is legal
                if not chunk:
                    break
                d = zlib.decompressobj(wbits=31)
            saved = d.copy()
            try:
                out.append(d.decompress(chunk))
            except zlib.error as e:
                d = saved
                for i in range(0, len(chunk), 64):
                    try:
                        out.append(d.decompress(chunk[i:i + 64]))
                    except zlib.error:
                        break
                return b"".join(out), f"corrupt GZIP stream ({e})"
            if d.eof:
                chunk, d = d.unused_data, None
            else:
                chunk = b""
    if d is not None:
        out.append(d.flush())
        return b"".join(out), "corrupt GZIP stream (it ends before its end-of-stream marker)"
    return b"".join(out), None


def _open_bytes(path: Path) -> tuple[bytes | mmap.mmap, str | None]:
    """The uncompressed stream of a shard (mmap for plain files, decompressed for GZIP) and the
    GZIP error that cut it short, if any."""
    try:
        with open(path, "rb") as f:
            head = f.read(2)
            if head == _GZIP_MAGIC:
                f.seek(0)
                return _gunzip(f)
            size = os.fstat(f.fileno()).st_size
            if size == 0:
                return b"", None
            return mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ), None
    except OSError as e:
        raise ShardError(str(path), f"cannot read: {e.strerror or e}") from None


def read_records(path: str | os.PathLike, check_crc: bool = True,
                 skip_corrupt: bool = False, retries: int | None = None) -> Iterator[RawRecord]:
    """Yield every record of a TFRecord shard, checking both CRCs.

    Raises:
        ShardError: naming the file, record index and byte offset, for a truncated record,
            a CRC mismatch, a corrupt GZIP stream or an unreadable file. An empty file yields
            nothing.
    With `skip_corrupt`, a corrupt record is yielded with its `error` (and `data=b""`) and
    reading goes on: behind a bad data CRC at once, behind a bad header or a truncation at
    the next intact record (see the module docstring; the error says how many bytes were
    skipped). Record indices count the records found, corrupt ones included. An unreadable
    file still raises.

    ``path`` may be an fsspec URL (``s3://``, ``gs://``, ...; ``file://`` is a local path):
    the object is streamed (:mod:`womd_curation.tfstream`) with the same records and errors.
    ``retries``: how often a dropped connection is retried (default: ``storage.RETRIES``
    with ``skip_corrupt``, else none); a missing object or a 403 still raises.
    """
    if storage.is_url(path):
        if retries is None:
            retries = storage.RETRIES if skip_corrupt else 0
        records = read_stream_records(str(path), check_crc, resync=skip_corrupt,
                                      retries=retries)
    else:
        records = _read_records(storage.local_path(path), check_crc, resync=skip_corrupt)
    try:
        for record in records:
            if record.error is not None and not skip_corrupt:
                raise record.error
            yield record
    finally:
        # Now, not when the last reference to `records` goes: whoever holds this frame (the
        # traceback of the error raised here, a profiler's sample) keeps its locals, hence
        # `records` and its open map, alive.
        records.close()


def read_records_at(path: str | os.PathLike, where: Iterable[tuple[int, int]]
                    ) -> Iterator[RawRecord]:
    """Yield the records at the given ``(record index, byte offset)`` pairs of a local shard
    (offsets in the uncompressed stream, as :func:`read_records` reports them), in the order
    given, checking both CRCs; the bytes between them are not read.

    For the records of a shard that an earlier full read located (e.g. the kept records of a
    curation report): a shard whose bytes at an offset no longer hold an intact record raises
    ShardError naming the file, index and offset. A GZIP shard is decompressed once.
    """
    path = Path(storage.local_path(path))
    buf, _ = _open_bytes(path)
    size = len(buf)
    try:
        for index, pos in where:
            length, cause = (None, f"offset beyond the end of the file ({size} bytes)") \
                if not 0 <= pos < size else _header_at(buf, pos, size)
            if cause is not None:
                raise ShardError(str(path), cause, pos, index)
            start = pos + _HEADER.size
            data = buf[start:start + length]  # bytes: the record's own copy
            (data_crc,) = _FOOTER.unpack_from(buf, start + length)
            if masked_crc32c(data) != data_crc:
                raise ShardError(str(path), "data CRC mismatch (corrupt record)", pos, index)
            yield RawRecord(index, pos, data)
    finally:
        if isinstance(buf, mmap.mmap):
            buf.close()


def _resync(buf, start: int, size: int) -> int | None:
    """The first position >= start where an intact record (both CRCs) begins, or None.

    Vectorised: a position is a candidate when its length bytes 4..7 are zero (a record under
    4 GiB) and the masked CRC32C of its 8 length bytes, computed for all candidates at once
    with :func:`_crc8_tables`, equals the next 4 bytes; only those few get their data CRC
    checked. At most a few seconds per 100 MB of corrupt bytes, whatever they hold.
    """
    last = size - _HEADER.size - _FOOTER.size  # the last position a record can start at
    for cand in header_candidates(buf, start, last):
        length, _ = _header_at(buf, cand, size)
        if length is None:
            continue
        start_data = cand + _HEADER.size
        (data_crc,) = _FOOTER.unpack_from(buf, start_data + length)
        if masked_crc32c(buf[start_data:start_data + length]) == data_crc:
            return cand
    return None


def _read_records(path: str | os.PathLike, check_crc: bool, resync: bool) -> Iterator[RawRecord]:
    path = Path(path)
    # buf is bytes or an mmap; neither is exported past a call (a slice of an mmap is bytes),
    # so close() below cannot meet a live export.
    buf, gzip_error = _open_bytes(path)
    size = len(buf)
    pos = 0
    index = 0
    try:
        while pos < size:
            if check_crc:
                length, cause = _header_at(buf, pos, size)
            elif size - pos < _HEADER.size:
                length, cause = None, f"truncated record header ({size - pos} of 12 bytes)"
            else:
                (length,) = struct.unpack_from("<Q", buf, pos)
                cause = (None if pos + _HEADER.size + length + _FOOTER.size <= size else
                         f"truncated record: {length} data bytes announced")
            if cause is not None:
                nxt = _resync(buf, pos + 1, size) if resync and check_crc else None
                if nxt is not None:
                    cause += f"; {nxt - pos} bytes skipped to the next intact record at byte {nxt}"
                elif gzip_error is not None and "truncated" in cause:  # cut short by it
                    cause = f"{gzip_error} after {size} uncompressed bytes: {cause}"
                    gzip_error = None
                elif resync and check_crc and "truncated" not in cause:
                    cause += f"; no intact record in the {size - pos} bytes to the end of the file"
                yield _bad(path, cause, pos, index)
                if nxt is None:
                    return
                pos, index = nxt, index + 1
                continue
            start = pos + _HEADER.size
            end = start + length
            data = buf[start:end]  # bytes: the record's own copy
            (data_crc,) = _FOOTER.unpack_from(buf, end)
            if check_crc and masked_crc32c(data) != data_crc:
                yield _bad(path, "data CRC mismatch (corrupt record)", pos, index)
            else:
                yield RawRecord(index, pos, data)
            pos = end + _FOOTER.size
            index += 1
        if gzip_error is not None:
            yield _bad(path, f"{gzip_error} after {size} uncompressed bytes", size, index)
    finally:
        if isinstance(buf, mmap.mmap):
            buf.close()


def _bad(path: Path, cause: str, offset: int, index: int) -> RawRecord:
    return RawRecord(index, offset, b"", ShardError(str(path), cause, offset, index))


def frame_record(data: bytes) -> bytes:
    """The TFRecord framing of one record's bytes."""
    header = struct.pack("<Q", len(data))
    return b"".join((header, struct.pack("<I", masked_crc32c(header)), data,
                     struct.pack("<I", masked_crc32c(data))))


def write_records(path: str | os.PathLike, records: Iterable[bytes], gzip_compress: bool = False) -> int:
    """Write records as a TFRecord shard (atomically: temp file + rename). Returns the count."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    count = 0
    raw = open(tmp, "wb")
    # mtime=0 keeps GZIP output deterministic for a given input.
    out = gzip.GzipFile(fileobj=raw, mode="wb", mtime=0) if gzip_compress else raw
    try:
        for data in records:
            out.write(frame_record(data))
            count += 1
        if gzip_compress:
            out.close()
        raw.flush()
        os.fsync(raw.fileno())
    finally:
        raw.close()
    os.replace(tmp, path)
    return count


__all__ = ["RawRecord", "frame_record", "masked_crc32c", "read_records", "read_records_at",
           "write_records"]
