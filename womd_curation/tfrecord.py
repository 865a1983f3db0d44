"""TFRecord framing without TensorFlow.

A record is `uint64 length | uint32 masked_crc32c(length) | data | uint32 masked_crc32c(data)`,
little endian; the mask is TensorFlow's `((crc >> 15) | (crc << 17)) + 0xa282ead8` (mod 2**32).
Both CRCs are checked. GZIP-compressed shards (TFRecordOptions(compression_type="GZIP")) are
read transparently, detected by their magic bytes; the writer produces byte-identical framing
to `tf.io.TFRecordWriter`.
"""

from __future__ import annotations

import gzip
import mmap
import os
import struct
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

import google_crc32c

from womd_curation.errors import ShardError

_HEADER = struct.Struct("<QI")
_FOOTER = struct.Struct("<I")
_MASK_DELTA = 0xA282EAD8
_GZIP_MAGIC = b"\x1f\x8b"


def masked_crc32c(data: bytes | memoryview) -> int:
    """TensorFlow's masked CRC32C of `data`."""
    crc = google_crc32c.value(bytes(data) if isinstance(data, memoryview) else data)
    return (((crc >> 15) | (crc << 17)) + _MASK_DELTA) & 0xFFFFFFFF


@dataclass(frozen=True)
class RawRecord:
    """One framed record: its index and header byte offset in the (uncompressed) stream.

    With `read_records(..., skip_corrupt=True)` a corrupt record is yielded with `data=b""`
    and `error` set to the ShardError, instead of being raised.
    """

    index: int
    offset: int
    data: bytes
    error: ShardError | None = None


def _open_bytes(path: Path) -> bytes | mmap.mmap:
    """The uncompressed stream of a shard: mmap for plain files, decompressed for GZIP."""
    try:
        with open(path, "rb") as f:
            head = f.read(2)
            if head == _GZIP_MAGIC:
                f.seek(0)
                try:
                    return gzip.decompress(f.read())
                except (OSError, EOFError) as e:  # truncated / corrupt gzip stream
                    raise ShardError(str(path), f"corrupt GZIP stream: {e}") from None
            size = os.fstat(f.fileno()).st_size
            if size == 0:
                return b""
            return mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)
    except ShardError:
        raise
    except OSError as e:
        raise ShardError(str(path), f"cannot read: {e.strerror or e}") from None


def read_records(path: str | os.PathLike, check_crc: bool = True,
                 skip_corrupt: bool = False) -> Iterator[RawRecord]:
    """Yield every record of a TFRecord shard, checking both CRCs.

    Raises:
        ShardError: naming the file, record index and byte offset, for a truncated record,
            a CRC mismatch or an unreadable file. An empty file yields nothing.
    With `skip_corrupt`, a record whose data CRC fails is yielded with its `error` and reading
    goes on (its length header was intact); a bad header or a truncation cannot be stepped
    over, so it is yielded as the last record, its error saying the rest is unreadable.
    An unreadable file still raises.
    """
    for record in _read_records(path, check_crc):
        if record.error is None:
            yield record
        elif skip_corrupt:
            yield record
            if "data CRC" not in record.error.cause:
                return
        else:
            raise record.error


def _read_records(path: str | os.PathLike, check_crc: bool) -> Iterator[RawRecord]:
    path = Path(path)
    buf = _open_bytes(path)
    view = memoryview(buf)
    size = len(buf)
    pos = 0
    index = 0
    try:
        while pos < size:
            if size - pos < _HEADER.size:
                yield _bad(path, f"truncated record header ({size - pos} of 12 bytes)", pos, index)
                return
            length, length_crc = _HEADER.unpack_from(buf, pos)
            if check_crc and masked_crc32c(view[pos:pos + 8]) != length_crc:
                yield _bad(path, "length CRC mismatch (corrupt header)", pos, index)
                return
            start = pos + _HEADER.size
            end = start + length
            if end + _FOOTER.size > size:
                yield _bad(path, f"truncated record: {length} data bytes announced, "
                           f"{max(0, size - start - _FOOTER.size)} present", pos, index)
                return
            data = bytes(view[start:end])
            (data_crc,) = _FOOTER.unpack_from(buf, end)
            if check_crc and masked_crc32c(data) != data_crc:
                yield _bad(path, "data CRC mismatch (corrupt record)", pos, index)
            else:
                yield RawRecord(index, pos, data)
            pos = end + _FOOTER.size
            index += 1
    finally:
        view.release()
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
