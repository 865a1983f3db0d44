"""The synthetic generator writes the same bytes for a seed on any CPU (issue 24).

numpy dispatches its transcendental ufuncs by CPU feature (on an AVX-512 CPU exp, log, log1p,
arctan2 and `**` run other kernels than on an AVX2 or a baseline x86-64 CPU, a few ulps
apart), glibc dispatches sin / cos / exp / log / atan2 to FMA and non-FMA builds, and OpenBLAS
picks its kernels by core type. The generator computes everything it writes through
`womd_curation.synthetic.fmath` (IEEE-754 basic operations only) and without matrix products,
so none of those choices reaches its output. Proof: shards regenerated in a subprocess with
every optional SIMD target of this CPU disabled (``NPY_DISABLE_CPU_FEATURES``; numpy refuses
to disable baseline features, so only the dispatch targets this CPU has are named), glibc's
AVX / AVX2 / FMA variants disabled (``GLIBC_TUNABLES``) and another OpenBLAS kernel
(``OPENBLAS_CORETYPE``) are byte-identical to the shards of this process. The environment
only ever changes in the subprocess.
"""

from __future__ import annotations

import ast
import hashlib
import json
import os
import platform
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from womd_curation.synthetic import LAYOUTS, MANEUVERS, SyntheticConfig, fmath, generate_shards, read_truth

REPO = Path(__file__).resolve().parents[1]
GLIBC_NO_FMA = ("glibc.cpu.hwcaps=-AVX_Usable,-AVX2_Usable,-FMA_Usable,-FMA4_Usable,"
                "-AVX,-AVX2,-FMA,-FMA4")  # names of glibc < 2.33 and >= 2.33; unknown ones are ignored
# What each emulated CPU turns off: numpy's AVX-512 targets only (an AVX2 CPU such as the
# AMD EPYC of issue 24), or every optional target plus glibc's FMA builds (a baseline x86-64).
EMULATIONS = ("no_avx512", "baseline")


def optional_simd_features() -> list[str]:
    """numpy's dispatch targets that this CPU has (the names NPY_DISABLE_CPU_FEATURES accepts;
    numpy ignores unknown names and refuses baseline ones)."""
    try:
        from numpy._core import _multiarray_umath as um
    except ImportError:  # numpy 1.x
        from numpy.core import _multiarray_umath as um
    return [f for f in um.__cpu_dispatch__ if um.__cpu_features__.get(f)]


def _avx512(feature: str) -> bool:
    return "AVX512" in feature or feature == "X86_V4"


def _blas_core() -> str | None:
    try:
        from threadpoolctl import threadpool_info
    except ImportError:
        return None
    cores = [i.get("architecture") for i in threadpool_info() if i.get("internal_api") == "openblas"]
    return cores[0] if cores else None


def emulated_cpu_env(kind: str = "baseline") -> dict[str, str]:
    """os.environ for a subprocess that computes as an older CPU would: `kind` "no_avx512"
    disables numpy's AVX-512 targets; "baseline" every optional numpy target and glibc's FMA /
    AVX builds of libm. Both run another OpenBLAS kernel set (`other_blas_core`)."""
    assert kind in EMULATIONS, kind
    have = optional_simd_features()
    off = [f for f in have if _avx512(f)] if kind == "no_avx512" else have
    env = dict(os.environ)
    env["NPY_DISABLE_CPU_FEATURES"] = " ".join(off)
    if kind == "baseline":
        env["GLIBC_TUNABLES"] = GLIBC_NO_FMA
    core = other_blas_core()
    if core:
        env["OPENBLAS_CORETYPE"] = core
    return env


def other_blas_core() -> str | None:
    """An OpenBLAS x86-64 kernel set this CPU can run other than the one it runs: Haswell's
    (AVX2 + FMA, as on the AMD EPYC of issue 24), else Nehalem's (SSE4.2, every x86-64-v2
    CPU). None off x86-64."""
    if platform.machine().lower() not in ("x86_64", "amd64"):
        return None
    try:
        from numpy._core._multiarray_umath import __cpu_features__ as have
    except ImportError:  # numpy 1.x
        from numpy.core._multiarray_umath import __cpu_features__ as have
    current = _blas_core()
    usable = (["Haswell"] if have.get("AVX2") and have.get("FMA3") else []) + ["Nehalem", "Core2"]
    return next(c for c in usable if c != current)


def _pythonpath() -> str:
    return os.pathsep.join([str(REPO / "tests"), str(REPO), os.environ.get("PYTHONPATH", "")])


# ---------------------------------------------------------------- the generator's bytes

DATASETS = {  # the pinned chain's training set and more (every layout, maneuver and control; the
    # realistic maneuver mix of issue 30 makes waiting at a red light rare) and WOMD-size scenes
    "small": SyntheticConfig(num_scenarios=60, num_shards=2, seed=5),
    "real": SyntheticConfig(num_scenarios=3, num_shards=1, seed=0, size="real"),
}


def _probe_inputs() -> dict[str, np.ndarray]:
    rng = np.random.default_rng(24)
    return {"x": rng.uniform(-60.0, 60.0, 4096), "y": rng.normal(0.0, 3.0, 4096),
            "u": rng.random(4096), "e": rng.uniform(-30.0, 30.0, 4096)}


def math_digests(own: bool) -> dict[str, str]:
    """sha256 of fmath's results (own=True) or numpy's (own=False) on fixed inputs."""
    a = _probe_inputs()
    m = fmath if own else np
    out = {"sin": m.sin(a["x"]), "cos": m.cos(a["x"]), "arctan2": m.arctan2(a["y"], a["x"]),
           "exp": m.exp(a["e"]), "log": m.log(a["u"]), "log1p": m.log1p(-a["u"]),
           "hypot": m.hypot(a["x"], a["y"])}
    return {k: hashlib.sha256(np.ascontiguousarray(v).tobytes()).hexdigest() for k, v in out.items()}


def write_datasets(root: Path) -> None:
    for name, cfg in DATASETS.items():
        generate_shards(root / name, cfg)


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def here(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("portable_here")
    write_datasets(root)
    return root


def _elsewhere(root: Path, kind: str) -> dict:
    code = ("import json, sys; from pathlib import Path; import test_portable_bytes as t; "
            "t.write_datasets(Path(sys.argv[1])); "
            "print(json.dumps({'simd': t.optional_simd_features(), 'own': t.math_digests(True), "
            "'numpy': t.math_digests(False)}))")
    env = {**emulated_cpu_env(kind), "PYTHONPATH": _pythonpath()}
    out = subprocess.run([sys.executable, "-c", code, str(root)], env=env, cwd=REPO,
                         capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    return json.loads(out.stdout.splitlines()[-1])


@pytest.mark.parametrize("kind", EMULATIONS)
def test_shards_are_byte_identical_with_the_cpu_features_disabled(here, tmp_path, kind):
    have = optional_simd_features()
    if kind == "no_avx512" and not any(_avx512(f) for f in have):
        pytest.skip(f"this CPU has no AVX-512 target to disable ({have})")
    report = _elsewhere(tmp_path, kind)
    off = emulated_cpu_env(kind)["NPY_DISABLE_CPU_FEATURES"].split()
    assert not set(off) & set(report["simd"]), f"the subprocess still ran {report['simd']}"
    mine, theirs = _files(here), _files(tmp_path)
    assert sorted(mine) == sorted(theirs)
    assert any(k.endswith("-of-00002") for k in mine) and any("real/" in k for k in mine)
    changed = sorted(k for k in mine if mine[k] != theirs[k])
    assert not changed, (f"{kind} ({' '.join(off) or 'nothing'} off, OPENBLAS_CORETYPE="
                         f"{emulated_cpu_env(kind).get('OPENBLAS_CORETYPE')}): bytes differ in "
                         f"{changed}")
    assert report["own"] == math_digests(True), "fmath's results depend on the CPU features"


def test_the_emulation_changes_numpys_own_functions():
    """The check above means something: on an AVX-512 CPU, numpy's own functions (exp, log,
    log1p, arctan2 with numpy 2.4) give other bits with the AVX-512 targets off (numpy ignores
    names it does not know, so a renamed target would silently emulate nothing)."""
    have = optional_simd_features()
    if not any(_avx512(f) for f in have):
        pytest.skip(f"numpy's float64 kernels of this CPU ({have}) may equal the baseline ones")
    code = "import json, test_portable_bytes as t; print(json.dumps(t.math_digests(False)))"
    env = {**emulated_cpu_env("no_avx512"), "PYTHONPATH": _pythonpath()}
    out = subprocess.run([sys.executable, "-c", code], env=env, cwd=REPO, capture_output=True,
                         text=True, timeout=120, check=True)
    theirs, mine = json.loads(out.stdout), math_digests(False)
    assert any(theirs[k] != mine[k] for k in mine), \
        "disabling the AVX-512 targets changed none of numpy's results: the emulation emulates nothing"


def test_the_datasets_cover_every_layout_and_maneuver(here):
    rows = read_truth(here / "small")
    assert {r.layout for r in rows} == set(LAYOUTS)
    assert {r.sdc_maneuver for r in rows} == set(MANEUVERS)
    assert {r.control for r in rows} == {"signal", "all_stop", "minor_stop", "none"}


# ---------------------------------------------------------------- no dispatched maths in the generator

_DISPATCHED = {"sin", "cos", "tan", "arcsin", "arccos", "arctan", "arctan2", "sinh", "cosh",
               "tanh", "arcsinh", "arccosh", "arctanh", "exp", "exp2", "expm1", "log", "log2",
               "log10", "log1p", "logaddexp", "logaddexp2", "hypot", "power", "float_power",
               "cbrt", "dot", "matmul", "inner", "outer", "tensordot", "einsum", "vdot", "linalg",
               "sinc", "i0", "pow", "atan", "atan2", "asin", "acos", "erf", "erfc", "gamma",
               "lgamma"}


def _violations(path: Path) -> list[str]:
    out = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) \
                and node.value.id in ("np", "numpy", "math") and node.attr in _DISPATCHED:
            out.append(f"{path.name}:{node.lineno} {node.value.id}.{node.attr}")
        elif isinstance(node, ast.BinOp) and isinstance(node.op, (ast.Pow, ast.MatMult)) and not (
                isinstance(node.left, ast.Constant) and isinstance(node.right, ast.Constant)):
            out.append(f"{path.name}:{node.lineno} {type(node.op).__name__}")
    return out


def test_the_generator_uses_no_cpu_dispatched_maths():
    """numpy's / the C library's transcendental functions, `**` and BLAS products differ
    between CPUs; the generator goes through fmath instead (constant folding is fine)."""
    found = []
    for path in sorted((REPO / "womd_curation" / "synthetic").glob("*.py")):
        if path.name != "fmath.py":
            found += _violations(path)
    assert not found, found


# ---------------------------------------------------------------- fmath itself


def _ulps(got: np.ndarray, want: np.ndarray) -> float:
    return float(np.max(np.abs(got - want) / np.spacing(np.maximum(np.abs(want), 1e-300))))


def test_fmath_is_as_accurate_as_numpy():
    rng = np.random.default_rng(1)
    x = np.concatenate([rng.uniform(-1.0, 1.0, 20000), rng.uniform(-60.0, 60.0, 20000),
                        rng.uniform(-1e5, 1e5, 20000)])
    s, c = fmath.sincos(x)
    assert _ulps(s, np.sin(x)) <= 2 and _ulps(c, np.cos(x)) <= 2
    y, z = rng.normal(size=40000) * 10.0 ** rng.uniform(-4, 4, 40000), \
        rng.normal(size=40000) * 10.0 ** rng.uniform(-4, 4, 40000)
    assert _ulps(fmath.arctan2(y, z), np.arctan2(y, z)) <= 2
    e = rng.uniform(-700.0, 700.0, 40000)
    assert _ulps(fmath.exp(e), np.exp(e)) <= 2
    p = 10.0 ** rng.uniform(-300, 300, 40000)
    assert _ulps(fmath.log(p), np.log(p)) <= 2
    u = rng.random(40000)
    assert _ulps(fmath.log1p(-u), np.log1p(-u)) <= 4 and _ulps(fmath.log1p(u * 1e-9), np.log1p(u * 1e-9)) <= 4
    assert _ulps(fmath.hypot(y, z), np.hypot(y, z)) <= 2


def test_fmath_scalars_and_arrays_give_the_same_bits():
    a = _probe_inputs()
    cases = [(fmath.sin, ("x",)), (fmath.cos, ("x",)), (fmath.arctan2, ("y", "x")),
             (fmath.exp, ("e",)), (fmath.log, ("u",)), (fmath.log1p, ("u",)), (fmath.hypot, ("x", "y"))]
    for f, names in cases:
        arrays = [a[n][:500] for n in names]
        scalars = np.array([f(*(float(v[i]) for v in arrays)) for i in range(500)])
        assert f(*arrays).tobytes() == scalars.tobytes(), f.__name__
        assert isinstance(f(*(float(v[0]) for v in arrays)), float)


def test_fmath_special_values_are_numpys():
    special = [0.0, -0.0, 1.0, -1.0, 3.5, -3.5, np.inf, -np.inf, np.nan]
    with np.errstate(all="ignore"):
        for yv in special:
            for xv in special:
                want = float(np.arctan2(yv, xv))
                for got in (fmath.arctan2(yv, xv), float(fmath.arctan2(np.array([yv]), np.array([xv]))[0])):
                    assert (np.isnan(got) and np.isnan(want)) or (
                        got == pytest.approx(want, abs=1e-15) and np.signbit(got) == np.signbit(want)), (yv, xv)
        for v in special + [800.0, -800.0, 1e-310]:
            for f, g in ((fmath.exp, np.exp), (fmath.log, np.log), (fmath.log1p, np.log1p),
                         (fmath.sin, np.sin), (fmath.cos, np.cos)):
                want = float(g(v))
                for got in (f(v), float(f(np.array([v]))[0])):
                    assert (np.isnan(got) and np.isnan(want)) or got == pytest.approx(want, rel=1e-15, abs=1e-300), \
                        (f.__name__, v, got, want)
