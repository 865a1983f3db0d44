"""Refactors change no bytes: a small fixed chain (synth -> curate -> features -> stats -> pca ->
latents) gives the fingerprints, file digests and values pinned in ``tests/data/pinned_chain.json``,
on any CPU.

What is pinned, and how exactly:

- fingerprints and lineage (input shard digests included): always equal. The synthetic
  generator writes the same bytes on every CPU (``tests/test_portable_bytes.py``), and a
  fingerprint depends only on configs, schema versions and input fingerprints.
- file digests of the data stages (curate, features, stats, latents' ``complete`` arrays and
  every metadata file): equal, where the byte-writing libraries are the pinned versions
  (else skipped with the drift named: Parquet writers put their version in the file; a
  failure instead where EV_REQUIRE_PINNED=1, as `make test` and .ci/run set: their venvs
  install the lock ``constraints.txt``, which holds those versions).
  Their arithmetic is exact or elementwise IEEE (float64 cos / sin of the ego frame go to
  libm; a last-bit difference there would have to cross a float32 rounding to show).
- files computed through BLAS / LAPACK (pca: the covariance products and ``eigh``, its
  reconstruction analysis, markdown and figures; latents: the ``z_norm`` projection): their
  last bits depend on the CPU's BLAS kernels (OpenBLAS picks them by core type), so their
  names are pinned, and their values within the tolerances of `TOLERANCES` (see there why).
- a second build of pca and latents on this machine gives the same bytes as the first.

``test_an_older_cpu_gives_the_pinned_chain`` runs the whole chain in a subprocess that
computes as an older CPU would (numpy's optional SIMD targets, glibc's FMA builds of libm and
OpenBLAS's kernel for this core type all turned off; see ``test_portable_bytes.emulated_cpu_env``)
and holds it to the same pins. To re-pin after an intended change of bytes:
``EV_REPIN=1 python -m pytest tests/test_pinned_chain.py`` (and say why in the commit).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from pipelines.cli import main
from womd_curation.synthetic import SyntheticConfig, generate_shards

PIN = Path(__file__).parent / "data" / "pinned_chain.json"
REPO = Path(__file__).resolve().parents[1]
CHAIN = ("curate", "features", "stats", "pca", "latents")
BYTE_WRITERS = ("numpy", "pyarrow", "polars", "zarr", "scikit-learn", "protobuf", "numcodecs")
BLAS_STAGES = ("pca", "latents")
REQUIRE_ENV = "EV_REQUIRE_PINNED"  # set: a drift of BYTE_WRITERS fails instead of skipping
LOCK = REPO / "constraints.txt"

# Absolute tolerances of the BLAS-derived values (first matching key prefix wins). Measured
# between this machine's default run and the emulated older CPU (AVX-512 vs AVX2 / baseline
# numpy, OpenBLAS SkylakeX vs Haswell / Nehalem kernels): variances <= 1.4e-15, components
# <= 2.8e-9, z <= 1.9e-9 (one float32 ulp), reconstruction errors <= 3.3e-9 m.
TOLERANCES = (
    # unit-norm PCA directions: a rounding-level change of the covariance (~n * eps * |C| =
    # 7e-14) turns component k by ~that / (its eigenvalue gap); the smallest kept gap here is
    # 1.9e-7 (components 16 / 17), so 3.5e-7 at worst
    ("pca/codec/pca.npz:components", 1e-6),
    # whitened latents (|z| <= ~4, z_norm stored as float32: 1e-6 is ~4 float32 ulps), moved
    # by the components' change along the data
    ("pca/codec/latent_range.json", 1e-6),
    ("latents/", 1e-6),
    # reconstruction errors in metres: 1 um, physically nothing
    ("pca/analysis.parquet:mean_error_m", 1e-6),
    ("pca/analysis.parquet:max_error_m", 1e-6),
    ("pca/analysis.parquet:final_mean_error_m", 1e-6),
    # variances, ratios, the mean (O(1) values): eigenvalues move by at most |delta C| ~ 7e-14
    ("pca/", 1e-12),
)
FULL_VALUES = 1024  # arrays up to this size are pinned value by value, larger ones by probes
N_PROBES = 4


def _tolerance(key: str) -> float:
    return next(tol for prefix, tol in TOLERANCES if key.startswith(prefix))


def _versions() -> dict[str, str]:
    from importlib import metadata

    found = {}
    for name in BYTE_WRITERS:
        try:
            found[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            found[name] = "absent"
    return found


def blas_derived(stage: str, name: str) -> bool:
    """Files whose bytes depend on the CPU's BLAS kernels (values compared, not bytes)."""
    if stage == "pca":
        return name not in ("codec/codec.json", "codec/isotropic.json")  # copies / constants
    if stage == "latents":
        return "/z_norm/c/" in name  # the projection's chunks; `complete` and metadata are exact
    return False


def _artifact(root: Path, stage: str) -> Path:
    (d,) = [p for p in (root / "art" / stage).iterdir() if not p.name.startswith(".")]
    return d


def _manifests(root: Path) -> dict[str, dict]:
    chain = {}
    for stage in CHAIN:
        m = json.loads((_artifact(root, stage) / "manifest.json").read_text())
        chain[stage] = {"fingerprint": m["fingerprint"], "inputs": m["inputs"],
                        "files": {k: v["sha256"] for k, v in sorted(m["files"].items())}}
    return chain


def _run_chain(root: Path) -> dict[str, dict]:
    generate_shards(root / "in" / "training", SyntheticConfig(num_scenarios=40, num_shards=2, seed=5))
    generate_shards(root / "in" / "validation", SyntheticConfig(num_scenarios=10, num_shards=1, seed=6))
    assert main(["run", "data", "--input", str(root / "in"), "--artifacts", str(root / "art"),
                 "--workers", "1", "--no-progress"]) == 0
    return _manifests(root)


# ---------------------------------------------------------------- values of the BLAS-derived files


def _raw_values(root: Path) -> dict[str, object]:
    """key -> array or exact value, for everything the BLAS-derived files hold."""
    import pyarrow.parquet as pq
    import zarr

    pca = _artifact(root, "pca")
    out: dict[str, object] = {}
    with np.load(pca / "codec" / "pca.npz") as z:
        k = len(z["components"])
        assert np.array_equal(z["components_all"][:k], z["components"])
        assert np.array_equal(z["explained_variance_all"][:k], z["explained_variance"])
        for name in ("components", "explained_variance", "explained_variance_all",
                     "explained_variance_ratio", "mean"):
            out[f"pca/codec/pca.npz:{name}"] = z[name]
        # components_all past the kept ones: eigenvalue gaps down to ~1e-11 and, past the
        # rank, an arbitrary basis of the null space; their shape only (the analysis below
        # measures what they reconstruct)
        out["pca/codec/pca.npz:components_all.shape"] = list(z["components_all"].shape)
    for name in ("pca.json", "latent_range.json"):
        for key, v in json.loads((pca / "codec" / name).read_text()).items():
            out[f"pca/codec/{name}:{key}"] = np.asarray(v, dtype=np.float64) if (
                isinstance(v, (float, list))) else v
    for col, v in pq.read_table(pca / "analysis.parquet").to_pydict().items():
        out[f"pca/analysis.parquet:{col}"] = np.asarray(v, dtype=np.float64) if (
            isinstance(v[0], float)) else v
    lat = _artifact(root, "latents") / "latents.zarr"
    for split in sorted(p.name for p in lat.iterdir() if p.is_dir()):
        out[f"latents/{split}/z_norm"] = zarr.open_array(str(lat / split / "z_norm"), mode="r")[:]
    return out


def _probes(n: int) -> np.ndarray:
    p = np.random.default_rng(24).standard_normal((N_PROBES, n))
    return p / np.sqrt((p * p).sum(axis=1, keepdims=True))


def _pinned_form(v: object) -> object:
    """What the pin holds of a value: small arrays whole, large ones as each row's projections
    on N_PROBES fixed unit vectors (a change of a row by d moves them by at most |d|)."""
    if not isinstance(v, np.ndarray):
        return v
    a = v.astype(np.float64)
    if a.size <= FULL_VALUES:
        return {"shape": list(a.shape), "values": a.ravel().tolist()}
    rows = a.reshape(len(a), -1)
    return {"shape": list(a.shape),
            "row_probes": (rows[:, None, :] * _probes(rows.shape[1])[None]).sum(axis=2).ravel().tolist()}


def values(root: Path) -> dict[str, object]:
    return {k: _pinned_form(v) for k, v in _raw_values(root).items()}


def value_mismatches(got: dict[str, object], want: dict[str, object]) -> list[str]:
    bad = []
    if sorted(got) != sorted(want):
        bad.append(f"keys differ: {sorted(set(got) ^ set(want))}")
    for key in sorted(set(got) & set(want)):
        g, w = got[key], want[key]
        if not isinstance(w, dict):
            if g != w:
                bad.append(f"{key}: {g!r} != {w!r}")
            continue
        if g["shape"] != w["shape"] or set(g) != set(w):
            bad.append(f"{key}: shape {g['shape']} != {w['shape']}")
            continue
        field = "values" if "values" in w else "row_probes"
        diff = np.abs(np.asarray(g[field]) - np.asarray(w[field]))
        tol = _tolerance(key)
        if not (diff <= tol).all():  # NaN fails too
            bad.append(f"{key}: max |diff| {np.nanmax(diff):.3g} > {tol:g}")
    return bad


# ---------------------------------------------------------------- the chain here


@pytest.fixture(scope="module")
def chain_root(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("pinned")
    chain = _run_chain(root)
    if os.environ.get("EV_REPIN"):
        for stage in CHAIN:
            files = chain[stage].pop("files")
            chain[stage]["files"] = {k: v for k, v in files.items() if not blas_derived(stage, k)}
            chain[stage]["blas_files"] = sorted(k for k in files if blas_derived(stage, k))
        PIN.parent.mkdir(exist_ok=True)
        PIN.write_text(json.dumps({"versions": _versions(), "chain": chain,
                                   "values": values(root)}, indent=1) + "\n")
    return root


@pytest.fixture(scope="module")
def measured(chain_root) -> dict[str, dict]:
    return _manifests(chain_root)


@pytest.fixture(scope="module")
def pinned() -> dict:
    return json.loads(PIN.read_text())


def check_fingerprints(measured: dict, pinned: dict) -> None:
    for stage in CHAIN:
        want, got = pinned["chain"][stage], measured[stage]
        assert (got["fingerprint"], got["inputs"]) == (want["fingerprint"], want["inputs"]), stage


def check_file_names(measured: dict, pinned: dict) -> None:
    for stage in CHAIN:
        want = pinned["chain"][stage]
        assert sorted(measured[stage]["files"]) == sorted([*want["files"], *want["blas_files"]]), stage
        assert sorted(k for k in measured[stage]["files"] if blas_derived(stage, k)) == \
            want["blas_files"], stage


def version_drift(pinned_versions: dict[str, str], installed: dict[str, str]) -> dict[str, str]:
    """{library: "pinned -> installed"} of the byte writers whose versions differ."""
    return {k: f"{pinned_versions.get(k)} -> {v}" for k, v in installed.items()
            if pinned_versions.get(k) != v}


def require_pinned_versions(drift: dict[str, str]) -> None:
    """Nothing when there is no drift. Else a failure where the run asks for the pinned
    versions (EV_REQUIRE_PINNED=1: `make test`, .ci/run, whose venvs install the lock
    constraints.txt), a skip naming the drift elsewhere."""
    if not drift:
        return
    what = f"byte-writing libraries differ from the pin ({drift})"
    if os.environ.get(REQUIRE_ENV, "") not in ("", "0"):
        pytest.fail(f"{what}, and {REQUIRE_ENV} is set: install the lock (pip install -c "
                    f"constraints.txt ...) or re-pin (EV_REPIN=1) with the new versions in "
                    f"constraints.txt", pytrace=False)
    pytest.skip(f"{what}; fingerprints, file names and values were still compared "
                f"({REQUIRE_ENV}=1 makes this a failure)")


def check_portable_digests(measured: dict, pinned: dict) -> None:
    require_pinned_versions(version_drift(pinned["versions"], _versions()))
    for stage in CHAIN:
        want, got = pinned["chain"][stage]["files"], measured[stage]["files"]
        changed = sorted(k for k in want if want[k] != got[k])
        assert not changed, f"{stage}: bytes changed in {changed}"


def test_fingerprints_and_lineage_are_the_pinned_ones(measured, pinned):
    check_fingerprints(measured, pinned)


def test_file_names_are_the_pinned_ones(measured, pinned):
    check_file_names(measured, pinned)


def test_file_digests_are_the_pinned_ones(measured, pinned):
    """Every file that no BLAS reduction computes: byte for byte."""
    check_portable_digests(measured, pinned)


def test_blas_derived_values_are_the_pinned_ones_within_tolerance(chain_root, pinned):
    bad = value_mismatches(values(chain_root), pinned["values"])
    assert not bad, bad


def test_a_rebuild_here_gives_the_same_bytes(chain_root, measured, tmp_path):
    """Same machine, same inputs: pca and latents (the BLAS stages) are built again from the
    committed features and stats and come out byte-identical (the data stages are pinned
    byte for byte above)."""
    art = tmp_path / "art"
    for stage in CHAIN:
        if stage not in BLAS_STAGES:
            shutil.copytree(chain_root / "art" / stage, art / stage)
    for stage in BLAS_STAGES:
        assert main(["run", stage, "--artifacts", str(art), "--workers", "1", "--no-progress"]) == 0
    again = _manifests(tmp_path)
    for stage in BLAS_STAGES:
        assert again[stage] == measured[stage], stage


# ---------------------------------------------------------------- the pinned versions


def _lock_versions(text: str) -> dict[str, str]:
    """{normalised name: version} of a constraints file's ``name==version`` lines."""
    found = {}
    for line in text.splitlines():
        name, sep, version = line.split("#", 1)[0].strip().partition("==")
        if sep:
            found[name.strip().lower().replace("_", "-")] = version.strip()
    return found


def test_the_lock_installs_the_pinned_byte_writers(pinned):
    """constraints.txt (what `make install` and .ci/run install) holds each byte writer at
    the version the pin was made with, so that the digest check runs there."""
    lock = _lock_versions(LOCK.read_text())
    assert {k: lock.get(k) for k in BYTE_WRITERS} == pinned["versions"]


def test_a_drift_fails_when_the_pinned_versions_are_required(monkeypatch):
    drift = version_drift({"numpy": "2.4.6", "zarr": "3.1.6"}, {"numpy": "2.5.0", "zarr": "3.1.6"})
    assert drift == {"numpy": "2.4.6 -> 2.5.0"}
    monkeypatch.setenv(REQUIRE_ENV, "1")
    with pytest.raises(pytest.fail.Exception, match=r"numpy.*2\.4\.6 -> 2\.5\.0"):
        require_pinned_versions(drift)
    require_pinned_versions({})                                   # no drift: nothing
    monkeypatch.delenv(REQUIRE_ENV)
    with pytest.raises(pytest.skip.Exception, match="2.4.6 -> 2.5.0"):
        require_pinned_versions(drift)                            # a plain run: a skip
    monkeypatch.setenv(REQUIRE_ENV, "0")
    with pytest.raises(pytest.skip.Exception):
        require_pinned_versions(drift)


# ---------------------------------------------------------------- the chain on an older CPU


@pytest.fixture(scope="module")
def older_cpu(tmp_path_factory) -> tuple[Path, dict]:
    from test_portable_bytes import emulated_cpu_env, optional_simd_features

    root = tmp_path_factory.mktemp("pinned_older_cpu")
    env = emulated_cpu_env("baseline")
    env["PYTHONPATH"] = os.pathsep.join([str(REPO / "tests"), str(REPO), os.environ.get("PYTHONPATH", "")])
    out = subprocess.run([sys.executable, __file__, str(root)], env=env, cwd=REPO,
                         capture_output=True, text=True, timeout=900)
    assert out.returncode == 0, out.stderr[-4000:]
    simd = json.loads(out.stdout.splitlines()[-1])
    assert simd == [] or not optional_simd_features(), f"the subprocess still ran {simd}"
    return root, env


def test_an_older_cpu_gives_the_pinned_chain(older_cpu, pinned):
    """The chain computed as on a CPU without this one's SIMD targets, FMA libm and BLAS
    kernels: the same fingerprints and data-stage bytes, the BLAS-derived values within
    tolerance."""
    root, env = older_cpu
    got = _manifests(root)
    check_fingerprints(got, pinned)
    check_file_names(got, pinned)
    bad = value_mismatches(values(root), pinned["values"])
    assert not bad, (f"with NPY_DISABLE_CPU_FEATURES={env['NPY_DISABLE_CPU_FEATURES']!r}, "
                     f"OPENBLAS_CORETYPE={env.get('OPENBLAS_CORETYPE')}: {bad}")
    check_portable_digests(got, pinned)


if __name__ == "__main__":  # the emulated run: python tests/test_pinned_chain.py ROOT
    from test_portable_bytes import optional_simd_features

    _run_chain(Path(sys.argv[1]))
    print(json.dumps(optional_simd_features()))
