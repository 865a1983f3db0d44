"""Config and artifacts: bad values are one-line errors naming the key (exit 2); artifacts are
never loaded with pickle; `pipelines verify` finds a modified, missing or extra file."""

from __future__ import annotations

import ast
import os
import shutil
from pathlib import Path

import numpy as np
import pytest

from _reliability import REPO, cli, dask_cluster, only, run_stage
from womd_curation.synthetic import SyntheticConfig, generate_shards

CORE_PACKAGES = ("womd_curation", "features", "latent", "models", "pipelines")


@pytest.fixture(scope="module")
def curated(tmp_path_factory):
    """A store holding one curate artifact of a small synthetic shard."""
    root = tmp_path_factory.mktemp("config")
    generate_shards(root / "in" / "training", SyntheticConfig(num_scenarios=6, num_shards=2,
                                                              seed=3))
    with dask_cluster(1) as address:
        r = run_stage("curate", root / "art", "--input", root / "in", "--scheduler", address)
        assert r.rc == 0, r.err
        yield {"root": root, "art": root / "art", "address": address}


# ---------------------------------------------------------------------------------------------
# Bad configuration: exit 2, one line naming the key


@pytest.mark.parametrize("override, needles", [
    ("curate.min_displacement_m=-1", ("curate.min_displacement_m", "must be >= 0")),
    ("curate.max_consecutive_invalid=-3", ("curate.max_consecutive_invalid", "must be >= 0")),
    ("features.agent_box_ahead_m=-5.0", ("features.agent_box_ahead_m", "must be >= 0")),
    ("stats.robust_quantile=0.7", ("stats.robust_quantile", "must be < 0.5")),
    ("curate.min_displacment_m=1", ("curate.min_displacment_m", "unknown key",
                                    "did you mean min_displacement_m")),
    ("features.num_agents=16.5", ("features.num_agents", "expected an integer")),
    ("curate.require_valid_at_current=yes", ("curate.require_valid_at_current",
                                             "expected a boolean")),
    ("features.map_feature_types=lane", ("features.map_feature_types", "expected an array")),
    ("features.map_feature_types=[\"lane\", \"river\"]", ("features.map_feature_types[1]",
                                                         "must be one of")),
    ("curate.min_displacement_m=nan", ("curate.min_displacement_m", "finite")),
    ("curat.min_displacement_m=1", ("curat", "unknown stage", "did you mean curate")),
    ("bogus.key=1", ("bogus", "unknown stage")),
    ("curate=1", ("--set curate=1", "STAGE.KEY=VALUE")),
])
def test_bad_override_is_exit_2_naming_the_key(tmp_path, override, needles):
    r = run_stage("curate", tmp_path / "art", "--input", tmp_path, "--set", override)
    r.assert_one_line_error(2, *needles)
    assert not (tmp_path / "art").exists()


@pytest.mark.parametrize("text, needles", [
    ("[curate]\nmin_displacement_m = -1.0\n", ("curate.min_displacement_m", "must be >= 0",
                                               "pipeline.toml")),
    ("[curate]\nmin_displacement_m = \"1.0\"\n", ("curate.min_displacement_m",
                                                  "expected a float, got string")),
    ("[curate]\nthreshold = 3\n", ("curate.threshold", "unknown key")),
    ("[bogus]\nx = 1\n", ("bogus", "unknown stage")),
    ("[features]\nnum_agents = true\n", ("features.num_agents", "expected an integer")),
    ("[stats]\nrobust_quantile = [0.1]\n", ("stats.robust_quantile", "expected a float")),
    ("curate = 3\n", ("curate", "expected a table")),
    ("[curate\n", ("pipeline.toml", "invalid TOML")),
])
def test_bad_config_file_is_exit_2_naming_the_key(tmp_path, text, needles):
    cfg = tmp_path / "pipeline.toml"
    cfg.write_text(text)
    r = run_stage("curate", tmp_path / "art", "--input", tmp_path, "--config", cfg)
    r.assert_one_line_error(2, *needles)


def test_a_value_only_the_stage_can_check_is_exit_2_before_any_work(curated):
    # 0.15 s is within (0, 8] (the schema's rule) but not on the 10 Hz grid (the stage's).
    r = run_stage("features", curated["art"], "--scheduler", curated["address"],
                  "--set", "features.goal_route_offsets_s=[1.0, 0.15]")
    r.assert_one_line_error(2, "features.goal_route_offsets_s", "multiples of 0.1")
    assert not (curated["art"] / "features").exists()
    # and it is found before the missing upstream artifact is
    r = run_stage("features", curated["root"] / "empty", "--set",
                  "features.goal_route_offsets_s=[0.15]")
    r.assert_one_line_error(2, "features.goal_route_offsets_s")


def test_unknown_stage_on_the_command_line_is_exit_2(tmp_path):
    r = cli("run", "bogus", "--artifacts", tmp_path)
    assert r.rc == 2
    assert "invalid choice: 'bogus'" in r.err.strip().splitlines()[-1]


def test_unknown_stage_on_the_command_line_is_one_line(tmp_path):
    r = cli("run", "bogus", "--artifacts", tmp_path)
    assert r.rc == 2 and len(r.err.strip().splitlines()) == 1
    assert "invalid choice: 'bogus'" in r.err


def test_negative_workers_is_a_usage_error(tmp_path):
    r = cli("run", "curate", "--input", tmp_path, "--workers", "-1", "--artifacts", tmp_path)
    assert r.rc == 2 and len(r.err.strip().splitlines()) == 1 and "--workers" in r.err


def test_run_all_reports_a_bad_features_value_before_curating(tmp_path):
    r = cli("run", "all", "--input", tmp_path / "none", "--artifacts", tmp_path,
            "--set", "features.goal_route_offsets_s=[0.15]")
    assert r.rc == 2 and "features.goal_route_offsets_s" in r.err


# ---------------------------------------------------------------------------------------------
# No pickle


def _unsafe_calls(tree: ast.AST) -> list[str]:
    """Calls that can run code from data: pickle-family loads, torch.load without
    weights_only=True, any allow_pickle=True, and the modules that are pickle underneath."""
    found = []
    for node in ast.walk(tree):
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            names = [a.name for a in node.names] + ([node.module] if isinstance(
                node, ast.ImportFrom) and node.module else [])
            for name in names:
                if name.split(".")[0] in ("pickle", "cPickle", "_pickle", "dill",
                                          "cloudpickle", "joblib", "shelve", "marshal"):
                    found.append(f"line {node.lineno}: import {name}")
        if not isinstance(node, ast.Call):
            continue
        func = ast.unparse(node.func)
        kwargs = {k.arg: k.value for k in node.keywords if k.arg}
        for k, v in kwargs.items():
            if k == "allow_pickle" and not (isinstance(v, ast.Constant) and v.value is False):
                found.append(f"line {node.lineno}: {func}(allow_pickle={ast.unparse(v)})")
        last = func.rsplit(".", 1)[-1]
        if last in ("read_pickle", "Unpickler") or func in ("pickle.load", "pickle.loads"):
            found.append(f"line {node.lineno}: {func}")
        if func.endswith("torch.load") or func == "load" and "weights_only" in kwargs:
            w = kwargs.get("weights_only")
            if not (isinstance(w, ast.Constant) and w.value is True):
                found.append(f"line {node.lineno}: {func} without weights_only=True")
        if func in ("yaml.load", "yaml.unsafe_load") and "Loader" not in kwargs:
            found.append(f"line {node.lineno}: {func}")
    return found


def test_the_scanner_finds_what_it_looks_for():
    bad = ("import pickle\nfrom joblib import load\nx = pickle.loads(b)\n"
           "np.load(p, allow_pickle=True)\ntorch.load(f)\ntorch.load(f, weights_only=False)\n"
           "df = pd.read_pickle(p)\n")
    assert len(_unsafe_calls(ast.parse(bad))) == 7
    good = "np.load(p, allow_pickle=False)\ntorch.load(f, weights_only=True)\njson.load(f)\n"
    assert _unsafe_calls(ast.parse(good)) == []


def test_no_core_module_can_load_a_pickle():
    files = [p for pkg in CORE_PACKAGES for p in sorted((REPO / pkg).rglob("*.py"))
             if not p.name.endswith("_pb2.py")]
    assert len(files) > 30
    found = {str(p.relative_to(REPO)): hits for p in files
             if (hits := _unsafe_calls(ast.parse(p.read_text(), str(p))))}
    assert found == {}


class _Payload:
    """Unpickling this would create the marker file: proof that code ran from data."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (Path.touch, (self.marker,))


def test_artifact_readers_refuse_a_pickled_payload(tmp_path):
    from latent.npz import load_npz
    from pipelines.stages.features import _load_npz

    marker = tmp_path / "code-ran"
    evil = tmp_path / "evil.npz"
    np.savez(evil, z_norm=np.array([_Payload(marker)], dtype=object))
    with pytest.raises(ValueError, match="allow_pickle"):
        load_npz(evil)
    with pytest.raises(ValueError, match="allow_pickle"):
        _load_npz(evil.read_bytes())
    assert not marker.exists()


# ---------------------------------------------------------------------------------------------
# pipelines verify


@pytest.fixture
def copy(curated, tmp_path) -> tuple[Path, Path, str]:
    """(store, committed curate folder, its ref) of a fresh copy of the curated store."""
    art = tmp_path / "art"
    shutil.copytree(curated["art"], art)
    m = only(art, "curate")
    return art, art / "curate" / m.fingerprint, m.ref


def test_verify_passes_an_intact_store(copy):
    art, _, ref = copy
    r = cli("verify", "--artifacts", art)
    assert r.rc == 0 and r.out.strip() == f"{ref}: ok"
    assert cli("verify", ref.split("@")[0], "--artifacts", art).rc == 0
    assert cli("verify", ref[:len("curate@") + 6], "--artifacts", art).rc == 0


@pytest.mark.parametrize("damage, message", [
    ("flip", "digest mismatch: curation.parquet"),
    ("truncate", "size mismatch: curation.parquet"),
    ("delete", "missing file: curation.parquet"),
    ("extra", "extra file: notes.txt"),
    ("manifest_digest", "digest mismatch: curation.parquet"),
    ("manifest_config", "manifest config/inputs give fingerprint"),
    ("manifest_deleted", "manifest.json missing"),
])
def test_verify_detects_damage_and_exits_1(curated, copy, damage, message):
    import json

    art, final, ref = copy
    report = final / "curation.parquet"
    manifest = final / "manifest.json"
    if damage == "flip":
        data = bytearray(report.read_bytes())
        data[len(data) // 2] ^= 0x01
        report.write_bytes(bytes(data))
    elif damage == "truncate":
        report.write_bytes(report.read_bytes()[:-10])
    elif damage == "delete":
        report.unlink()
    elif damage == "extra":
        (final / "notes.txt").write_text("x")
    elif damage in ("manifest_digest", "manifest_config"):
        m = json.loads(manifest.read_text())
        if damage == "manifest_digest":
            m["files"]["curation.parquet"]["sha256"] = "0" * 64
        else:
            m["config"]["min_displacement_m"] = 2.0
        manifest.write_text(json.dumps(m))
    else:
        manifest.unlink()
    r = cli("verify", "--artifacts", art)
    assert r.rc == 1
    line = r.out.strip()
    assert line.startswith(f"{ref}: ") and message in line and "\n" not in line
    # --force rebuilds a damaged artifact in place.
    if damage in ("flip", "delete"):
        rebuilt = run_stage("curate", art, "--force", "--input", curated["root"] / "in",
                            "--scheduler", curated["address"])
        assert rebuilt.rc == 0, rebuilt.err
        assert cli("verify", "--artifacts", art).rc == 0


def test_verify_ignores_staging_left_by_a_crash(copy):
    art, final, ref = copy
    staging = art / "curate" / f".{'0' * 16}.partial" / "parts"
    staging.mkdir(parents=True)
    (staging / "000000").write_bytes(b"half")
    r = cli("verify", "--artifacts", art)
    assert r.rc == 0 and r.out.strip() == f"{ref}: ok"
    assert os.listdir(art / "curate")  # (still there: verify only reads)


def test_features_refuses_a_report_curated_without_the_current_step_filter(tmp_path):
    from womd_curation.synthetic import SyntheticConfig, generate_shards

    generate_shards(tmp_path / "in", SyntheticConfig(num_scenarios=4, num_shards=1, seed=5))
    art = tmp_path / "art"
    assert run_stage("curate", art, "--input", tmp_path / "in", "--workers", "1",
                     "--set", "curate.require_valid_at_current=false").rc == 0
    r = run_stage("features", art, "--workers", "1")
    assert r.rc == 1 and "require_valid_at_current=false" in r.err
    assert len(r.err.strip().splitlines()) == 1
