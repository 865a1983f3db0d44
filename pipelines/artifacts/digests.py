"""Input digests: ``[{"path", "size", "digest"}]`` records of raw input files, with a
digest cache keyed by (path, size, mtime, inode) so that unchanged shards are not re-read."""

from __future__ import annotations

import json
import logging
import os
from collections.abc import Iterable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

from pipelines.artifacts.errors import ArtifactError
from pipelines.artifacts.fingerprints import sha256_file
from pipelines.artifacts.fsutil import atomic_write_bytes

log = logging.getLogger(__name__)

DIGEST_CACHE_NAME = ".digest_cache.json"


def describe_files(paths: Iterable[str | os.PathLike[str]], *,
                   base: str | os.PathLike[str] | None = None,
                   digest_cache: str | os.PathLike[str] | None = None) -> list[dict[str, Any]]:
    """``[{"path", "size", "digest"}]`` for raw input files, sorted by path.

    ``path`` is relative to ``base`` (posix) when given, else as passed. ``digest`` is the hex
    sha256 of the content. With ``digest_cache`` (a JSON file), digests of files whose
    (absolute path, size, mtime_ns, inode) did not change are reused instead of re-read.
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
    changed = False
    records = []
    paths = [Path(p) for p in paths]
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
        # hashlib releases the GIL on large buffers: threads hash several shards at once.
        with ThreadPoolExecutor(max_workers=min(len(missing), os.cpu_count() or 1)) as pool:
            futures = {p: pool.submit(sha256_file, p) for p in missing}
            for p, future in futures.items():
                try:
                    digest = future.result()
                except OSError as e:
                    raise ArtifactError(f"cannot read input {p}: {e.strerror or e}") from e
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
    if cache_path is not None and changed:
        try:
            atomic_write_bytes(cache_path, json.dumps(
                {"version": 1, "entries": cache}, sort_keys=True).encode())
        except OSError as e:  # only a cache: never fatal
            log.debug("digest cache %s not written: %s", cache_path, e)
    records.sort(key=lambda r: r["path"])
    return records
