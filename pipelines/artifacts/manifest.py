"""The manifest of a committed artifact (``manifest.json``): schema, validation, lineage keys."""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any

from pipelines.artifacts.errors import ArtifactError, ArtifactNotFoundError
from pipelines.artifacts.fingerprints import (FP_RE, SHA_RE, STAGE_RE, canon, canonical_json,
                                              check_fp, check_stage)
from pipelines.artifacts.fsutil import storage_error

MANIFEST_NAME = "manifest.json"
MANIFEST_VERSION = 1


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
                if STAGE_RE.match(k.split(".", 1)[0]) and isinstance(v, str)
                and FP_RE.match(v)}

    def to_dict(self) -> dict[str, Any]:
        return {
            "manifest_version": self.manifest_version, "stage": self.stage,
            "fingerprint": self.fingerprint, "schema_version": self.schema_version,
            "config": self.config, "inputs": self.inputs, "counts": self.counts,
            "wall_time_s": self.wall_time_s, "package_versions": self.package_versions,
            "created": self.created, "files": self.files, "extra": self.extra,
        }

    def to_json(self) -> str:
        return json.dumps(canon(self.to_dict(), "manifest"), sort_keys=True, indent=2,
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
        if not STAGE_RE.match(d["stage"]) or not FP_RE.match(d["fingerprint"]):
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
                    or not isinstance(info["sha256"], str) or not SHA_RE.match(info["sha256"])):
                raise ArtifactError(f"manifest entry for file {rel!r} is malformed")
        return cls(**{**d, "wall_time_s": float(d["wall_time_s"])})

    @classmethod
    def from_json(cls, text: str) -> Manifest:
        try:
            d = json.loads(text)
        except ValueError as e:
            raise ArtifactError(f"manifest is not valid JSON: {e}") from None
        return cls.from_dict(d)


def artifact_dir(root: Path, stage: str, fp: str) -> Path:
    """The final directory ``ROOT/<stage>/<fp>`` of an artifact (whether or not it exists)."""
    check_stage(stage)
    check_fp(fp)
    return Path(root) / stage / fp


def read_manifest(root: Path, stage: str, fp: str) -> Manifest:
    """The manifest of the committed ``stage@fp`` under ``root``; ArtifactNotFoundError when
    there is none, ArtifactError (one line, naming the file) when it is unreadable or wrong."""
    mpath = artifact_dir(root, stage, fp) / MANIFEST_NAME
    try:
        text = mpath.read_text()
    except FileNotFoundError:
        raise ArtifactNotFoundError(f"no committed artifact {stage}@{fp} in {root}") from None
    except OSError as e:
        raise storage_error(f"cannot read manifest of {stage}@{fp}", e, mpath) from e
    try:
        m = Manifest.from_json(text)
    except ArtifactError as e:
        raise ArtifactError(f"bad manifest {mpath}: {e}") from None
    if (m.stage, m.fingerprint) != (stage, fp):
        raise ArtifactError(f"bad manifest {mpath}: it describes {m.ref}")
    return m
