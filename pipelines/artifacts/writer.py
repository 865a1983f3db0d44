"""The writer of one artifact: its lock, the staging folder, partial results, the atomic commit."""

from __future__ import annotations

import fcntl
import json
import logging
import os
import re
import shutil
import time
import uuid
from collections.abc import Callable, Mapping
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from pipelines.artifacts.errors import ArtifactError, ArtifactExistsError, ArtifactLockedError
from pipelines.artifacts.fingerprints import canon, fingerprint, package_versions
from pipelines.artifacts.fsutil import (STORAGE_ERRNOS, TMP_PREFIX, atomic_write, fsync_dir,
                                        hash_and_sync, link_or_copy, remove_path, scan_files,
                                        storage_error)
from pipelines.artifacts.manifest import MANIFEST_NAME, Manifest, artifact_dir, read_manifest

log = logging.getLogger(__name__)

KEY_RE = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9._=+-]*$")


class ArtifactWriter:
    """Exclusive, resumable writer of one artifact. Use as ``with store.writer(s, fp) as w:``.

    On entry it takes the lock ``ROOT/<stage>/.<fp>.lock`` (waiting, with one log line, or
    raising ArtifactLockedError when ``wait=False`` / after ``timeout`` seconds). Then:

    - ``existing`` is the manifest if the artifact is already committed (e.g. by the process
      we waited for): the caller should return it. Committing again raises
      ArtifactExistsError unless ``force``.
    - Partials committed by an earlier, crashed run are kept (``force`` discards them);
      stray temporary files are removed; ``out_dir`` starts empty.

    Leaving the block with an exception commits nothing and keeps the partials; a storage
    OSError (disk full, read-only, permission, file too large) becomes an ArtifactError.
    """

    def __init__(self, root: str | os.PathLike[str], stage: str, fp: str, *, wait: bool = True,
                 timeout: float | None = None, force: bool = False) -> None:
        self.root = Path(root)
        self.stage = stage
        self.fingerprint = fp
        self.final_dir = artifact_dir(self.root, stage, fp)
        self.stage_dir = self.final_dir.parent
        self.lock_path = self.stage_dir / f".{fp}.lock"
        self.work_dir = self.stage_dir / f".{fp}.partial"
        self.parts_dir = self.work_dir / "parts"
        self.out_dir = self.work_dir / "out"
        self.wait = wait
        self.timeout = timeout
        self.force = force
        self.existing: Manifest | None = None
        self.committed: Manifest | None = None
        self._fd: int | None = None
        self._t0 = 0.0

    @property
    def ref(self) -> str:
        return f"{self.stage}@{self.fingerprint}"

    # -- lock ------------------------------------------------------------------------------

    def _lock(self) -> None:
        try:
            self.stage_dir.mkdir(parents=True, exist_ok=True)
            fd = os.open(self.lock_path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as e:
            raise storage_error(f"cannot open the artifact store for {self.ref}", e,
                                 self.stage_dir) from e
        try:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                holder = self._holder(fd)
                if not self.wait:
                    raise ArtifactLockedError(
                        f"{self.ref} is being written by another process{holder} "
                        f"(lock {self.lock_path}); try again when it has finished") from None
                log.warning("waiting for %s: another process%s is writing it (lock %s)",
                            self.ref, holder, self.lock_path)
                self._wait_lock(fd, holder)
            os.ftruncate(fd, 0)
            os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        except BaseException:
            os.close(fd)
            raise
        self._fd = fd

    def _wait_lock(self, fd: int, holder: str) -> None:
        if self.timeout is None:
            fcntl.flock(fd, fcntl.LOCK_EX)
            return
        deadline = time.monotonic() + self.timeout
        while True:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                return
            except BlockingIOError:
                if time.monotonic() >= deadline:
                    raise ArtifactLockedError(
                        f"timed out after {self.timeout:g} s waiting for {self.ref}: another "
                        f"process{holder} holds {self.lock_path}") from None
                time.sleep(0.05)

    @staticmethod
    def _holder(fd: int) -> str:
        try:
            pid = os.pread(fd, 32, 0).decode().strip()
        except (OSError, UnicodeDecodeError):
            pid = ""
        return f" (pid {pid})" if pid.isdigit() else ""

    def _unlock(self) -> None:
        if self._fd is not None:
            try:
                fcntl.flock(self._fd, fcntl.LOCK_UN)
            finally:
                os.close(self._fd)
                self._fd = None

    # -- context -----------------------------------------------------------------------------

    def __enter__(self) -> ArtifactWriter:
        self._lock()
        try:
            self._t0 = time.monotonic()
            self._recover_trash()
            try:
                self.existing = read_manifest(self.root, self.stage, self.fingerprint)
            except ArtifactError:
                self.existing = None
            if self.existing is not None and not self.force:
                if self.work_dir.exists():  # left by a crash after the final rename
                    remove_path(self.work_dir)
                return self
            if self.force and self.work_dir.exists():
                remove_path(self.work_dir)
            try:
                self.parts_dir.mkdir(parents=True, exist_ok=True)
                for p in self.parts_dir.iterdir():
                    if p.name.startswith(TMP_PREFIX):
                        remove_path(p)
                if self.out_dir.exists():
                    shutil.rmtree(self.out_dir)
                self.out_dir.mkdir()
            except OSError as e:
                raise storage_error(f"cannot prepare staging for {self.ref}", e,
                                     self.work_dir) from e
            n = len(self.partial_keys())
            if n:
                log.info("%s: resuming with %d committed partial result(s)", self.ref, n)
        except BaseException:
            self._unlock()
            raise
        return self

    def __exit__(self, exc_type: Any, exc: BaseException | None, tb: Any) -> None:
        try:
            if self.committed is None and self.out_dir.exists():
                remove_path(self.out_dir)  # rebuilt on the next run; partials are kept
            if exc is not None and self.committed is None and self.parts_dir.exists():
                log.info("%s not committed; %d partial result(s) kept in %s for resume",
                         self.ref, len(self.partial_keys()), self.parts_dir)
        finally:
            self._unlock()
        if isinstance(exc, OSError) and not isinstance(exc, ArtifactError) \
                and exc.errno in STORAGE_ERRNOS:
            raise storage_error(f"{self.ref} not committed", exc) from exc

    def _recover_trash(self) -> None:
        """A crash between the two renames of a forced replacement leaves the old version
        moved aside and nothing final: put it back. Other leftovers are removed."""
        for stale in sorted(self.stage_dir.glob(f".{self.fingerprint}.trash-*")):
            if not os.path.lexists(self.final_dir):
                try:
                    m = Manifest.from_json((stale / MANIFEST_NAME).read_text())
                    if m.ref == self.ref:
                        os.rename(stale, self.final_dir)
                        log.warning("%s: restored the version moved aside by an interrupted "
                                    "replacement", self.ref)
                        continue
                except (OSError, ArtifactError):
                    pass
            remove_path(stale)

    def _is_committed(self) -> bool:
        try:
            read_manifest(self.root, self.stage, self.fingerprint)
        except ArtifactError:
            return False
        return True

    def _check_active(self) -> None:
        if self._fd is None:
            raise ArtifactError(f"writer for {self.ref} used outside its with-block")
        if self.committed is not None:
            raise ArtifactError(f"{self.ref} is already committed by this writer")
        if self.existing is not None and not self.force:
            raise ArtifactExistsError(f"{self.ref} is already committed at {self.final_dir} "
                                      f"(see writer.existing; use force to replace it)")

    # -- partials ------------------------------------------------------------------------------

    def partial_path(self, key: str) -> Path:
        """Where the partial result ``key`` lives (a file or a directory, e.g. a Zarr group).

        Keys are one path segment: letters, digits, ``_ . - = +``, not starting with a dot.
        """
        if not isinstance(key, str) or not KEY_RE.match(key):
            raise ArtifactError(f"bad partial key {key!r} for {self.ref}")
        return self.parts_dir / key

    def has_partial(self, key: str) -> bool:
        """True iff ``key`` was committed atomically (a crash mid-write leaves it False)."""
        return os.path.lexists(self.partial_path(key))

    def partial_keys(self) -> list[str]:
        """Keys of the committed partials, sorted."""
        try:
            return sorted(p.name for p in self.parts_dir.iterdir()
                          if not p.name.startswith("."))
        except FileNotFoundError:
            return []

    def commit_partial(self, key: str, write: Callable[[Path], object]) -> Path:
        """Atomically commit a partial: ``write(tmp)`` creates a file or directory at ``tmp``;
        it is fsynced and renamed to :meth:`partial_path`. Returns that path.

        If ``write`` raises (or the process dies), no partial ``key`` exists afterwards.
        (Re-committing an existing directory partial removes the old one first: a crash in
        between leaves no partial, i.e. it is recomputed.) From a Dask worker, which does not
        hold this writer, call :func:`atomic_write` on ``str(writer.partial_path(key))``.
        """
        self._check_active()
        return atomic_write(self.partial_path(key), write, what=f"partial {key} of {self.ref}")

    def write_partial_bytes(self, key: str, data: bytes) -> Path:
        """Atomically commit ``data`` as the partial ``key``."""
        def write(tmp: Path) -> None:
            with open(tmp, "wb") as f:
                f.write(data)
        return self.commit_partial(key, write)

    def read_partial_bytes(self, key: str) -> bytes:
        return self.partial_path(key).read_bytes()

    def write_partial_json(self, key: str, obj: Any) -> Path:
        """Atomically commit a JSON value (e.g. a shard's counts) as the partial ``key``."""
        return self.write_partial_bytes(key, json.dumps(obj, sort_keys=True,
                                                        allow_nan=False).encode())

    def read_partial_json(self, key: str) -> Any:
        return json.loads(self.read_partial_bytes(key))

    def link_partial(self, key: str, rel: str) -> Path:
        """Place a committed partial (file or directory) into ``out_dir/rel`` by hard links
        (copy where links are impossible). Treat the result as read-only: it shares data
        with the partial. Returns the destination."""
        self._check_active()
        src = self.partial_path(key)
        dest = self._out_path(rel)
        if not src.exists():
            raise ArtifactError(f"no partial {key} in {self.ref}")
        try:
            dest.parent.mkdir(parents=True, exist_ok=True)
            if src.is_dir():
                shutil.copytree(src, dest, copy_function=link_or_copy)
            else:
                link_or_copy(str(src), str(dest))
        except OSError as e:
            if e.errno in STORAGE_ERRNOS:
                raise storage_error(f"cannot place partial {key} of {self.ref}", e,
                                     dest) from e
            raise
        return dest

    def _out_path(self, rel: str) -> Path:
        parts = Path(rel).parts
        if (not rel or Path(rel).is_absolute() or any(p in ("..", ".") for p in parts)
                or Path(rel).as_posix() == MANIFEST_NAME):
            raise ArtifactError(f"bad artifact file path {rel!r} for {self.ref}")
        return self.out_dir / rel

    def discard(self) -> None:
        """Remove all partials and the staged output (start over); needs the lock."""
        self._check_active()
        if self.work_dir.exists():
            remove_path(self.work_dir)
        try:
            self.parts_dir.mkdir(parents=True, exist_ok=True)
            self.out_dir.mkdir(exist_ok=True)
        except OSError as e:
            raise storage_error(f"cannot prepare staging for {self.ref}", e,
                                 self.work_dir) from e

    # -- commit --------------------------------------------------------------------------------

    def commit(self, *, schema_version: int, config: Mapping[str, Any],
               inputs: Mapping[str, Any], counts: Mapping[str, Any] | None = None,
               wall_time_s: float | None = None, extra: Mapping[str, Any] | None = None
               ) -> Manifest:
        """Digest and fsync every file in ``out_dir``, write manifest.json last, rename the
        staging directory to ``ROOT/<stage>/<fp>/``, remove the partials. Returns the manifest.

        ``fingerprint(stage, schema_version, config, inputs)`` must equal the writer's
        fingerprint. ``wall_time_s`` defaults to the time since the writer was entered.
        """
        self._check_active()
        expected = fingerprint(self.stage, schema_version, config, inputs)
        if expected != self.fingerprint:
            raise ArtifactError(f"cannot commit {self.ref}: its config and inputs give "
                                f"fingerprint {expected}")
        if not self.force and self._is_committed():
            raise ArtifactExistsError(f"{self.ref} is already committed at {self.final_dir} "
                                      f"(use force to replace it)")
        if wall_time_s is None:
            wall_time_s = time.monotonic() - self._t0

        def make(table: dict[str, dict[str, Any]]) -> Manifest:
            return Manifest(
                stage=self.stage, fingerprint=self.fingerprint, schema_version=schema_version,
                config=canon(dict(config), "config"), inputs=canon(dict(inputs), "inputs"),
                counts=canon(dict(counts or {}), "counts"), wall_time_s=float(wall_time_s),
                package_versions=dict(package_versions()),
                created=datetime.now(timezone.utc).isoformat(timespec="microseconds"),
                files=table, extra=canon(dict(extra or {}), "extra"))

        return self._seal(make)

    def commit_copy(self, manifest: Manifest) -> Manifest:
        """Commit ``out_dir`` under a manifest made elsewhere (a pulled artifact): its files
        must be exactly the manifest's (same paths, sizes and sha256), its config and inputs
        must give this fingerprint; manifest.json is written verbatim (the same bytes as at
        the source), last, and the staging directory renamed as by :meth:`commit`."""
        self._check_active()
        if manifest.ref != self.ref:
            raise ArtifactError(f"cannot commit {self.ref} under the manifest of {manifest.ref}")
        again = fingerprint(manifest.stage, manifest.schema_version, manifest.config,
                            manifest.inputs)
        if again != self.fingerprint:
            raise ArtifactError(f"cannot commit {self.ref}: its manifest's config and inputs "
                                f"give fingerprint {again}")

        def check(table: dict[str, dict[str, Any]]) -> Manifest:
            for rel in sorted(set(table) | set(manifest.files)):
                if table.get(rel) != manifest.files.get(rel):
                    what = ("missing" if rel not in table else "extra" if rel not in
                            manifest.files else "digest or size mismatch")
                    raise ArtifactError(f"cannot commit {self.ref}: {what}: {rel}")
            return manifest

        return self._seal(check)

    def _seal(self, make: Callable[[dict[str, dict[str, Any]]], Manifest]) -> Manifest:
        """Digest and fsync out_dir, ``make(file table)`` the manifest, write it last, install."""
        where: Path = self.out_dir  # what is being written, for the error message
        try:
            files, others = scan_files(self.out_dir)
            if others:
                raise ArtifactError(f"cannot commit {self.ref}: not a regular file: "
                                    f"{self.out_dir / others[0]}")
            if MANIFEST_NAME in files:
                raise ArtifactError(f"cannot commit {self.ref}: {MANIFEST_NAME} is reserved "
                                    f"({self.out_dir / MANIFEST_NAME})")
            table = {}
            for rel in files:
                where = self.out_dir / rel
                size, digest = hash_and_sync(where)
                table[rel] = {"size": size, "sha256": digest}
            manifest = make(table)
            where = self.out_dir / MANIFEST_NAME
            with open(where, "w") as f:
                f.write(manifest.to_json())
                f.flush()
                os.fsync(f.fileno())
            for dirpath, _dirs, _names in os.walk(self.out_dir, topdown=False):
                where = Path(dirpath)
                fsync_dir(where)
            where = self.final_dir
            trash = self._install()
        except OSError as e:
            raise storage_error(f"cannot commit {self.ref}", e, where) from e
        # Committed from here on: what follows is clean-up, never an error.
        self.committed = manifest
        try:
            fsync_dir(self.stage_dir)
        except OSError as e:
            log.warning("fsync %s after committing %s: %s", self.stage_dir, self.ref, e)
        if trash is not None:
            remove_path(trash)
        remove_path(self.work_dir)
        log.info("committed %s (%d files, %d bytes)", self.ref, len(table),
                 manifest.total_bytes)
        return manifest

    def _install(self) -> Path | None:
        """Rename out_dir to the final directory, moving aside anything already there (the
        moved-aside directory is returned, to be removed once the rename is durable)."""
        trash = None
        if os.path.lexists(self.final_dir):
            trash = self.stage_dir / f".{self.fingerprint}.trash-{uuid.uuid4().hex[:8]}"
            os.rename(self.final_dir, trash)
        try:
            os.rename(self.out_dir, self.final_dir)
        except BaseException:
            if trash is not None:
                os.rename(trash, self.final_dir)
            raise
        return trash
