"""The store: committed artifacts under a root (ls, resolve, latest, lineage, verify, tidy)."""

from __future__ import annotations

import logging
import os
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from pipelines.artifacts.digests import DIGEST_CACHE_NAME, Hasher, describe_files
from pipelines.artifacts.errors import ArtifactError, ArtifactNotFoundError
from pipelines.artifacts.fingerprints import (FP_RE, PREFIX_RE, STAGE_RE, check_stage, fingerprint,
                                              sha256_file)
from pipelines.artifacts.fsutil import scan_files, storage_error
from pipelines.artifacts.manifest import MANIFEST_NAME, Manifest, artifact_dir, read_manifest
from pipelines.artifacts.writer import ArtifactWriter

log = logging.getLogger(__name__)


class ArtifactStore:
    """Committed artifacts under ``root``; read methods never modify anything."""

    def __init__(self, root: str | os.PathLike[str]) -> None:
        self.root = Path(root)

    def __repr__(self) -> str:
        return f"ArtifactStore({str(self.root)!r})"

    def path(self, stage: str, fp: str) -> Path:
        """The final directory ``ROOT/<stage>/<fp>`` (whether or not it exists)."""
        return artifact_dir(self.root, stage, fp)

    def load_manifest(self, stage: str, fp: str) -> Manifest:
        """The manifest of a committed artifact; ArtifactNotFoundError / ArtifactError."""
        return read_manifest(self.root, stage, fp)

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
                          if p.is_dir() and STAGE_RE.match(p.name))
        except FileNotFoundError:
            return []
        except OSError as e:  # not a directory, no permission: one line, not a traceback
            raise storage_error("cannot list the artifact store", e, self.root) from e

    def _candidates(self, stage: str) -> list[str]:
        try:
            return sorted(p.name for p in (self.root / stage).iterdir()
                          if FP_RE.match(p.name) and p.is_dir())
        except FileNotFoundError:
            return []
        except OSError as e:
            raise storage_error(f"cannot list the {stage} artifacts", e,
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
        check_stage(stage)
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
        if not STAGE_RE.match(stage) or (sep and not PREFIX_RE.match(prefix)):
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
        present, others = scan_files(final)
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
                        base: str | os.PathLike[str] | None = None,
                        hasher: Hasher | None = None) -> list[dict[str, Any]]:
        """:func:`describe_files` with the store's digest cache (re-reads only changed files);
        ``hasher`` computes the digests that must be computed (e.g. on Dask workers)."""
        cache: Path | None = self.root / DIGEST_CACHE_NAME
        try:
            self.root.mkdir(parents=True, exist_ok=True)
        except OSError:
            cache = None  # a store we cannot write: digests are simply not cached
        return describe_files(paths, base=base, digest_cache=cache, hasher=hasher)

    def writer(self, stage: str, fp: str, *, wait: bool = True, timeout: float | None = None,
               force: bool = False) -> ArtifactWriter:
        """An :class:`ArtifactWriter` for ``stage@fp``; use it as a context manager."""
        return ArtifactWriter(self.root, stage, fp, wait=wait, timeout=timeout, force=force)
