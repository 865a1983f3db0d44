"""`pipelines export-predictions`: the evaluate stage's samples as the official
MotionChallengeSubmission, decoded with Waymo's own protos (skipped where absent) and checked
in the global frame against the raw shards and evaluate's own numbers."""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import numpy as np
import polars as pl
import pytest

from pipelines.cli import main
from womd_curation.proto import motion_submission_pb2 as ours_pb
from womd_curation.submission import STEPS_2HZ, ego_to_global, endpoint_density_scores
from womd_curation.synthetic import SyntheticConfig, generate_shards

official = pytest.importorskip(
    "waymo_open_dataset.protos.motion_submission_pb2",
    reason="official schema absent: pip install --no-deps waymo-open-dataset-tf-2-12-0")
official_scenario = pytest.importorskip(
    "waymo_open_dataset.protos.scenario_pb2",
    reason="official schema absent: pip install --no-deps waymo-open-dataset-tf-2-12-0")

REPO = Path(__file__).resolve().parents[1]
TRAIN = ["--set", "train.preset=demo", "--set", "train.steps=8",
         "--set", "train.checkpoint_every=4", "--no-progress"]
EVAL = ["--set", "train.preset=demo", "--set", "train.steps=8",  # the models TRAIN trains
        "--set", "evaluate.experiment=main",
        "--set", "evaluate.num_steps=4", "--set", "evaluate.batch_scenes=5", "--no-progress"]


def _run(*args) -> int:
    return main([str(a) for a in args])


def _evaluated(root: Path, ego: str, train_scenarios: int = 40) -> Path:
    sets = ["--set", f"curate.ego={ego}"]
    generate_shards(root / "in" / "training", SyntheticConfig(num_scenarios=train_scenarios,
                                                              num_shards=2, seed=41))
    generate_shards(root / "in" / "validation", SyntheticConfig(num_scenarios=14, num_shards=2,
                                                                seed=42))
    art = root / "art"
    assert _run("run", "data", "--input", root / "in", "--artifacts", art, "--workers", "1",
                "--no-progress", *sets) == 0
    for over in (["train.model=diffusion", "train.goal=route"],
                 ["train.model=bc_mlp", "train.goal=route"]):
        assert _run("run", "train", "--artifacts", art, *TRAIN, *sets,
                    *[x for o in over for x in ("--set", o)]) == 0
    assert _run("run", "evaluate", "--artifacts", art, *EVAL, *sets) == 0
    return art


@pytest.fixture(scope="module")
def sdc(tmp_path_factory) -> Path:
    return _evaluated(tmp_path_factory.mktemp("export_sdc"), "sdc")


def _only(art: Path, stage: str) -> Path:
    (d,) = [p for p in (art / stage).iterdir() if not p.name.startswith(".")]
    return d


def _decode(path: Path):
    sub = official.MotionChallengeSubmission()
    sub.ParseFromString(path.read_bytes())
    return sub


def _truth(shards: Path) -> dict[tuple[str, int], tuple[np.ndarray, np.ndarray]]:
    """(scenario_id, object_id) -> (16, 2) global x, y and (16,) valid at the 2 Hz future steps,
    from the raw shards, parsed with the official Scenario schema."""
    from womd_curation.tfrecord import read_records

    out = {}
    for path in sorted(shards.glob("*.tfrecord*")):
        for raw in read_records(path):
            s = official_scenario.Scenario()
            s.ParseFromString(raw.data)
            steps = s.current_time_index + 1 + STEPS_2HZ
            for t in s.tracks:
                st = [t.states[i] for i in steps]
                out[s.scenario_id, t.id] = (np.array([[x.center_x, x.center_y] for x in st]),
                                            np.array([x.valid for x in st]))
    return out


def _min_ade(traj: np.ndarray, gt: np.ndarray, valid: np.ndarray) -> float:
    err = np.linalg.norm(traj - gt[None], axis=-1)[:, valid]     # (K, valid points)
    return float(err.mean(axis=1).min())


def test_our_schema_is_the_official_wire_format():
    from google.protobuf import descriptor_pb2

    def messages(module, package):
        fd = descriptor_pb2.FileDescriptorProto()
        module.DESCRIPTOR.CopyToProto(fd)
        for m in fd.message_type:
            for f in m.field:
                f.json_name = ""
                f.type_name = f.type_name.replace(f".{package}.", ".")
        return {m.name: m for m in fd.message_type}, fd.syntax

    theirs, syntax = messages(official, "waymo.open_dataset")
    mine, my_syntax = messages(ours_pb, "efficient_virtuoso.womd")
    assert my_syntax == syntax and set(mine) == set(theirs)
    for name in theirs:   # names, numbers, types, labels, packed options, oneofs, enums
        assert mine[name] == theirs[name], name


def _check_export(art: Path, out: Path) -> list[tuple[str, int]]:
    """Decode with the official schema; check pairs, shapes, scores and the global frame
    against the raw shards and evaluate's numbers. Returns the (scenario, object) pairs."""
    sub = _decode(out)
    assert sub.submission_type == official.MotionChallengeSubmission.MOTION_PREDICTION
    index = pl.read_parquet(_only(art, "features") / "index.parquet").filter(
        pl.col("split") == "validation").sort("sample_index")
    expected = list(zip(index["scenario_id"].to_list(), index["ego_object_id"].to_list()))
    got = [(sp.scenario_id, p.object_id) for sp in sub.scenario_predictions
           for p in sp.single_predictions.predictions]
    assert got == expected                   # every sample, in store order, grouped by scenario
    assert len({sp.scenario_id for sp in sub.scenario_predictions}) == len(sub.scenario_predictions)
    truth = _truth(art.parent / "in" / "validation")
    results = pl.read_parquet(_only(art, "evaluate") / "results.parquet").filter(
        (pl.col("method") == "diffusion") & (pl.col("k") == 6)).sort("sample_index")
    mine = []
    for sp in sub.scenario_predictions:
        for p in sp.single_predictions.predictions:
            assert len(p.trajectories) == 6
            conf = np.array([t.confidence for t in p.trajectories])
            assert np.all(conf > 0) and abs(conf.sum() - 1) < 1e-6
            traj = np.stack([np.stack([t.trajectory.center_x, t.trajectory.center_y], -1)
                             for t in p.trajectories])
            assert traj.shape == (6, 16, 2)
            gt, valid = truth[sp.scenario_id, p.object_id]
            # global frame: the scenario's world offset is thousands of metres; in the ego
            # frame the points would lie within ~100 m of 0
            assert np.abs(gt[valid]).max() > 100
            mine.append(_min_ade(traj, gt, valid) if valid.any() else np.nan)
    ref = results["min_ade_8s"].to_numpy()
    finite = np.isfinite(ref)
    assert finite.sum() >= 8
    # evaluate's WOMD minADE at 8 s (2 Hz points, K = 6, ego frame, float64) equals the one
    # measured on the exported float32 global points against the raw official Scenario
    np.testing.assert_allclose(np.array(mine)[finite], ref[finite], atol=5e-3)
    return got


def test_export_decodes_with_the_official_protos_in_the_global_frame(sdc, tmp_path, capsys):
    out = tmp_path / "sub" / "predictions.binproto"
    capsys.readouterr()
    assert _run("export-predictions", "--artifacts", sdc, "--out", out, "--method-name",
                "ev-test", "--author", "A. Author", "--account-name", "me@example.com") == 0
    printed = capsys.readouterr().out
    assert "reproduced evaluate's samples" in printed, printed
    sub = _decode(out)
    assert sub.unique_method_name == "ev-test" and list(sub.authors) == ["A. Author"]
    assert sub.account_name == "me@example.com"
    pairs = _check_export(sdc, out)
    assert all(len(sp.single_predictions.predictions) == 1 for sp in sub.scenario_predictions)
    assert len(pairs) >= 8


def test_tracks_to_predict_every_kept_vehicle(tmp_path_factory, tmp_path, capsys):
    # the PCA whitens 16 components: it needs more than 16 complete training futures
    art = _evaluated(tmp_path_factory.mktemp("export_ttp"), "tracks_to_predict", 64)
    out = tmp_path / "ttp.binproto"
    capsys.readouterr()
    assert _run("export-predictions", "--artifacts", art, "--out", out) == 0
    assert "reproduced evaluate's samples" in capsys.readouterr().out
    pairs = _check_export(art, out)
    sub = _decode(out)
    assert max(len(sp.single_predictions.predictions) for sp in sub.scenario_predictions) > 1
    # each object is one of its scenario's tracks_to_predict
    from womd_curation.tfrecord import read_records
    ttp = {}
    for path in (art.parent / "in" / "validation").glob("*.tfrecord*"):
        for raw in read_records(path):
            s = official_scenario.Scenario()
            s.ParseFromString(raw.data)
            ttp[s.scenario_id] = {s.tracks[r.track_index].id for r in s.tracks_to_predict}
    assert all(obj in ttp[scen] for scen, obj in pairs)


def test_official_metrics_script_agrees_with_evaluate(sdc, tmp_path):
    """tools/official_motion_metrics.py in Waymo's own environment (its pins cannot live in
    ours): set EV_WOD_PYTHON to that environment's python to run this."""
    python = os.environ.get("EV_WOD_PYTHON")
    if not python:
        pytest.skip("EV_WOD_PYTHON not set (a python with waymo-open-dataset-tf-2-12-0 and its "
                    "pins, constraints-wod.txt; .ci/run builds one, see README 'The official "
                    "metrics and the submission format')")
    out, js = tmp_path / "p.binproto", tmp_path / "m.json"
    assert _run("export-predictions", "--artifacts", sdc, "--out", out) == 0
    done = subprocess.run([python, str(REPO / "tools" / "official_motion_metrics.py"),
                           "--submission", str(out), "--scenarios",
                           str(sdc.parent / "in" / "validation"), "--json", str(js)],
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    table = json.loads(js.read_text())
    results = pl.read_parquet(_only(sdc, "evaluate") / "results.parquet").filter(
        (pl.col("method") == "diffusion") & (pl.col("k") == 6))
    for step, t in ((5, "3s"), (9, "5s"), (15, "8s")):
        row = table[f"TYPE_VEHICLE_{step}"]     # the synthetic SDCs are vehicles
        for theirs, ours in (("minADE", f"min_ade_{t}"), ("minFDE", f"min_fde_{t}"),
                             ("MissRate", f"miss_{t}")):
            assert row[theirs] == pytest.approx(
                results[ours].fill_nan(None).mean(), abs=2e-3), (step, theirs)


def test_scores_bc_and_constant_velocity(sdc, tmp_path, capsys):
    uni = tmp_path / "u.binproto"
    assert _run("export-predictions", "--artifacts", sdc, "--out", uni, "--scores",
                "uniform") == 0
    for sp in _decode(uni).scenario_predictions:
        for t in sp.single_predictions.predictions[0].trajectories:
            assert t.confidence == pytest.approx(1 / 6)
    for model in ("bc_mlp", "constant_velocity"):
        path = tmp_path / f"{model}.binproto"
        capsys.readouterr()
        assert _run("export-predictions", "--artifacts", sdc, "--out", path,
                    "--model", model) == 0
        assert "reproduced evaluate's samples" in capsys.readouterr().out
        for sp in _decode(path).scenario_predictions:
            (t,) = sp.single_predictions.predictions[0].trajectories
            assert t.confidence == 1.0 and len(t.trajectory.center_x) == 16
    capsys.readouterr()
    assert _run("export-predictions", "--artifacts", sdc, "--out", tmp_path / "x",
                "--model", "diffusion_endpoint") == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "did not evaluate diffusion_endpoint" in err
    assert _run("export-predictions", "--artifacts", tmp_path / "none", "--out",
                tmp_path / "x") == 1


def test_export_leaves_the_artifacts_unchanged(sdc, tmp_path):
    before = {p: p.stat().st_mtime_ns for p in sdc.rglob("*") if p.is_file()}
    assert _run("export-predictions", "--artifacts", sdc, "--out", tmp_path / "p.binproto") == 0
    after = {p: p.stat().st_mtime_ns for p in sdc.rglob("*") if p.is_file()}
    assert before == after
    assert _run("verify", "--artifacts", sdc) == 0


def test_frame_and_score_helpers():
    pts = np.array([[[1.0, 0.0], [0.0, 2.0]]])                      # (1, 2, 2) ego frame
    g = ego_to_global(pts, np.array([[100.0, -50.0]]), np.array([np.pi / 2]))
    np.testing.assert_allclose(g, [[[100.0, -49.0], [98.0, -50.0]]], atol=1e-12)
    s = np.zeros((1, 4, 80, 2))
    s[0, 3, -1] = 10.0                                              # one outlier endpoint
    np.testing.assert_allclose(endpoint_density_scores(s, 4), [[0.3, 0.3, 0.3, 0.1]])
