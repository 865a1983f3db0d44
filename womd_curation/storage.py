"""Shards in object storage: fsspec URLs (``s3://``, ``gs://``, any fsspec protocol).

A plain path or a ``file://`` URL is a local file and is read as before (mmap); anything else
with a ``scheme://`` is opened through fsspec. The cloud filesystems are optional extras
(``[s3]``: s3fs, ``[gcs]``: gcsfs); credentials and endpoints come from those libraries' own
environment and config files (``AWS_*`` variables and ``~/.aws``, ``GOOGLE_APPLICATION_
CREDENTIALS`` / gcloud, fsspec's ``FSSPEC_<PROTOCOL>_<KEY>`` variables), never from the
project's config or manifests.

Reads stream: :class:`ChunkReader` issues large sequential range requests
(:data:`CHUNK_BYTES` each) and keeps the next one in flight on a thread while the caller
works on the current one, so at most a few chunks are in memory, whatever the object's size.
"""

from __future__ import annotations

import os
import queue
import re
import threading
import time
from collections.abc import Callable
from typing import Any

from womd_curation.errors import NoShardsError, ShardError

CHUNK_BYTES = 8 * 2**20  # one range request
READ_AHEAD = 2  # chunks requested ahead of the one being consumed
# A dropped connection (only where the caller allows retries): attempts after the first,
# and the first wait, doubling each time (0.5 + 1 + 2 s = 3.5 s at most in all).
RETRIES = 3
BACKOFF_S = 0.5

_SCHEME = re.compile(r"^([A-Za-z][A-Za-z0-9+.\-]*)://")
_EXTRAS = {"s3": "s3", "s3a": "s3", "gs": "gcs", "gcs": "gcs"}


def is_url(spec: str | os.PathLike) -> bool:
    """True for an fsspec URL other than ``file://`` (those are local paths)."""
    m = _SCHEME.match(str(spec))
    return bool(m) and m.group(1).lower() not in ("file", "local")


def local_path(spec: str | os.PathLike) -> str:
    """A local path for a plain path or a ``file://`` URL (the URL's scheme stripped)."""
    text = str(spec)
    m = _SCHEME.match(text)
    if m and m.group(1).lower() in ("file", "local"):
        return text[m.end():]
    return text


def scheme(url: str) -> str:
    m = _SCHEME.match(url)
    return m.group(1).lower() if m else "file"


def redact(url: str) -> str:
    """The URL without any ``user:password@`` part (never recorded or printed)."""
    return re.sub(r"^([A-Za-z][A-Za-z0-9+.\-]*://)[^/@]*@", r"\1", url)


def join(root: str, rel: str) -> str:
    """``root/rel`` for a URL or a path (a URL's ``//`` is kept)."""
    if not is_url(root):
        return os.path.join(local_path(root), rel)
    return root.rstrip("/") + "/" + rel.lstrip("/")


def filesystem(url: str) -> tuple[Any, str]:
    """(fsspec filesystem, path inside it) for a URL; a missing extra is a one-line error."""
    try:
        import fsspec
        from fsspec.core import url_to_fs
    except ImportError:  # pragma: no cover - fsspec comes with dask
        raise NoShardsError(f"{redact(url)}: reading URLs needs fsspec") from None
    try:
        return url_to_fs(url)
    except (ImportError, ValueError) as e:
        proto = scheme(url)
        extra = _EXTRAS.get(proto)
        hint = (f"pip install 'efficient-virtuoso[{extra}]'" if extra else
                f"install the fsspec implementation of {proto}://")
        known = proto in fsspec.available_protocols()
        raise NoShardsError(f"{redact(url)}: cannot open {proto}:// URLs "
                            f"({'' if known else 'unknown protocol; '}{hint}; {e})") from None


def has_magic(path: str) -> bool:
    return any(c in path for c in "*?[")


def url_of(fs: Any, path: str) -> str:
    """The URL of a path inside ``fs`` (``fs.unstrip_protocol``)."""
    return fs.unstrip_protocol(path)


class ConnectionLost(ShardError):
    """Reading an object failed on a dropped or timed-out connection (after the retries)."""


def describe_error(e: BaseException) -> str:
    """A short cause for a storage exception: 404 / 403 / connection lost / other."""
    text = " ".join(str(e).split()) or type(e).__name__
    if isinstance(e, FileNotFoundError):
        return f"no such object or bucket ({text})"
    if isinstance(e, PermissionError):
        return f"access denied ({text})"
    return f"read failed: {type(e).__name__}: {text}"


def is_retryable(e: BaseException) -> bool:
    """A dropped or timed-out connection (worth retrying), not a missing object or a 403."""
    if isinstance(e, (FileNotFoundError, PermissionError, IsADirectoryError, NotADirectoryError)):
        return False
    return isinstance(e, (OSError, TimeoutError, EOFError)) or any(
        k in type(e).__name__ for k in ("Payload", "Connection", "Disconnected", "Timeout",
                                        "IncompleteRead", "Protocol"))


class ChunkReader:
    """Sequential chunks of one object, with read-ahead and bounded retries.

    ``next_chunk()`` returns the next ``CHUNK_BYTES`` (fewer at the end, ``b""`` after it).
    A failed request is retried ``retries`` times (reopening the object at the same byte,
    waiting ``BACKOFF_S`` doubling) when the error is a dropped connection; then, or for any
    other error, :class:`ShardError` names the URL and the byte offset of the failed read.
    ``bytes_read`` counts the bytes received.
    """

    def __init__(self, url: str, *, retries: int = 0, chunk_bytes: int | None = None,
                 read_ahead: int = READ_AHEAD, backoff_s: float | None = None,
                 sleep: Callable[[float], None] = time.sleep) -> None:
        self.url = redact(url)
        self.fs, self.path = filesystem(url)
        self.retries = retries
        self.chunk_bytes = CHUNK_BYTES if chunk_bytes is None else chunk_bytes
        self.backoff_s = BACKOFF_S if backoff_s is None else backoff_s
        self.sleep = sleep
        self.bytes_read = 0
        self.tries = 0
        self._queue: queue.Queue = queue.Queue(maxsize=max(1, read_ahead))
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._produce, daemon=True)
        self._thread.start()

    def _open(self, offset: int):
        f = self.fs.open(self.path, "rb", block_size=self.chunk_bytes, cache_type="none")
        if offset:
            f.seek(offset)
        return f

    def _produce(self) -> None:
        offset, f, failures = 0, None, 0
        try:
            while not self._stop.is_set():
                try:
                    if f is None:
                        f = self._open(offset)
                    chunk = f.read(self.chunk_bytes)
                except Exception as e:  # noqa: BLE001 - mapped to one line below
                    if f is not None:
                        try:
                            f.close()
                        except Exception:  # noqa: BLE001
                            pass
                        f = None
                    if is_retryable(e) and failures < self.retries:
                        self.sleep(self.backoff_s * 2 ** failures)
                        failures += 1
                        continue
                    tries = f" (after {failures + 1} tries)" if failures else ""
                    kind = ConnectionLost if is_retryable(e) else ShardError
                    self._put(kind(self.url, describe_error(e) + tries, offset))
                    return
                self.tries = failures
                if not chunk:
                    self._put(b"")
                    return
                offset += len(chunk)
                self.bytes_read += len(chunk)
                self._put(chunk)
        finally:
            if f is not None:
                f.close()

    def _put(self, item) -> None:
        while not self._stop.is_set():
            try:
                self._queue.put(item, timeout=0.1)
                return
            except queue.Full:
                continue

    def next_chunk(self) -> bytes:
        item = self._queue.get()
        if isinstance(item, ShardError):
            self._queue.put(item)  # every later call gets the same error
            raise item
        if item == b"":
            self._queue.put(item)
        return item

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)

    def __enter__(self) -> ChunkReader:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def object_info(url: str) -> dict[str, Any]:
    """fsspec's ``info`` of one object; NoShardsError naming the URL when it cannot be had."""
    fs, path = filesystem(url)
    try:
        return fs.info(path)
    except Exception as e:  # noqa: BLE001
        raise NoShardsError(f"{redact(url)}: {describe_error(e)}") from None


def list_objects(url: str) -> dict[str, dict[str, Any]]:
    """``{url: info}`` of every object under a URL (recursively), or of the one object it
    names; the listing's metadata (size, ETag / generation) costs no object reads."""
    fs, path = filesystem(url)
    try:
        fs.invalidate_cache()  # a listing is always fresh: it decides the fingerprint
        if has_magic(path):
            found = fs.glob(path, detail=True)
        elif fs.isfile(path):
            return {url_of(fs, path): fs.info(path)}
        else:
            found = fs.find(path, detail=True)
    except Exception as e:  # noqa: BLE001
        raise NoShardsError(f"{redact(url)}: {describe_error(e)}") from None
    if not found and not has_magic(path) and not fs.exists(path):
        raise NoShardsError(f"{redact(url)}: no such object, prefix or bucket")
    return {url_of(fs, p): info for p, info in found.items() if info.get("type") != "directory"}


__all__ = ["BACKOFF_S", "CHUNK_BYTES", "ChunkReader", "ConnectionLost", "RETRIES", "describe_error",
           "filesystem", "has_magic", "is_retryable", "is_url", "join", "list_objects", "local_path",
           "object_info", "redact"]
