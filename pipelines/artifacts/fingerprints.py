"""Identity: canonical JSON, artifact fingerprints, the rules for stage names and
fingerprints, file content digests, and the package versions a manifest records."""

from __future__ import annotations

import functools
import hashlib
import json
import math
import os
import platform
import re
from collections.abc import Mapping
from importlib import metadata
from typing import Any

from pipelines.artifacts.errors import ArtifactError

FINGERPRINT_LEN = 16
STAGE_RE = re.compile(r"^[a-z][a-z0-9_]*$")
FP_RE = re.compile(rf"^[0-9a-f]{{{FINGERPRINT_LEN}}}$")
PREFIX_RE = re.compile(rf"^[0-9a-f]{{1,{FINGERPRINT_LEN}}}$")
SHA_RE = re.compile(r"^[0-9a-f]{64}$")
PACKAGES = ("numpy", "pyarrow", "polars", "zarr", "dask", "torch", "protobuf",
            "efficient-virtuoso")


def canon(obj: Any, where: str) -> Any:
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
            out[k] = canon(v, f"{where}.{k}")
        return out
    if isinstance(obj, (list, tuple)):
        return [canon(v, f"{where}[{i}]") for i, v in enumerate(obj)]
    raise ArtifactError(f"cannot fingerprint {where}: unsupported type {type(obj).__name__}")


def canonical_json(obj: Any) -> str:
    """Canonical JSON: sorted keys, no whitespace, tuples as lists, floats as ``repr``.

    Only None, bool, int, float (finite), str, lists/tuples and str-keyed mappings are allowed;
    anything else raises ArtifactError (a numpy scalar must be converted by the caller).
    """
    return json.dumps(canon(obj, "value"), sort_keys=True, separators=(",", ":"),
                      ensure_ascii=True, allow_nan=False)


def fingerprint(stage: str, schema_version: int, config: Mapping[str, Any],
                inputs: Mapping[str, Any]) -> str:
    """First 16 hex digits of sha256 over the canonical JSON of the four arguments.

    ``inputs`` maps an input stage name to that artifact's fingerprint, or for raw files holds
    a list of ``{"path", "size", "digest"}`` records (see :func:`describe_files`).
    """
    check_stage(stage)
    if isinstance(schema_version, bool) or not isinstance(schema_version, int):
        raise ArtifactError(f"schema_version of {stage} must be an int, got {schema_version!r}")
    payload = {"stage": stage, "schema_version": schema_version, "config": dict(config),
               "inputs": dict(inputs)}
    return hashlib.sha256(canonical_json(payload).encode()).hexdigest()[:FINGERPRINT_LEN]


def check_stage(stage: str) -> None:
    if not isinstance(stage, str) or not STAGE_RE.match(stage):
        raise ArtifactError(f"bad stage name {stage!r} (lowercase letters, digits, _)")


def check_fp(fp: str) -> None:
    if not isinstance(fp, str) or not FP_RE.match(fp):
        raise ArtifactError(f"bad fingerprint {fp!r} ({FINGERPRINT_LEN} lowercase hex digits)")


def sha256_file(path: str | os.PathLike[str]) -> str:
    """Hex sha256 of a file's content."""
    with open(path, "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


@functools.cache
def package_versions() -> dict[str, str]:
    """Versions of python and the installed data-stack packages (missing ones omitted)."""
    out = {"python": platform.python_version()}
    for name in PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            pass
    return out
