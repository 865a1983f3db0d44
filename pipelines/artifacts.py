"""Versioned artifact store: ``ROOT/<stage>/<fingerprint>/`` with a ``manifest.json``.

Layout under the store root::

    ROOT/<stage>/<fp>/               committed artifact: its files + manifest.json (written last)
    ROOT/<stage>/.<fp>.lock          flock(2) lock held by the one writer of <stage>@<fp>
    ROOT/<stage>/.<fp>.partial/      staging; survives a crash so that a rerun resumes
        parts/<key>                  per-shard partial results, each committed atomically
        out/                         the artifact being assembled; renamed to <fp>/ on commit
    ROOT/.digest_cache.json          sha256 of raw input files keyed by (path, size, mtime, inode)

A committed artifact is a final directory holding a valid manifest. The final directory only
ever appears through ``os.rename`` of a fully written, fsynced staging directory whose
manifest was written last, so a crash at any point leaves nothing that looks committed.
Nothing is ever pickled: manifests are JSON, and the store never loads artifact data itself.
"""

from __future__ import annotations

import errno
import fcntl
import functools
import hashlib
import json
import logging
import math
import os
import platform
import re
import shutil
import time
import uuid
from collections.abc import Callable, Iterable, Mapping
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from datetime import datetime, timezone
from importlib import metadata
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)

MANIFEST_NAME = "manifest.json"
MANIFEST_VERSION = 1
FINGERPRINT_LEN = 16
DIGEST_CACHE_NAME = ".digest_cache.json"

_STAGE_RE = re.compile(r"^[a-z][a-z0-9_]*$")
_FP_RE = re.compile(rf"^[0-9a-f]{{{FINGERPRINT_LEN}}}$")
_PREFIX_RE = re.compile(rf"^[0-9a-f]{{1,{FINGERPRINT_LEN}}}$")
_KEY_RE = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9._=+-]*$")
_SHA_RE = re.compile(r"^[0-9a-f]{64}$")
_TMP_PREFIX = ".tmp."
_PACKAGES = ("numpy", "pyarrow", "polars", "zarr", "dask", "torch", "protobuf",
             "efficient-virtuoso")
# errnos that mean "the store cannot be written", turned into a one-line ArtifactError.
_STORAGE_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT, errno.EFBIG, errno.EROFS,
                             errno.EACCES, errno.EPERM})


class ArtifactError(Exception):
    """A problem with the artifact store; ``str()`` is a one-line message naming the path."""


class ArtifactNotFoundError(ArtifactError):
    """No committed artifact matches a reference."""


class ArtifactLockedError(ArtifactError):
    """Another process holds the write lock of the same stage@fingerprint (``wait=False``)."""


class ArtifactExistsError(ArtifactError):
    """Commit over an already committed artifact without ``force``."""


# ---------------------------------------------------------------------------------------------
# Canonical JSON, fingerprints, digests


def _canon(obj: Any, where: str) -> Any:
    if obj is None or isinstance(obj, (bool, str, int)):
        return obj
    if isinstance(obj, float):
        if not math.isfinite(obj):
            raise ArtifactError(f"cannot fingerprint {where}: non-finite float {obj!r}")
        return obj + 0.0  # -0.0 -> 0.0
    if isinstance(obj, Mapping):
        out = {}
        for k, v in obj.items():
            if not isinstance(k, str):
                raise ArtifactError(f"cannot fingerprint {where}: non-string key {k!r}")
            out[k] = _canon(v, f"{where}.{k}")
        return out
    if isinstance(obj, (list, tuple)):
        return [_canon(v, f"{where}[{i}]") for i, v in enumerate(obj)]
    raise ArtifactError(f"cannot fingerprint {where}: unsupported type {type(obj).__name__}")


def canonical_json(obj: Any) -> str:
    """Canonical JSON: sorted keys, no whitespace, tuples as lists, floats as ``repr``.

    Only None, bool, int, float (finite), str, lists/tuples and str-keyed mappings are allowed;
    anything else raises ArtifactError (a numpy scalar must be converted by the caller).
    """
    return json.dumps(_canon(obj, "value"), sort_keys=True, separators=(",", ":"),
                      ensure_ascii=True, allow_nan=False)


def fingerprint(stage: str, schema_version: int, config: Mapping[str, Any],
                inputs: Mapping[str, Any]) -> str:
    """First 16 hex digits of sha256 over the canonical JSON of the four arguments.

    ``inputs`` maps an input stage name to that artifact's fingerprint, or for raw files holds
    a list of ``{"path", "size", "digest"}`` records (see :func:`describe_files`).
    """
    _check_stage(stage)
    if isinstance(schema_version, bool) or not isinstance(schema_version, int):
        raise ArtifactError(f"schema_version of {stage} must be an int, got {schema_version!r}")
    payload = {"stage": stage, "schema_version": schema_version, "config": dict(config),
               "inputs": dict(inputs)}
    return hashlib.sha256(canonical_json(payload).encode()).hexdigest()[:FINGERPRINT_LEN]


def sha256_file(path: str | os.PathLike[str]) -> str:
    """Hex sha256 of a file's content."""
    with open(path, "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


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
            _atomic_write_bytes(cache_path, json.dumps(
                {"version": 1, "entries": cache}, sort_keys=True).encode())
        except OSError as e:  # only a cache: never fatal
            log.debug("digest cache %s not written: %s", cache_path, e)
    records.sort(key=lambda r: r["path"])
    return records


@functools.cache
def package_versions() -> dict[str, str]:
    """Versions of python and the installed data-stack packages (missing ones omitted)."""
    out = {"python": platform.python_version()}
    for name in _PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            pass
    return out


# ---------------------------------------------------------------------------------------------
# Manifest


@dataclass(frozen=True)
class Manifest:
    """The record of one committed artifact (``manifest.json``).

    Attributes:
        stage, fingerprint, schema_version: identity; ``fingerprint`` equals
            ``fingerprint(stage, schema_version, config, inputs)``.
        config: the stage's resolved configuration section.
        inputs: input artifact fingerprints keyed by stage name, or raw file records.
        counts: stage-defined counts (records read, kept, samples, ...).
        wall_time_s: seconds the stage ran.
        package_versions: python and library versions that produced it.
        created: UTC ISO-8601 time of the commit.
        files: ``{relative posix path: {"size": int, "sha256": hex}}`` for every file of the
            artifact except manifest.json itself.
        extra: stage-defined metadata that is not part of the fingerprint (e.g. workers).
    """

    stage: str
    fingerprint: str
    schema_version: int
    config: dict[str, Any]
    inputs: dict[str, Any]
    counts: dict[str, Any]
    wall_time_s: float
    package_versions: dict[str, str]
    created: str
    files: dict[str, dict[str, Any]]
    extra: dict[str, Any] = field(default_factory=dict)
    manifest_version: int = MANIFEST_VERSION

    @property
    def ref(self) -> str:
        """``"stage@fingerprint"``."""
        return f"{self.stage}@{self.fingerprint}"

    @property
    def created_dt(self) -> datetime:
        return datetime.fromisoformat(self.created)

    @property
    def total_bytes(self) -> int:
        return sum(int(f["size"]) for f in self.files.values())

    @property
    def files_digest(self) -> str:
        """sha256 over the file table: equal iff two artifacts hold identical file bytes."""
        return hashlib.sha256(canonical_json(self.files).encode()).hexdigest()

    def input_refs(self) -> dict[str, str]:
        """The inputs that are artifacts: ``{key: fingerprint}``; a key is the input's stage,
        or ``stage.role`` where a stage consumes several artifacts of one stage (evaluate:
        ``train.diffusion_route`` ...)."""
        return {k: v for k, v in self.inputs.items()
                if _STAGE_RE.match(k.split(".", 1)[0]) and isinstance(v, str)
                and _FP_RE.match(v)}

    def to_dict(self) -> dict[str, Any]:
        return {
            "manifest_version": self.manifest_version, "stage": self.stage,
            "fingerprint": self.fingerprint, "schema_version": self.schema_version,
            "config": self.config, "inputs": self.inputs, "counts": self.counts,
            "wall_time_s": self.wall_time_s, "package_versions": self.package_versions,
            "created": self.created, "files": self.files, "extra": self.extra,
        }

    def to_json(self) -> str:
        return json.dumps(_canon(self.to_dict(), "manifest"), sort_keys=True, indent=2,
                          allow_nan=False) + "\n"

    @classmethod
    def from_dict(cls, d: Any) -> Manifest:
        """Validate and build; raises ArtifactError (one line) on any malformed field."""
        if not isinstance(d, dict):
            raise ArtifactError("manifest is not a JSON object")
        expected = {"manifest_version": int, "stage": str, "fingerprint": str,
                    "schema_version": int, "config": dict, "inputs": dict, "counts": dict,
                    "wall_time_s": (int, float), "package_versions": dict, "created": str,
                    "files": dict, "extra": dict}
        missing = sorted(set(expected) - set(d))
        unknown = sorted(set(d) - set(expected))
        if missing:
            raise ArtifactError(f"manifest lacks {', '.join(missing)}")
        if unknown:
            raise ArtifactError(f"manifest has unknown keys {', '.join(unknown)}")
        for k, t in expected.items():
            if isinstance(d[k], bool) or not isinstance(d[k], t):
                raise ArtifactError(f"manifest field {k} has type {type(d[k]).__name__}")
        if d["manifest_version"] > MANIFEST_VERSION:
            raise ArtifactError(f"manifest_version {d['manifest_version']} is newer than "
                                f"this code supports ({MANIFEST_VERSION})")
        if not _STAGE_RE.match(d["stage"]) or not _FP_RE.match(d["fingerprint"]):
            raise ArtifactError(f"manifest names a bad artifact {d['stage']!r}@"
                                f"{d['fingerprint']!r}")
        try:
            aware = datetime.fromisoformat(d["created"]).tzinfo is not None
        except ValueError:
            aware = False
        if not aware:
            raise ArtifactError(f"manifest created time {d['created']!r} is not an ISO-8601 "
                                f"time with a UTC offset")
        for rel, info in d["files"].items():
            rp = Path(rel)
            if rp.is_absolute() or not rel or any(x in ("..", ".") for x in rel.split("/")):
                raise ArtifactError(f"manifest names an unsafe file path {rel!r}")
            if (not isinstance(info, dict) or set(info) != {"size", "sha256"}
                    or isinstance(info["size"], bool) or not isinstance(info["size"], int)
                    or not isinstance(info["sha256"], str) or not _SHA_RE.match(info["sha256"])):
                raise ArtifactError(f"manifest entry for file {rel!r} is malformed")
        return cls(**{**d, "wall_time_s": float(d["wall_time_s"])})

    @classmethod
    def from_json(cls, text: str) -> Manifest:
        try:
            d = json.loads(text)
        except ValueError as e:
            raise ArtifactError(f"manifest is not valid JSON: {e}") from None
        return cls.from_dict(d)


# ---------------------------------------------------------------------------------------------
# Low-level durable file operations


def _check_stage(stage: str) -> None:
    if not isinstance(stage, str) or not _STAGE_RE.match(stage):
        raise ArtifactError(f"bad stage name {stage!r} (lowercase letters, digits, _)")


def _check_fp(fp: str) -> None:
    if not isinstance(fp, str) or not _FP_RE.match(fp):
        raise ArtifactError(f"bad fingerprint {fp!r} ({FINGERPRINT_LEN} lowercase hex digits)")


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _fsync_tree(path: Path) -> None:
    """fsync a file, or every file and directory under a directory (bottom-up)."""
    if path.is_dir() and not path.is_symlink():
        for dirpath, _dirs, files in os.walk(path, topdown=False):
            for name in files:
                fp = os.path.join(dirpath, name)
                if not os.path.islink(fp):
                    _fsync_file(fp)
            _fsync_dir(Path(dirpath))
    else:
        _fsync_file(path)


def _fsync_file(path: str | os.PathLike[str]) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write temp file beside ``path``, fsync, rename over ``path``, fsync the directory."""
    tmp = path.with_name(f"{_TMP_PREFIX}{path.name}.{os.getpid()}.{uuid.uuid4().hex[:8]}")
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        _remove(tmp)
        raise
    _fsync_dir(path.parent)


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
    tmp = target.with_name(f"{_TMP_PREFIX}{target.name}.{os.getpid()}.{uuid.uuid4().hex[:8]}")
    try:
        write(tmp)
        if not os.path.lexists(tmp):
            raise ArtifactError(f"cannot write {what}: the writer created nothing at {tmp}")
        _fsync_tree(tmp)
        if target.is_dir() and not target.is_symlink():
            shutil.rmtree(target)
        os.replace(tmp, target)
        _fsync_dir(target.parent)
    except OSError as e:
        _remove(tmp)
        if e.errno in _STORAGE_ERRNOS:
            raise _storage_error(f"cannot write {what}", e, tmp) from e
        raise
    except BaseException:
        _remove(tmp)
        raise
    return target


def _remove(path: Path) -> None:
    """Best-effort removal of a file or directory tree."""
    try:
        if path.is_dir() and not path.is_symlink():
            shutil.rmtree(path)
        elif path.exists() or path.is_symlink():
            path.unlink()
    except OSError as e:
        log.warning("could not remove %s: %s", path, e)


def _storage_error(action: str, e: OSError, path: str | os.PathLike[str] | None = None) -> \
        ArtifactError:
    where = e.filename if e.filename is not None else path
    reason = e.strerror or str(e) or type(e).__name__
    return ArtifactError(f"{action}: {reason}" + (f" ({where})" if where is not None else ""))


def _hash_and_sync(path: Path) -> tuple[int, str]:
    with open(path, "rb") as f:
        digest = hashlib.file_digest(f, "sha256").hexdigest()
        size = os.fstat(f.fileno()).st_size
        os.fsync(f.fileno())
    return size, digest


def _scan_files(root: Path) -> tuple[list[str], list[str]]:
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


# ---------------------------------------------------------------------------------------------
# Store


class ArtifactStore:
    """Committed artifacts under ``root``; read methods never modify anything."""

    def __init__(self, root: str | os.PathLike[str]) -> None:
        self.root = Path(root)

    def __repr__(self) -> str:
        return f"ArtifactStore({str(self.root)!r})"

    def path(self, stage: str, fp: str) -> Path:
        """The final directory ``ROOT/<stage>/<fp>`` (whether or not it exists)."""
        _check_stage(stage)
        _check_fp(fp)
        return self.root / stage / fp

    def load_manifest(self, stage: str, fp: str) -> Manifest:
        """The manifest of a committed artifact; ArtifactNotFoundError / ArtifactError."""
        mpath = self.path(stage, fp) / MANIFEST_NAME
        try:
            text = mpath.read_text()
        except FileNotFoundError:
            raise ArtifactNotFoundError(f"no committed artifact {stage}@{fp} in {self.root}") \
                from None
        except OSError as e:
            raise _storage_error(f"cannot read manifest of {stage}@{fp}", e, mpath) from e
        try:
            m = Manifest.from_json(text)
        except ArtifactError as e:
            raise ArtifactError(f"bad manifest {mpath}: {e}") from None
        if (m.stage, m.fingerprint) != (stage, fp):
            raise ArtifactError(f"bad manifest {mpath}: it describes {m.ref}")
        return m

    def exists(self, stage: str, fp: str) -> bool:
        """True iff ``stage@fp`` is committed (final directory with a valid manifest)."""
        try:
            self.load_manifest(stage, fp)
        except ArtifactError:
            return False
        return True

    def stages(self) -> list[str]:
        """Stage names that have a directory in the store, sorted."""
        try:
            return sorted(p.name for p in self.root.iterdir()
                          if p.is_dir() and _STAGE_RE.match(p.name))
        except FileNotFoundError:
            return []
        except OSError as e:  # not a directory, no permission: one line, not a traceback
            raise _storage_error("cannot list the artifact store", e, self.root) from e

    def _candidates(self, stage: str) -> list[str]:
        try:
            return sorted(p.name for p in (self.root / stage).iterdir()
                          if _FP_RE.match(p.name) and p.is_dir())
        except FileNotFoundError:
            return []
        except OSError as e:
            raise _storage_error(f"cannot list the {stage} artifacts", e,
                                 self.root / stage) from e

    def tidy(self, stage: str, fp: str) -> None:
        """Remove what a crash left beside the committed ``stage@fp`` (its staging directory,
        after a kill between the final rename and the clean-up), unless another process holds
        its lock. Cheap when there is nothing to remove; never raises."""
        stage_dir = self.root / stage
        if not (os.path.lexists(stage_dir / f".{fp}.partial")
                or any(stage_dir.glob(f".{fp}.trash-*"))):
            return
        try:
            with self.writer(stage, fp, wait=False):
                pass  # entering removes the leftovers of a committed artifact
        except ArtifactError as e:
            log.debug("not tidied: %s", e)

    def list_stage(self, stage: str) -> list[Manifest]:
        """Committed artifacts of one stage, oldest first (ties by fingerprint)."""
        _check_stage(stage)
        out = []
        for fp in self._candidates(stage):
            try:
                out.append(self.load_manifest(stage, fp))
            except ArtifactError as e:
                log.debug("not listed: %s", e)
        out.sort(key=lambda m: (m.created_dt, m.fingerprint))
        return out

    def list_all(self) -> list[Manifest]:
        """Every committed artifact, by stage name then oldest first."""
        return [m for s in self.stages() for m in self.list_stage(s)]

    def latest(self, stage: str) -> Manifest | None:
        """The newest committed artifact of ``stage`` by created time, or None."""
        ms = self.list_stage(stage)
        return ms[-1] if ms else None

    def resolve(self, ref: str) -> Manifest:
        """``"stage@fpprefix"`` (unique prefix) or ``"stage"`` (the latest) -> its manifest."""
        stage, sep, prefix = ref.partition("@")
        if not _STAGE_RE.match(stage) or (sep and not _PREFIX_RE.match(prefix)):
            raise ArtifactError(f"bad artifact reference {ref!r} (expected STAGE or "
                                f"STAGE@FINGERPRINT, fingerprint in lowercase hex)")
        ms = self.list_stage(stage)
        if not sep:
            if not ms:
                raise ArtifactNotFoundError(f"no committed {stage} artifact in {self.root}")
            return ms[-1]
        hits = [m for m in ms if m.fingerprint.startswith(prefix)]
        if not hits:
            raise ArtifactNotFoundError(f"no committed artifact matches {ref} in {self.root} "
                                        f"({len(ms)} {stage} version(s) exist)")
        if len(hits) > 1:
            shown = ", ".join(m.ref for m in hits[:5]) + (", ..." if len(hits) > 5 else "")
            raise ArtifactError(f"artifact reference {ref} is ambiguous: {len(hits)} matches "
                                f"({shown})")
        return hits[0]

    def lineage(self, manifest: Manifest) -> list[tuple[str, str, Manifest | None]]:
        """Ancestors through ``inputs`` (depth first, each once): (stage, fp, manifest or None
        when that input artifact is no longer in the store)."""
        out: list[tuple[str, str, Manifest | None]] = []
        seen: set[tuple[str, str]] = set()

        def visit(m: Manifest) -> None:
            for key, fp in sorted(m.input_refs().items()):
                stage = key.split(".", 1)[0]
                if (stage, fp) in seen:
                    continue
                seen.add((stage, fp))
                try:
                    parent: Manifest | None = self.load_manifest(stage, fp)
                except ArtifactError:
                    parent = None
                out.append((stage, fp, parent))
                if parent is not None:
                    visit(parent)

        visit(manifest)
        return out

    def verify(self, stage: str, fp: str) -> list[str]:
        """Recompute every digest; one line per problem (empty list = intact)."""
        final = self.path(stage, fp)
        if not final.is_dir():
            return [f"{stage}@{fp}: no artifact directory {final}"]
        try:
            m = self.load_manifest(stage, fp)
        except ArtifactNotFoundError:
            return [f"{stage}@{fp}: {MANIFEST_NAME} missing in {final}"]
        except ArtifactError as e:
            return [f"{stage}@{fp}: {e}"]
        problems = []
        try:
            again = fingerprint(m.stage, m.schema_version, m.config, m.inputs)
        except ArtifactError as e:
            again = str(e)
        if again != fp:
            problems.append(f"{stage}@{fp}: manifest config/inputs give fingerprint {again}")
        present, others = _scan_files(final)
        present_set = set(present) - {MANIFEST_NAME}
        for rel in others:
            problems.append(f"{stage}@{fp}: not a regular file: {rel}")
        for rel in sorted(set(m.files) - present_set):
            problems.append(f"{stage}@{fp}: missing file: {rel}")
        for rel in sorted(present_set - set(m.files)):
            problems.append(f"{stage}@{fp}: extra file: {rel}")
        for rel in sorted(set(m.files) & present_set):
            want = m.files[rel]
            p = final / rel
            try:
                size = p.stat().st_size
                if size != want["size"]:
                    problems.append(f"{stage}@{fp}: size mismatch: {rel} is {size} bytes, "
                                    f"manifest says {want['size']}")
                    continue
                if sha256_file(p) != want["sha256"]:
                    problems.append(f"{stage}@{fp}: digest mismatch: {rel}")
            except OSError as e:
                problems.append(f"{stage}@{fp}: cannot read {rel}: {e.strerror or e}")
        return problems

    def verify_all(self) -> dict[str, list[str]]:
        """``{"stage@fp": problems}`` for every final directory, committed or not."""
        return {f"{s}@{fp}": self.verify(s, fp)
                for s in self.stages() for fp in self._candidates(s)}

    def describe_inputs(self, paths: Iterable[str | os.PathLike[str]], *,
                        base: str | os.PathLike[str] | None = None) -> list[dict[str, Any]]:
        """:func:`describe_files` with the store's digest cache (re-reads only changed files)."""
        cache: Path | None = self.root / DIGEST_CACHE_NAME
        try:
            self.root.mkdir(parents=True, exist_ok=True)
        except OSError:
            cache = None  # a store we cannot write: digests are simply not cached
        return describe_files(paths, base=base, digest_cache=cache)

    def writer(self, stage: str, fp: str, *, wait: bool = True, timeout: float | None = None,
               force: bool = False) -> ArtifactWriter:
        """An :class:`ArtifactWriter` for ``stage@fp``; use it as a context manager."""
        return ArtifactWriter(self, stage, fp, wait=wait, timeout=timeout, force=force)


# ---------------------------------------------------------------------------------------------
# Writer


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

    def __init__(self, store: ArtifactStore, stage: str, fp: str, *, wait: bool = True,
                 timeout: float | None = None, force: bool = False) -> None:
        self.store = store
        self.stage = stage
        self.fingerprint = fp
        self.final_dir = store.path(stage, fp)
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
            raise _storage_error(f"cannot open the artifact store for {self.ref}", e,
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
                self.existing = self.store.load_manifest(self.stage, self.fingerprint)
            except ArtifactError:
                self.existing = None
            if self.existing is not None and not self.force:
                if self.work_dir.exists():  # left by a crash after the final rename
                    _remove(self.work_dir)
                return self
            if self.force and self.work_dir.exists():
                _remove(self.work_dir)
            try:
                self.parts_dir.mkdir(parents=True, exist_ok=True)
                for p in self.parts_dir.iterdir():
                    if p.name.startswith(_TMP_PREFIX):
                        _remove(p)
                if self.out_dir.exists():
                    shutil.rmtree(self.out_dir)
                self.out_dir.mkdir()
            except OSError as e:
                raise _storage_error(f"cannot prepare staging for {self.ref}", e,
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
                _remove(self.out_dir)  # rebuilt on the next run; partials are kept
            if exc is not None and self.committed is None and self.parts_dir.exists():
                log.info("%s not committed; %d partial result(s) kept in %s for resume",
                         self.ref, len(self.partial_keys()), self.parts_dir)
        finally:
            self._unlock()
        if isinstance(exc, OSError) and not isinstance(exc, ArtifactError) \
                and exc.errno in _STORAGE_ERRNOS:
            raise _storage_error(f"{self.ref} not committed", exc) from exc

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
            _remove(stale)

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
        if not isinstance(key, str) or not _KEY_RE.match(key):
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
                shutil.copytree(src, dest, copy_function=_link_or_copy)
            else:
                _link_or_copy(str(src), str(dest))
        except OSError as e:
            if e.errno in _STORAGE_ERRNOS:
                raise _storage_error(f"cannot place partial {key} of {self.ref}", e,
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
            _remove(self.work_dir)
        try:
            self.parts_dir.mkdir(parents=True, exist_ok=True)
            self.out_dir.mkdir(exist_ok=True)
        except OSError as e:
            raise _storage_error(f"cannot prepare staging for {self.ref}", e,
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
        if not self.force and self.store.exists(self.stage, self.fingerprint):
            raise ArtifactExistsError(f"{self.ref} is already committed at {self.final_dir} "
                                      f"(use force to replace it)")
        if wall_time_s is None:
            wall_time_s = time.monotonic() - self._t0
        where: Path = self.out_dir  # what is being written, for the error message
        try:
            files, others = _scan_files(self.out_dir)
            if others:
                raise ArtifactError(f"cannot commit {self.ref}: not a regular file: "
                                    f"{self.out_dir / others[0]}")
            if MANIFEST_NAME in files:
                raise ArtifactError(f"cannot commit {self.ref}: {MANIFEST_NAME} is reserved "
                                    f"({self.out_dir / MANIFEST_NAME})")
            table = {}
            for rel in files:
                where = self.out_dir / rel
                size, digest = _hash_and_sync(where)
                table[rel] = {"size": size, "sha256": digest}
            manifest = Manifest(
                stage=self.stage, fingerprint=self.fingerprint, schema_version=schema_version,
                config=_canon(dict(config), "config"), inputs=_canon(dict(inputs), "inputs"),
                counts=_canon(dict(counts or {}), "counts"), wall_time_s=float(wall_time_s),
                package_versions=dict(package_versions()),
                created=datetime.now(timezone.utc).isoformat(timespec="microseconds"),
                files=table, extra=_canon(dict(extra or {}), "extra"))
            where = self.out_dir / MANIFEST_NAME
            with open(where, "w") as f:
                f.write(manifest.to_json())
                f.flush()
                os.fsync(f.fileno())
            for dirpath, _dirs, _names in os.walk(self.out_dir, topdown=False):
                where = Path(dirpath)
                _fsync_dir(where)
            where = self.final_dir
            trash = self._install()
        except OSError as e:
            raise _storage_error(f"cannot commit {self.ref}", e, where) from e
        # Committed from here on: what follows is clean-up, never an error.
        self.committed = manifest
        try:
            _fsync_dir(self.stage_dir)
        except OSError as e:
            log.warning("fsync %s after committing %s: %s", self.stage_dir, self.ref, e)
        if trash is not None:
            _remove(trash)
        _remove(self.work_dir)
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


def _link_or_copy(src: str, dst: str) -> str:
    try:
        os.link(src, dst)
    except OSError as e:
        if e.errno not in (errno.EXDEV, errno.EPERM, errno.EMLINK, errno.ENOTSUP):
            raise
        shutil.copy2(src, dst)
    return dst
