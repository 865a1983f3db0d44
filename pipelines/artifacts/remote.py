"""A remote artifact store: the committed artifacts under an fsspec URL or a folder, with the
local store's layout (``DEST/<stage>/<fp>/...``, lineage-only manifests under
``DEST/.lineage/``; see ``pipelines.artifacts.transfer`` for the layout and how push / pull
fill it). Reading only: list, resolve, lineage and verify (every object read back)."""

from __future__ import annotations

import hashlib
import logging
import os
import threading
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import Any

from pipelines.artifacts.errors import ArtifactError, ArtifactNotFoundError
from pipelines.artifacts.fingerprints import FP_RE, PREFIX_RE, STAGE_RE, fingerprint
from pipelines.artifacts.manifest import MANIFEST_NAME, Manifest
from womd_curation import storage

log = logging.getLogger(__name__)

LINEAGE_DIR = ".lineage"
THREADS = 8  # concurrent object requests (small Zarr chunks are latency-bound)


def fs_root(url: str) -> tuple[Any, str]:
    if storage.is_url(url):
        fs, path = storage.filesystem(url)
        return fs, path.rstrip("/")
    import fsspec

    return fsspec.filesystem("file", auto_mkdir=True), os.path.abspath(storage.local_path(url))


def identity(url: str, info: dict[str, Any]) -> str | None:
    from pipelines.artifacts.digests import object_identity

    ident = object_identity(url, info)
    if ident is not None:
        return f"{ident[0]}:{ident[1]}"
    for key in ("mtime", "LastModified", "updated", "created"):
        if info.get(key) not in (None, ""):
            return f"{key}:{info[key]}"
    return None


class RemoteStore:
    """The committed artifacts under an fsspec URL or a folder (read side of push/pull)."""

    def __init__(self, url: str) -> None:
        self.url = str(url).rstrip("/")
        self.fs, self.root = fs_root(self.url)

    def __repr__(self) -> str:
        return f"RemoteStore({storage.redact(self.url)!r})"

    def key(self, *parts: str) -> str:
        return "/".join([self.root, *parts])

    def artifact_url(self, stage: str, fp: str) -> str:
        """The URL of an artifact's folder (for reading it in place)."""
        return storage.join(self.url, f"{stage}/{fp}") if storage.is_url(self.url) else \
            os.path.join(self.root, stage, fp)

    def _read_manifest(self, key: str, stage: str, fp: str) -> Manifest:
        try:
            text = self.fs.cat_file(key).decode()
        except FileNotFoundError:
            raise ArtifactNotFoundError(f"no artifact {stage}@{fp} at "
                                        f"{storage.redact(self.url)}") from None
        except Exception as e:  # noqa: BLE001 - any store error: one line
            raise ArtifactError(f"cannot read {storage.redact(self.url)}/"
                                f"{key[len(self.root) + 1:]}: {storage.describe_error(e)}"
                                ) from None
        m = Manifest.from_json(text)
        if (m.stage, m.fingerprint) != (stage, fp):
            raise ArtifactError(f"bad manifest {key}: it describes {m.ref}")
        return m

    def load_manifest(self, stage: str, fp: str) -> Manifest:
        return self._read_manifest(self.key(stage, fp, MANIFEST_NAME), stage, fp)

    def lineage_manifest(self, stage: str, fp: str) -> Manifest | None:
        """A committed artifact's manifest, else a lineage-only one, else None."""
        for key in (self.key(stage, fp, MANIFEST_NAME), self.key(LINEAGE_DIR, stage, f"{fp}.json")):
            try:
                return self._read_manifest(key, stage, fp)
            except ArtifactNotFoundError:
                continue
        return None

    def exists(self, stage: str, fp: str) -> bool:
        return self.fs.exists(self.key(stage, fp, MANIFEST_NAME))

    def list_all(self) -> list[Manifest]:
        """Every committed artifact, by stage then oldest first."""
        self.fs.invalidate_cache()
        try:
            found = self.fs.glob(self.key("*", "*", MANIFEST_NAME))
        except FileNotFoundError:
            return []
        except Exception as e:  # noqa: BLE001
            raise ArtifactError(f"cannot list {storage.redact(self.url)}: "
                                f"{storage.describe_error(e)}") from None
        out = []
        for key in found:
            stage, fp = key[len(self.root) + 1:].split("/")[:2]
            if STAGE_RE.match(stage) and FP_RE.match(fp):
                try:
                    out.append(self.load_manifest(stage, fp))
                except ArtifactError as e:
                    log.warning("%s", e)
        out.sort(key=lambda m: (m.stage, m.created_dt, m.fingerprint))
        return out

    def lineage_only(self) -> list[str]:
        """``stage@fp`` of the lineage-only manifests (ancestors without their files)."""
        try:
            found = self.fs.glob(self.key(LINEAGE_DIR, "*", "*.json"))
        except FileNotFoundError:
            return []
        return sorted(f"{k.split('/')[-2]}@{k.split('/')[-1][:-5]}" for k in found)

    def resolve(self, ref: str) -> Manifest:
        """``stage@fpprefix`` or ``stage`` (the newest) -> its manifest."""
        stage, sep, prefix = ref.partition("@")
        if not STAGE_RE.match(stage) or (sep and not PREFIX_RE.match(prefix)):
            raise ArtifactError(f"bad artifact reference {ref!r} (expected STAGE or "
                                f"STAGE@FINGERPRINT)")
        ms = [m for m in self.list_all() if m.stage == stage]
        hits = [m for m in ms if m.fingerprint.startswith(prefix)] if sep else ms[-1:]
        if not hits:
            raise ArtifactNotFoundError(f"no artifact matches {ref} at "
                                        f"{storage.redact(self.url)} ({len(ms)} {stage} "
                                        f"version(s) there)")
        if len(hits) > 1:
            raise ArtifactError(f"artifact reference {ref} is ambiguous at "
                                f"{storage.redact(self.url)}: {len(hits)} matches")
        return hits[0]

    def lineage(self, m: Manifest) -> list[tuple[str, str, Manifest | None]]:
        """Ancestors (depth first, each once): (stage, fp, manifest or None)."""
        return lineage_of(m, self.lineage_manifest)

    def verify(self, m: Manifest) -> list[str]:
        """Read every object of a committed remote artifact back and check it against its
        manifest (sizes from one listing, then sha256); one line per problem."""
        problems = []
        if fingerprint(m.stage, m.schema_version, m.config, m.inputs) != m.fingerprint:
            problems.append(f"{m.ref}: manifest config/inputs give another fingerprint")
        base = self.key(m.stage, m.fingerprint)
        self.fs.invalidate_cache()
        listed = {k[len(base) + 1:]: v for k, v in self.fs.find(base, detail=True).items()}
        for rel in sorted(set(listed) - set(m.files) - {MANIFEST_NAME}):
            problems.append(f"{m.ref}: extra object: {rel}")
        todo = []
        for rel, want in sorted(m.files.items()):
            info = listed.get(rel)
            if info is None:
                problems.append(f"{m.ref}: missing object: {rel}")
            elif int(info.get("size") or -1) != want["size"]:
                problems.append(f"{m.ref}: size mismatch: {rel} is {info.get('size')} bytes, "
                                f"manifest says {want['size']}")
            else:
                todo.append((rel, want))
        lock = threading.Lock()

        def one(item) -> None:
            rel, want = item
            if hashlib.sha256(self.fs.cat_file(f"{base}/{rel}")).hexdigest() != want["sha256"]:
                with lock:
                    problems.append(f"{m.ref}: digest mismatch: {rel}")

        run_all(one, todo)
        return sorted(problems)


def lineage_of(m: Manifest, load: Callable[[str, str], Manifest | None]
             ) -> list[tuple[str, str, Manifest | None]]:
    out, seen = [], set()

    def visit(x: Manifest) -> None:
        for key, fp in sorted(x.input_refs().items()):
            stage = key.split(".", 1)[0]
            if (stage, fp) not in seen:
                seen.add((stage, fp))
                parent = load(stage, fp)
                out.append((stage, fp, parent))
                if parent is not None:
                    visit(parent)

    visit(m)
    return out


def run_all(fn: Callable[[Any], None], items: list[Any]) -> None:
    """``fn(item)`` for every item on THREADS threads; the first error stops the rest and is
    raised (items already running finish)."""
    if not items:
        return
    stop = threading.Event()

    def guarded(item: Any) -> None:
        if not stop.is_set():
            try:
                fn(item)
            except BaseException:
                stop.set()
                raise

    with ThreadPoolExecutor(max_workers=min(THREADS, len(items))) as pool:
        futures = [pool.submit(guarded, it) for it in items]
        try:
            for f in futures:
                f.result()
        except BaseException:
            stop.set()
            for f in futures:
                f.cancel()
            raise


__all__ = ["LINEAGE_DIR", "THREADS", "RemoteStore", "fs_root", "identity", "lineage_of", "run_all"]
