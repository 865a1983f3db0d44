"""TFRecord framing shared by the file reader (``tfrecord``) and the stream reader
(``tfstream``): header layout, TensorFlow's masked CRC32C, the record type, header checks and
the vectorised search for intact headers.

Buffer lifetime: ``buf`` may be the file reader's ``mmap``, which cannot be closed while any
export of it (a memoryview slice, a numpy array over it) is alive. An export held by a local
is not freed when its function returns if someone holds that frame (a traceback, a debugger,
Dask's sampling profiler), so these helpers take bytes (``buf[a:b]``) where they need bytes,
and the one numpy view over ``buf`` (:func:`_block_candidates`) is deleted before its
function returns or raises: nothing here outlives the call that made it.
"""

from __future__ import annotations

import functools
import struct
from collections.abc import Iterator
from dataclasses import dataclass

import google_crc32c
import numpy as np

from womd_curation.errors import ShardError

_HEADER = struct.Struct("<QI")
_FOOTER = struct.Struct("<I")
_MASK_DELTA = 0xA282EAD8
_GZIP_MAGIC = b"\x1f\x8b"
_RESYNC_BLOCK = 1 << 22  # candidate positions examined per numpy pass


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


def _header_at(buf, pos: int, size: int) -> tuple[int | None, str | None]:
    """(data length, None) if an intact header starts at pos, else (None, cause).
    ``buf``: bytes or an mmap (its slices are bytes: no export of the map is made)."""
    if size - pos < _HEADER.size:
        return None, f"truncated record header ({size - pos} of 12 bytes)"
    length, length_crc = _HEADER.unpack_from(buf, pos)
    if masked_crc32c(buf[pos:pos + 8]) != length_crc:
        return None, "length CRC mismatch (corrupt header)"
    if pos + _HEADER.size + length + _FOOTER.size > size:
        return None, (f"truncated record: {length} data bytes announced, "
                      f"{max(0, size - pos - _HEADER.size - _FOOTER.size)} present")
    return length, None


@functools.cache
def _crc8_tables() -> tuple[int, np.ndarray]:
    """CRC32C of 8-byte messages as table lookups: CRC is affine over GF(2) for a fixed
    length, so crc(m) = crc(0^8) ^ T[0][m0] ^ ... ^ T[7][m7] with T[k][b] = crc(b at k) ^
    crc(0^8). Returns (crc(0^8), T (8, 256) uint32)."""
    zero = google_crc32c.value(bytes(8))
    tables = np.zeros((8, 256), np.uint32)
    for k in range(8):
        for b in range(256):
            m = bytearray(8)
            m[k] = b
            tables[k, b] = google_crc32c.value(bytes(m)) ^ zero
    return zero, tables


def header_candidates(buf, start: int, last: int) -> Iterator[int]:
    """Positions in [start, last] whose 12 bytes are an intact record header (length < 4 GiB,
    length CRC matching), in order; ``buf`` must hold 12 bytes from ``last`` on.

    Between two positions (suspended, closed early or dropped) the generator holds no view
    of ``buf``: only the integer positions of the current block."""
    for lo in range(start, last + 1, _RESYNC_BLOCK):
        yield from _block_candidates(buf, lo, min(_RESYNC_BLOCK, last + 1 - lo))


def _block_candidates(buf, lo: int, n: int) -> list[int]:
    """The header positions among [lo, lo + n) (see :func:`header_candidates`)."""
    zero, tables = _crc8_tables()
    w = np.frombuffer(buf, np.uint8, n + _HEADER.size - 1, lo)  # the only view of buf here
    try:
        high = w[4:4 + n] | w[5:5 + n] | w[6:6 + n] | w[7:7 + n]
        rest = (w[0:n] | w[1:1 + n] | w[2:2 + n] | w[3:3 + n] | w[8:8 + n] | w[9:9 + n]
                | w[10:10 + n] | w[11:11 + n])
        # (12 zero bytes are never a header: crc(0^8) is not 0; this skips zero-filled runs)
        idx = np.flatnonzero((high == 0) & (rest != 0))
        if not idx.size:
            return []
        crc = np.full(idx.size, zero, np.uint32)
        for k in range(4):  # bytes 4..7 are zero: their table entries are 0
            crc ^= tables[k][w[idx + k]]  # (fancy indexing copies: no view of buf)
        masked = ((crc >> np.uint32(15)) | (crc << np.uint32(17))) + np.uint32(_MASK_DELTA)
        stored = (w[idx + 8].astype(np.uint32) | (w[idx + 9].astype(np.uint32) << 8)
                  | (w[idx + 10].astype(np.uint32) << 16) | (w[idx + 11].astype(np.uint32) << 24))
        return (idx[masked == stored] + lo).tolist()
    finally:
        # Not left to the frame's end: a frame object held elsewhere (a traceback, a
        # profiler's sample) would keep w, hence an export of buf, alive.
        del w


__all__ = ["RawRecord", "header_candidates", "masked_crc32c"]
