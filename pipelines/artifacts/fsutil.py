"""Durable file operations: fsync, atomic writes and renames, storage errors as one line."""

from __future__ import annotations

import errno
import hashlib
import logging
import os
import shutil
import uuid
from collections.abc import Callable
from pathlib import Path

from pipelines.artifacts.errors import ArtifactError

log = logging.getLogger(__name__)

TMP_PREFIX = ".tmp."
# errnos that mean "the store cannot be written", turned into a one-line ArtifactError.
STORAGE_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT, errno.EFBIG, errno.EROFS,
                            errno.EACCES, errno.EPERM})


def fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def fsync_tree(path: Path) -> None:
    """fsync a file, or every file and directory under a directory (bottom-up)."""
    if path.is_dir() and not path.is_symlink():
        for dirpath, _dirs, files in os.walk(path, topdown=False):
            for name in files:
                fp = os.path.join(dirpath, name)
                if not os.path.islink(fp):
                    fsync_file(fp)
            fsync_dir(Path(dirpath))
    else:
        fsync_file(path)


def fsync_file(path: str | os.PathLike[str]) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write temp file beside ``path``, fsync, rename over ``path``, fsync the directory."""
    tmp = path.with_name(f"{TMP_PREFIX}{path.name}.{os.getpid()}.{uuid.uuid4().hex[:8]}")
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        remove_path(tmp)
        raise
    fsync_dir(path.parent)


def atomic_write(target: str | os.PathLike[str], write: Callable[[Path], object], *,
                 what: str | None = None) -> Path:
    """Create ``target`` atomically: ``write(tmp)`` makes a file or directory at a temporary
    path beside it (a dot-name, never mistaken for ``target``), which is fsynced and renamed
    to ``target``; the directory is fsynced. On any failure the temporary is removed and
    ``target`` is untouched or absent. A storage OSError (disk full, ...) becomes an
    ArtifactError naming the path. Usable from any process, e.g. a Dask worker writing the
    partial result ``writer.partial_path(key)`` while the driver holds the writer's lock.
    """
    target = Path(target)
    what = what or str(target)
    tmp = target.with_name(f"{TMP_PREFIX}{target.name}.{os.getpid()}.{uuid.uuid4().hex[:8]}")
    try:
        write(tmp)
        if not os.path.lexists(tmp):
            raise ArtifactError(f"cannot write {what}: the writer created nothing at {tmp}")
        fsync_tree(tmp)
        if target.is_dir() and not target.is_symlink():
            shutil.rmtree(target)
        os.replace(tmp, target)
        fsync_dir(target.parent)
    except OSError as e:
        remove_path(tmp)
        if e.errno in STORAGE_ERRNOS:
            raise storage_error(f"cannot write {what}", e, tmp) from e
        raise
    except BaseException:
        remove_path(tmp)
        raise
    return target


def remove_path(path: Path) -> None:
    """Best-effort removal of a file or directory tree."""
    try:
        if path.is_dir() and not path.is_symlink():
            shutil.rmtree(path)
        elif path.exists() or path.is_symlink():
            path.unlink()
    except OSError as e:
        log.warning("could not remove %s: %s", path, e)


def storage_error(action: str, e: OSError, path: str | os.PathLike[str] | None = None) -> \
        ArtifactError:
    where = e.filename if e.filename is not None else path
    reason = e.strerror or str(e) or type(e).__name__
    return ArtifactError(f"{action}: {reason}" + (f" ({where})" if where is not None else ""))


def hash_and_sync(path: Path) -> tuple[int, str]:
    with open(path, "rb") as f:
        digest = hashlib.file_digest(f, "sha256").hexdigest()
        size = os.fstat(f.fileno()).st_size
        os.fsync(f.fileno())
    return size, digest


def scan_files(root: Path) -> tuple[list[str], list[str]]:
    """(regular files, other entries: symlinks/devices) under root, as sorted posix paths."""
    files, others = [], []
    for dirpath, dirs, names in os.walk(root):
        dirs.sort()
        for name in [*names, *[d for d in dirs if os.path.islink(os.path.join(dirpath, d))]]:
            full = os.path.join(dirpath, name)
            rel = Path(full).relative_to(root).as_posix()
            if os.path.islink(full) or not os.path.isfile(full):
                others.append(rel)
            else:
                files.append(rel)
    return sorted(files), sorted(others)


def link_or_copy(src: str, dst: str) -> str:
    try:
        os.link(src, dst)
    except OSError as e:
        if e.errno not in (errno.EXDEV, errno.EPERM, errno.EMLINK, errno.ENOTSUP):
            raise
        shutil.copy2(src, dst)
    return dst
