"""Refactors change no bytes: the fingerprints and file digests of a small fixed chain
(synth -> curate -> features -> stats -> pca -> latents) equal the ones pinned in
``tests/data/pinned_chain.json``.

Fingerprints depend only on the project (configs, schema versions, input digests), so they
are compared always. File digests also depend on the libraries that write the bytes (the
Parquet writer's version string, compressor output, BLAS rounding in the PCA): where one of
those differs from the versions the pin was taken with, the digest comparison is skipped with
the reason, rather than failing on a change that is not ours. To re-pin after an intended
change of bytes: ``EV_REPIN=1 python -m pytest tests/test_pinned_chain.py`` (and say why in the
commit).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from pipelines.cli import main
from womd_curation.synthetic import SyntheticConfig, generate_shards

PIN = Path(__file__).parent / "data" / "pinned_chain.json"
CHAIN = ("curate", "features", "stats", "pca", "latents")
BYTE_WRITERS = ("numpy", "pyarrow", "polars", "zarr", "scikit-learn", "protobuf", "numcodecs")


def _versions() -> dict[str, str]:
    from importlib import metadata

    found = {}
    for name in BYTE_WRITERS:
        try:
            found[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            found[name] = "absent"
    return found


def _run_chain(root: Path) -> dict[str, dict]:
    generate_shards(root / "in" / "training", SyntheticConfig(num_scenarios=40, num_shards=2, seed=5))
    generate_shards(root / "in" / "validation", SyntheticConfig(num_scenarios=10, num_shards=1, seed=6))
    assert main(["run", "data", "--input", str(root / "in"), "--artifacts", str(root / "art"),
                 "--workers", "1", "--no-progress"]) == 0
    chain = {}
    for stage in CHAIN:
        (d,) = [p for p in (root / "art" / stage).iterdir() if not p.name.startswith(".")]
        m = json.loads((d / "manifest.json").read_text())
        chain[stage] = {"fingerprint": m["fingerprint"], "inputs": m["inputs"],
                        "files": {k: v["sha256"] for k, v in sorted(m["files"].items())}}
    return chain


@pytest.fixture(scope="module")
def measured(tmp_path_factory) -> dict[str, dict]:
    chain = _run_chain(tmp_path_factory.mktemp("pinned"))
    if os.environ.get("EV_REPIN"):
        PIN.parent.mkdir(exist_ok=True)
        PIN.write_text(json.dumps({"versions": _versions(), "chain": chain}, indent=1) + "\n")
    return chain


@pytest.fixture(scope="module")
def pinned() -> dict:
    return json.loads(PIN.read_text())


def test_fingerprints_and_lineage_are_the_pinned_ones(measured, pinned):
    for stage in CHAIN:
        want, got = pinned["chain"][stage], measured[stage]
        assert (got["fingerprint"], got["inputs"]) == (want["fingerprint"], want["inputs"]), stage


def test_file_names_and_digests_are_the_pinned_ones(measured, pinned):
    for stage in CHAIN:
        assert sorted(measured[stage]["files"]) == sorted(pinned["chain"][stage]["files"]), stage
    now = _versions()
    drift = {k: f"{pinned['versions'].get(k)} -> {v}" for k, v in now.items()
             if pinned["versions"].get(k) != v}
    if drift:
        pytest.skip(f"byte-writing libraries differ from the pin ({drift}); fingerprints "
                    "were still compared")
    for stage in CHAIN:
        want, got = pinned["chain"][stage]["files"], measured[stage]["files"]
        changed = sorted(k for k in want if want[k] != got[k])
        assert not changed, f"{stage}: bytes changed in {changed}"
