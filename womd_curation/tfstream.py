"""TFRecord framing over a stream: shards in object storage, read without downloading them.

The same records, indices, offsets and errors as :func:`womd_curation.tfrecord.read_records`
on a local copy (CRC checks, GZIP, truncation, resynchronisation behind corrupt bytes), but
the bytes arrive as large sequential chunks (:class:`womd_curation.storage.ChunkReader`,
with read-ahead) and only a window from the current record on is kept: memory is a few
chunks plus the largest record, not the shard.

A connection that drops is retried (bounded, with backoff) where the caller allows it;
when the retries are spent the shard ends with a record error naming the URL, the record's
offset and the object byte that could not be read, exactly like a truncation: never a
silently short shard.
"""

from __future__ import annotations

import struct
import zlib
from collections.abc import Iterator

from womd_curation.errors import ShardError
from womd_curation.storage import ChunkReader, ConnectionLost, redact
from womd_curation.framing import (_FOOTER, _GZIP_MAGIC, _HEADER, _RESYNC_BLOCK, RawRecord,
                                   _header_at, header_candidates, masked_crc32c)

_GZIP_PIECE = 64  # bytes fed at a time to salvage what precedes a corrupt GZIP block


class _Window:
    """Uncompressed stream bytes [base, end) of one object, filled on demand."""

    def __init__(self, source: ChunkReader) -> None:
        self.source = source
        self.buf = b""
        self.base = 0
        self.eof = False
        self.read_error: ConnectionLost | None = None
        self.gzip_error: str | None = None
        self._gzip: bool | None = None  # unknown until the first chunk
        self._d = None  # the current GZIP member's decompressor

    @property
    def end(self) -> int:
        return self.base + len(self.buf)

    @property
    def done(self) -> bool:
        return self.eof or self.read_error is not None

    def fill(self, end: int, keep_from: int) -> None:
        """Read until the window reaches ``end`` (or the stream ends, or a read fails),
        forgetting the bytes before ``keep_from``."""
        if keep_from > self.base:
            self.buf = self.buf[keep_from - self.base:]
            self.base = keep_from
        parts: list[bytes] = []
        have = self.end
        while have < end and not self.done:
            try:
                chunk = self.source.next_chunk()  # a 404 / 403 raises from here
            except ConnectionLost as e:
                self.read_error = e
                break
            if self._gzip is None:
                self._gzip = chunk[:2] == _GZIP_MAGIC
            if not chunk:
                self._finish(parts)
                break
            out = self._inflate(chunk) if self._gzip else [chunk]
            parts.extend(out)
            have += sum(map(len, out))
        if parts:
            self.buf += b"".join(parts)

    def _inflate(self, chunk: bytes) -> list[bytes]:
        out: list[bytes] = []
        while chunk and self.gzip_error is None:
            if self._d is None:
                chunk = chunk.lstrip(b"\x00")  # zero padding between/after members is legal
                if not chunk:
                    break
                self._d = zlib.decompressobj(wbits=31)
            saved = self._d.copy()
            try:
                out.append(self._d.decompress(chunk))
            except zlib.error as e:
                self._d = saved
                for i in range(0, len(chunk), _GZIP_PIECE):
                    try:
                        out.append(self._d.decompress(chunk[i:i + _GZIP_PIECE]))
                    except zlib.error:
                        break
                self.gzip_error = f"corrupt GZIP stream ({e})"
                self.eof = True  # nothing behind a corrupt block can be decompressed
                break
            if self._d.eof:
                chunk, self._d = self._d.unused_data, None
            else:
                chunk = b""
        return out

    def _finish(self, parts: list[bytes]) -> None:
        self.eof = True
        if self._gzip and self._d is not None and self.gzip_error is None:
            parts.append(self._d.flush())
            self.gzip_error = "corrupt GZIP stream (it ends before its end-of-stream marker)"


def read_stream_records(url: str, check_crc: bool = True, resync: bool = False,
                        retries: int = 0) -> Iterator[RawRecord]:
    """Every record of the object at ``url`` (see ``tfrecord.read_records``); errors are
    yielded as records with ``error`` set, the caller decides whether to raise them.
    A missing object or a refused read (404 / 403) raises ShardError naming the URL."""
    name = redact(url)
    with ChunkReader(url, retries=retries) as source:
        w = _Window(source)
        pos = index = 0
        while True:
            w.fill(pos + _HEADER.size, keep_from=pos)
            if w.end <= pos and w.done:
                break
            length = None
            if w.end - pos >= _HEADER.size:
                (length,) = struct.unpack_from("<Q", w.buf, pos - w.base)
                header_ok = (not check_crc or masked_crc32c(w.buf[pos - w.base:pos - w.base + 8])
                             == struct.unpack_from("<I", w.buf, pos - w.base + 8)[0])
                if header_ok:
                    w.fill(pos + _HEADER.size + length + _FOOTER.size, keep_from=pos)
            cause = _frame_problem(w, pos, length, check_crc)
            if cause is not None:
                if w.read_error is not None and "truncated" in cause:  # the read broke
                    e = w.read_error
                    yield RawRecord(index, pos, b"", ShardError(
                        name, f"{e.cause}, reading object byte {e.offset}", pos, index))
                    return
                nxt = _stream_resync(w, pos + 1) if resync and check_crc else None
                if nxt is not None:
                    cause += f"; {nxt - pos} bytes skipped to the next intact record at byte {nxt}"
                elif w.read_error is not None:
                    e = w.read_error
                    cause += f"; {e.cause}, reading object byte {e.offset}"
                elif w.gzip_error is not None and "truncated" in cause:
                    cause = f"{w.gzip_error} after {w.end} uncompressed bytes: {cause}"
                    w.gzip_error = None
                elif resync and check_crc and "truncated" not in cause:
                    cause += f"; no intact record in the {w.end - pos} bytes to the end of the file"
                yield RawRecord(index, pos, b"", ShardError(name, cause, pos, index))
                if nxt is None:
                    return
                pos, index = nxt, index + 1
                continue
            start = pos - w.base + _HEADER.size
            data = w.buf[start:start + length]
            (data_crc,) = _FOOTER.unpack_from(w.buf, start + length)
            if check_crc and masked_crc32c(data) != data_crc:
                yield RawRecord(index, pos, b"", ShardError(
                    name, "data CRC mismatch (corrupt record)", pos, index))
            else:
                yield RawRecord(index, pos, data)
            pos += _HEADER.size + length + _FOOTER.size
            index += 1
        if w.read_error is not None and w.end == pos:  # the stream broke at a record boundary
            e = w.read_error
            yield RawRecord(index, pos, b"", ShardError(
                name, f"{e.cause}, reading object byte {e.offset}", pos, index))
        elif w.gzip_error is not None:
            yield RawRecord(index, w.end, b"", ShardError(
                name, f"{w.gzip_error} after {w.end} uncompressed bytes", w.end, index))


def _frame_problem(w: _Window, pos: int, length: int | None, check_crc: bool) -> str | None:
    """What is wrong with the record at ``pos`` (the window holds what there is of it)."""
    avail = w.end - pos
    if avail < _HEADER.size:
        return f"truncated record header ({avail} of 12 bytes)"
    if check_crc:
        local = pos - w.base
        _, cause = _header_at(w.buf, local, len(w.buf))
        return cause
    if pos + _HEADER.size + length + _FOOTER.size > w.end:
        return f"truncated record: {length} data bytes announced"
    return None


def _stream_resync(w: _Window, start: int) -> int | None:
    """The first position >= start where an intact record begins (both CRCs), reading on
    as far as needed; None at the end of the stream (or where it broke)."""
    lo = start
    while True:
        w.fill(lo + _RESYNC_BLOCK + _HEADER.size, keep_from=lo)
        last = w.end - _HEADER.size  # candidates whose header is in the window
        if last < lo:
            return None
        buf, base = w.buf, w.base
        for cand in header_candidates(buf, lo - base, last - base):
            cand += base
            (length,) = struct.unpack_from("<Q", buf, cand - base)
            end = cand + _HEADER.size + length + _FOOTER.size
            w.fill(end, keep_from=lo)
            if w.end < end:
                continue  # cut short: not an intact record
            s = cand - w.base + _HEADER.size
            (data_crc,) = _FOOTER.unpack_from(w.buf, s + length)
            if masked_crc32c(w.buf[s:s + length]) == data_crc:
                return cand
        if w.done and w.end - _HEADER.size <= last:
            return None
        lo = last + 1


__all__ = ["read_stream_records"]
