"""`pipelines run simulate` through the command line: the artifact, the expert as the
simulator's check, cache hit, resume after a failed shard, and one-line errors."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import polars as pl
import pytest

from pipelines.cli import main
from pipelines.stages import simulate as simulate_stage
from womd_curation.synthetic import SyntheticConfig, generate_shards

TRAIN = ["--set", "train.preset=demo", "--set", "train.steps=6", "--no-progress"]
SIM = [*TRAIN, "--set", "simulate.max_samples=6", "--set", "simulate.k=4",
       "--set", "simulate.num_steps=2", "--set", "simulate.replan_sweep=[20]",
       "--set", "simulate.batch_scenes=4", "--set", "simulate.figure_scenes=1",
       "--set", "simulate.animation=false", "--workers", "1"]


def _run(*args: str | Path) -> int:
    return main([str(a) for a in args])


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("simulate")
    generate_shards(root / "in" / "training", SyntheticConfig(num_scenarios=48, num_shards=2,
                                                              seed=41))
    generate_shards(root / "in" / "validation", SyntheticConfig(num_scenarios=12, num_shards=2,
                                                                seed=42))
    art = root / "art"
    assert _run("run", "data", "--input", root / "in", "--artifacts", art, "--workers", "1",
                "--no-progress") == 0
    for model in ("diffusion", "bc_mlp"):
        assert _run("run", "train", "--artifacts", art, *TRAIN, "--set",
                    f"train.model={model}", "--set", "train.goal=route") == 0
    return art


def _only(art: Path, stage: str) -> list[Path]:
    return sorted(p for p in (art / stage).iterdir() if not p.name.startswith("."))


def test_simulate_writes_rollouts_metrics_and_tables(trained, capsys):
    assert _run("run", "simulate", "--artifacts", trained, *SIM) == 0
    (d,) = _only(trained, "simulate")
    m = json.loads((d / "manifest.json").read_text())
    assert {"metrics.parquet", "rollouts.parquet", "tables.md", "summary.json"} <= set(m["files"])
    metrics = pl.read_parquet(d / "metrics.parquet")
    runs = metrics["run"].unique().to_list()
    # 2 agent modes x (expert, CV, BC, diffusion x 2 rules, guided) + BC, diffusion and
    # guided with the safety stop (non-reactive) + the R = 20 sweep x 2
    assert len(runs) == 17 and metrics.height == 17 * 6
    stopped = metrics.filter(pl.col("safety_stop"))
    assert sorted(stopped["planner"].unique()) == ["bc_mlp", "diffusion", "diffusion_guided"]
    assert (stopped["agents"] == "log").all() and stopped["run"].str.ends_with("|stop").all()
    assert m["counts"]["samples"] == 6
    # a sample whose logged ego is invalid at some step: the expert has no plan there, and
    # its rollouts (one per agents mode) carry the reason instead of metrics
    failed = metrics.filter(pl.col("status") != "ok")
    assert m["counts"]["failed"] == failed.height == 2
    assert (failed["planner"] == "log_replay").all()
    assert failed["status"].str.starts_with("the logged ego is invalid at").all()
    assert failed["progress"].is_null().all()
    rollouts = pl.read_parquet(d / "rollouts.parquet")
    assert rollouts.height == 80 * metrics.height    # the expert's too (flagged)
    assert rollouts["step"].min() == 11 and rollouts["step"].max() == 90
    # the simulator's own check: the expert (the log through the tracker) follows the log
    expert = metrics.filter((pl.col("planner") == "log_replay") & (pl.col("status") == "ok"))
    assert expert.height == 2 * 5
    assert expert["progress"].min() > 0.97
    assert expert["ade"].max() < 0.6
    assert not expert["collision"].any()
    # constant velocity cannot follow a turn: its log divergence is larger than the expert's
    cv = metrics.filter(pl.col("planner") == "constant_velocity")
    assert cv["ade"].mean() > 3 * expert["ade"].mean()
    # the per-step flags agree with the per-rollout ones
    offroad_steps = (rollouts.group_by("sample_id", "run").agg(pl.col("step_offroad").any())
                     .join(metrics.select("sample_id", "run", "offroad"), on=["sample_id", "run"]))
    assert (offroad_steps["step_offroad"] == offroad_steps["offroad"]).all()
    tables = (d / "tables.md").read_text()
    assert "non-reactive agents (log replay)" in tables and "reactive agents (IDM)" in tables
    assert "### Replan period, non-reactive agents (log replay)" in tables
    assert "| diffusion guided (cost) + safety stop |" in tables
    assert tables.startswith("Split validation; diffusion K = ") and (
        "goal points past the log: constant_velocity; safety stop: 3 s, 2 m, 45 deg" in tables)
    summary = json.loads((d / "summary.json").read_text())
    assert set(summary["seconds"]) >= {"features", "planning", "dynamics"}
    capsys.readouterr()
    assert _run("run", "simulate", "--artifacts", trained, *SIM) == 0
    assert "cache hit" in capsys.readouterr().out


def test_simulate_resumes_from_the_shards_already_done(trained, tmp_path, monkeypatch):
    art = tmp_path / "art"
    shutil.copytree(trained, art, ignore=shutil.ignore_patterns("simulate"))
    real = simulate_stage.simulate_shard
    calls: list[str] = []

    def failing(task, **kw):
        calls.append(task.shard)
        if len(calls) == 2:
            raise RuntimeError("killed")
        return real(task, **kw)

    monkeypatch.setattr(simulate_stage, "simulate_shard", failing)
    args = [*SIM, "--set", "simulate.agents=[\"log\"]", "--set", "simulate.max_samples=0"]
    assert _run("run", "simulate", "--artifacts", art, *args) != 0      # said in one line
    assert len(calls) == 2
    calls.clear()
    assert _run("run", "simulate", "--artifacts", art, *args) == 0
    assert len(calls) == 1                     # only the shard that had not finished
    (d,) = _only(art, "simulate")
    metrics = pl.read_parquet(d / "metrics.parquet")
    assert metrics["sample_id"].n_unique() == 12


@pytest.mark.parametrize("override, said", [
    ("simulate.split=testing", "testing split has no future"),
    ("simulate.planners=[\"teleport\"]", "simulate.planners"),
    ("simulate.safety_stop=[\"log_replay\"]", "simulate.safety_stop"),
    ("simulate.goals_past_log=hold", "simulate.goals_past_log"),
    ("simulate.guidance_costs=route", "simulate.guidance_costs"),
    ("simulate.models=evaluate@abc", "simulate.models"),
])
def test_bad_settings_are_one_line_errors(trained, capsys, override, said):
    assert _run("run", "simulate", "--artifacts", trained, *SIM, "--set", override) != 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and said in err[0]
