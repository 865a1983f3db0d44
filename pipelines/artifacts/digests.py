"""Input digests: ``[{"path", "size", "digest"}]`` records of raw input files, with a
digest cache keyed by (path, size, mtime, inode) so that unchanged shards are not re-read.

Objects in object storage (fsspec URLs) are identified by the metadata the store keeps
instead, where it has a content identity, so that fingerprinting them reads no object bytes:

=========  ==================  ============================================================
store      ``identity_kind``   ``identity``
=========  ==================  ============================================================
s3://      ``s3-etag``         the ETag (MD5 of the content, or of its parts for a multipart
                               upload; a new one for every write), ``@VersionId`` appended
                               in a versioned bucket
gs://      ``gcs-generation``  ``generation:md5Hash`` (``crc32c`` for composite objects,
                               which have no MD5); the generation changes on every write
abfs://    ``azure-etag``      the ETag (changes on every write)
other      ``sha256``          sha256 of the content, computed by the tasks that read the
                               objects (on the workers), cached by (URL, size, modified time)
=========  ==================  ============================================================

An object-store record is ``{"path", "size", "url", "identity_kind", "identity"}`` (the URL
without credentials; credentials are never recorded). Local records are unchanged (and so
are the fingerprints of local inputs).
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
from collections.abc import Callable, Iterable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

from pipelines.artifacts.errors import ArtifactError
from pipelines.artifacts.fingerprints import sha256_file
from pipelines.artifacts.fsutil import atomic_write_bytes
from womd_curation import storage

log = logging.getLogger(__name__)

DIGEST_CACHE_NAME = ".digest_cache.json"


Hasher = Callable[[list[str]], list[str]]
"""Computes the sha256 of files or object URLs (e.g. as Dask tasks where the inputs are),
in the order given."""


def sha256_input(path: str) -> str:
    """Hex sha256 of a local file or of an object at an fsspec URL (streamed)."""
    if not storage.is_url(path):
        return sha256_file(storage.local_path(path))
    h = hashlib.sha256()
    with storage.ChunkReader(path, retries=storage.RETRIES) as reader:
        while chunk := reader.next_chunk():
            h.update(chunk)
    return h.hexdigest()


def describe_files(paths: Iterable[str | os.PathLike[str]], *,
                   base: str | os.PathLike[str] | None = None,
                   digest_cache: str | os.PathLike[str] | None = None,
                   hasher: Hasher | None = None) -> list[dict[str, Any]]:
    """``[{"path", "size", "digest"}]`` for raw input files, sorted by path.

    ``path`` is relative to ``base`` (posix) when given, else as passed. ``digest`` is the hex
    sha256 of the content. With ``digest_cache`` (a JSON file), digests of files whose
    (absolute path, size, mtime_ns, inode) did not change are reused instead of re-read.
    ``hasher`` computes the digests that are not cached (default: threads here).
    Object URLs get the records of the module docstring: only their metadata is read (one
    listing of ``base``), except in stores without a content identity.
    Raises ArtifactError naming a file that cannot be read.
    """
    cache: dict[str, Any] = {}
    cache_path = Path(digest_cache) if digest_cache is not None else None
    if cache_path is not None:
        try:
            loaded = json.loads(cache_path.read_text())
            if isinstance(loaded, dict) and loaded.get("version") == 1:
                cache = dict(loaded.get("entries", {}))
        except (OSError, ValueError):
            cache = {}
    paths = list(paths)
    urls = [str(p) for p in paths if storage.is_url(p)]
    if urls:
        if len(urls) != len(paths):
            raise ArtifactError("inputs mix object URLs and local files")
        records, changed = _describe_objects(urls, base, cache, hasher)
        _save_cache(cache_path, cache, changed)
        return records
    changed = False
    records = []
    paths = [Path(storage.local_path(p)) for p in paths]
    stats = {}
    for p in paths:
        try:
            st = p.stat()
        except OSError as e:
            raise ArtifactError(f"cannot read input {p}: {e.strerror or e}") from e
        key = str(p.resolve())
        stamp = [st.st_size, st.st_mtime_ns, st.st_ino]
        hit = cache.get(key)
        stats[p] = (st, key, stamp, hit[3] if isinstance(hit, list) and len(hit) == 4
                    and hit[:3] == stamp else None)
    missing = [p for p in paths if stats[p][3] is None]
    if missing:
        try:
            digests = _hash_all([str(p) for p in missing], hasher)
        except OSError as e:
            raise ArtifactError(f"cannot read input {e.filename or ''}: "
                                f"{e.strerror or e}") from e
        for p, digest in zip(missing, digests):
            st, key, stamp, _ = stats[p]
            cache[key] = [*stamp, digest]
            stats[p] = (st, key, stamp, digest)
            changed = True
    for p in paths:
        st, _, _, digest = stats[p]
        if base is not None:
            try:
                rel = Path(os.path.abspath(p)).relative_to(os.path.abspath(base)).as_posix()
            except ValueError:
                raise ArtifactError(f"input {p} is not under {base}") from None
        else:
            rel = str(p)
        records.append({"path": rel, "size": st.st_size, "digest": digest})
    _save_cache(cache_path, cache, changed)
    records.sort(key=lambda r: r["path"])
    return records


def _hash_all(paths: list[str], hasher: Hasher | None) -> list[str]:
    if hasher is not None:
        return list(hasher(paths))
    # hashlib releases the GIL on large buffers: threads hash several shards at once.
    with ThreadPoolExecutor(max_workers=min(len(paths), os.cpu_count() or 1)) as pool:
        return list(pool.map(sha256_input, paths))


def _save_cache(cache_path: Path | None, cache: dict[str, Any], changed: bool) -> None:
    if cache_path is not None and changed:
        try:
            atomic_write_bytes(cache_path, json.dumps(
                {"version": 1, "entries": cache}, sort_keys=True).encode())
        except OSError as e:  # only a cache: never fatal
            log.debug("digest cache %s not written: %s", cache_path, e)


def object_identity(url: str, info: dict[str, Any]) -> tuple[str, str] | None:
    """(identity_kind, identity) from an object's listing metadata, or None where the store
    keeps no content identity (see the module docstring)."""
    proto = storage.scheme(url)
    if proto in ("s3", "s3a"):
        etag = info.get("ETag") or info.get("etag")
        if etag:
            version = info.get("VersionId")
            return "s3-etag", str(etag).strip('"') + (f"@{version}" if version else "")
    elif proto in ("gs", "gcs"):
        gen = info.get("generation")
        if gen not in (None, ""):
            check = info.get("md5Hash") or info.get("crc32c")
            return "gcs-generation", f"{gen}:{check}" if check else str(gen)
    elif proto in ("abfs", "abfss", "az"):
        etag = info.get("etag") or info.get("ETag")
        if etag:
            return "azure-etag", str(etag).strip('"')
    return None


def _modified(info: dict[str, Any]) -> str | None:
    for k in ("LastModified", "last_modified", "mtime", "updated", "modified", "created"):
        if info.get(k) not in (None, ""):
            return str(info[k])
    return None


def _describe_objects(urls: list[str], base: str | os.PathLike[str] | None,
                      cache: dict[str, Any], hasher: Hasher | None
                      ) -> tuple[list[dict[str, Any]], bool]:
    """Records of objects from their metadata (one listing of ``base``, else one ``info``
    each); the sha256 of those without a content identity (cached by URL, size, modified)."""
    base = str(base).rstrip("/") if base is not None else None
    listed = storage.list_objects(base) if base is not None and storage.is_url(base) else {}
    records, todo, changed = {}, [], False
    for url in urls:
        info = listed.get(url) or storage.object_info(url)
        size = int(info.get("size") or 0)
        rel = url
        if base is not None:
            if not url.startswith(base + "/"):
                raise ArtifactError(f"input {storage.redact(url)} is not under "
                                    f"{storage.redact(base)}")
            rel = url[len(base) + 1:]
        rec = {"path": rel, "size": size, "url": storage.redact(url)}
        ident = object_identity(url, info)
        if ident is None:
            stamp = [size, _modified(info)]
            hit = cache.get(url) if stamp[1] is not None else None
            if isinstance(hit, list) and len(hit) == 3 and hit[:2] == stamp:
                ident = ("sha256", hit[2])
            else:
                todo.append((url, stamp))
        if ident is not None:
            rec |= {"identity_kind": ident[0], "identity": ident[1]}
        records[url] = rec
    if todo:
        for (url, stamp), digest in zip(todo, _hash_all([u for u, _ in todo], hasher)):
            records[url] |= {"identity_kind": "sha256", "identity": digest}
            if stamp[1] is not None:
                cache[url] = [*stamp, digest]
                changed = True
    return sorted(records.values(), key=lambda r: r["path"]), changed
