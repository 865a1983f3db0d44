"""Helpers shared by the artifact store tests."""

from __future__ import annotations

import subprocess
import sys
import textwrap
import time

from pipelines.artifacts import ArtifactStore, Manifest, fingerprint

CFG = {"min_displacement_m": 1.0, "max_consecutive_invalid": 4, "ego": "sdc",
       "require_valid_at_current": True}
SHARDS = {"shards": [{"path": "training/a.tfrecord", "size": 10, "digest": "0" * 64}]}
SUBPROCESS_TIMEOUT = 30


def fp_for(cfg=CFG, inputs=SHARDS, stage="curate", version=1) -> str:
    return fingerprint(stage, version, cfg, inputs)


def commit_simple(store: ArtifactStore, cfg=CFG, payload: bytes = b"rows", stage="curate",
                  inputs=SHARDS) -> Manifest:
    fp = fp_for(cfg, inputs, stage)
    with store.writer(stage, fp) as w:
        (w.out_dir / "data").mkdir()
        (w.out_dir / "data" / "part-0.bin").write_bytes(payload)
        (w.out_dir / "summary.json").write_text('{"n": 1}')
        return w.commit(schema_version=1, config=cfg, inputs=inputs, counts={"records": 3},
                        wall_time_s=0.5)


def run_script(code: str, *args: str, **kw) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-c", textwrap.dedent(code), *args],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kw)


def read_until(stream, marker: str, timeout: float = SUBPROCESS_TIMEOUT) -> list[str]:
    """Lines from a subprocess pipe up to (and including) the first one containing marker."""
    deadline = time.monotonic() + timeout
    lines = []
    while time.monotonic() < deadline:
        line = stream.readline()
        if not line:
            break
        lines.append(line)
        if marker in line:
            return lines
    raise AssertionError(f"{marker!r} not seen; got {lines!r}")
