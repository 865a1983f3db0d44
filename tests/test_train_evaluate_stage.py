"""The train and evaluate stages through the command line: artifacts, cache hits, resume,
metrics in metres against the stored ground truth, and one-line errors."""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import numpy as np
import polars as pl
import pytest
import torch

from features.dataset import load_split
from models.baselines import constant_velocity_from_history
from models.checkpoint import load_checkpoint
from models.metrics import displacement_metrics
from models.train import Trainer
from pipelines.cli import main
from womd_curation.synthetic import SyntheticConfig, generate_shards

TRAIN = ["--set", "train.preset=demo", "--set", "train.steps=12",
         "--set", "train.checkpoint_every=4", "--no-progress"]
MATCH = ["--set", "train.preset=demo", "--set", "train.steps=12"]
"""The [train] values evaluate needs to find the models TRAIN trained."""


def _run(*args: str | Path) -> int:
    return main([str(a) for a in args])


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("train_eval")
    generate_shards(root / "in" / "training", SyntheticConfig(num_scenarios=64, num_shards=2, seed=21))
    generate_shards(root / "in" / "validation", SyntheticConfig(num_scenarios=24, num_shards=1, seed=22))
    assert _run("run", "data", "--input", root / "in", "--artifacts", root / "art",
                "--workers", "1", "--no-progress") == 0
    return root


@pytest.fixture(scope="module")
def trained(data) -> Path:
    art = data / "trained"
    shutil.copytree(data / "art", art)
    for over in (["train.model=diffusion", "train.goal=route"],
                 ["train.model=diffusion", "train.goal=endpoint"],
                 ["train.model=bc_mlp", "train.goal=route"]):
        sets = [x for o in over for x in ("--set", o)]
        assert _run("run", "train", "--artifacts", art, *TRAIN, *sets) == 0
    return art


def _only(art: Path, stage: str) -> list[Path]:
    return sorted(p for p in (art / stage).iterdir() if not p.name.startswith("."))


def _manifest(path: Path) -> dict:
    return json.loads((path / "manifest.json").read_text())


def test_train_artifact_files_counts_and_cache_hit(trained, capsys):
    dirs = _only(trained, "train")
    assert len(dirs) == 3
    for d in dirs:
        m = _manifest(d)
        assert {"best.pt", "last.pt", "metrics.jsonl", "loss_curve.png"} <= set(m["files"])
        assert m["config"]["preset"] == "demo" and m["config"]["train"]["steps"] == 12
        assert set(m["inputs"]) == {"latents", "features", "pca"}
        c = m["counts"]
        assert c["steps"] == 12 and c["train_samples"] > 0 and c["val_samples"] > 0
        lines = [json.loads(x) for x in (d / "metrics.jsonl").read_text().splitlines()]
        assert lines[-1]["step"] == 12 and lines[-1]["val_loss"] == pytest.approx(
            c["final_val_loss"])
        assert all(np.isfinite(x["loss"]) for x in lines)
        payload = load_checkpoint(d / "last.pt")
        assert payload["step"] == 12 and "optimizer" in payload and "rng" in payload
        assert payload["lineage"]["latents"] == m["inputs"]["latents"]
    capsys.readouterr()
    assert _run("run", "train", "--artifacts", trained, *TRAIN) == 0
    assert "cache hit" in capsys.readouterr().out
    assert _run("verify", "train", "--artifacts", trained) == 0


def test_train_excludes_incomplete_futures_and_says_so(trained):
    for d in _only(trained, "train"):
        c = _manifest(d)["counts"]
        latents = _manifest(_only(trained, "latents")[0])["counts"]["training"]
        assert c["train_samples"] == latents["complete"]
        assert c["excluded_incomplete"] == latents["samples"] - latents["complete"]


def test_killed_training_resumes_to_the_same_curve(data, monkeypatch, capsys):
    full, killed = data / "full", data / "killed"
    for art in (full, killed):
        shutil.copytree(data / "art", art)
    assert _run("run", "train", "--artifacts", full, *TRAIN) == 0
    original = Trainer._train_step

    def dying(self, step):
        if step == 6:
            raise KeyboardInterrupt
        return original(self, step)

    monkeypatch.setattr(Trainer, "_train_step", dying)
    assert _run("run", "train", "--artifacts", killed, *TRAIN) == 130
    assert not [p for p in (killed / "train").iterdir() if not p.name.startswith(".")]
    monkeypatch.setattr(Trainer, "_train_step", original)
    assert _run("run", "train", "--artifacts", killed, *TRAIN) == 0
    (a,), (b,) = _only(full, "train"), _only(killed, "train")
    assert a.name == b.name
    assert _manifest(b)["counts"]["resumed_from_step"] == 4
    curve = [(r["step"], r["loss"], r.get("val_loss"))
             for r in map(json.loads, (a / "metrics.jsonl").read_text().splitlines())]
    resumed = [(r["step"], r["loss"], r.get("val_loss"))
               for r in map(json.loads, (b / "metrics.jsonl").read_text().splitlines())]
    assert resumed == curve
    wa, wb = load_checkpoint(a / "best.pt")["model"], load_checkpoint(b / "best.pt")["model"]
    assert all(torch.equal(wa[k], wb[k]) for k in wa)


def test_evaluate_scores_in_metres_against_the_stored_future(trained, capsys):
    assert _run("run", "evaluate", "--artifacts", trained, *MATCH,
                "--set", "evaluate.sweep_steps=[2, 5]", "--set", "evaluate.num_steps=5",
                "--no-progress") == 0
    (d,) = _only(trained, "evaluate")
    m = _manifest(d)
    assert {"results.parquet", "summary.json", "tables.md", "fanout.png",
            "sampler_sweep.png", "error_by_maneuver.png", "guidance_tradeoff.png",
            "fanout_guidance.png"} <= set(m["files"])
    results = pl.read_parquet(d / "results.parquet")
    n = m["counts"]["samples"]
    assert results.height == n * m["counts"]["runs"] * 2  # K = 20 and K = 6
    assert set(results["k"].unique()) == {6, 20}
    feats = _only(trained, "features")[0] / "samples.zarr" / "validation"
    arrays = load_split(feats, ["ego_history", "future", "future_valid"])
    cv = results.filter((pl.col("method") == "constant_velocity") & (pl.col("k") == 20))
    expected = displacement_metrics(constant_velocity_from_history(arrays["ego_history"])[:, None],
                                    arrays["future"], arrays["future_valid"])
    np.testing.assert_allclose(cv["min_ade"].to_numpy(), expected["min_ade"], rtol=1e-9)
    np.testing.assert_allclose(cv["min_fde"].to_numpy(), expected["min_fde"], rtol=1e-9)
    # The ground truth as a plan: no displacement error; every run has the safety columns.
    gt = results.filter((pl.col("method") == "ground_truth") & (pl.col("k") == 20))
    assert gt.height == n and (gt["min_ade"].fill_nan(0.0) == 0).all()
    for col in ("collision_rate", "offroad_rate", "uncomfortable_rate", "collision_best",
                "offroad_best", "agent_near_path"):
        assert results[col].is_not_nan().all() and results[col].is_between(0, 1).all(), col
    assert (results["agent_near_path"] == gt["agent_near_path"][0]).any()
    tables = (d / "tables.md").read_text()
    assert "## safety" in tables and "within 10 m of the logged ego path" in tables
    diffusion = results.filter(pl.col("method") == "diffusion")
    assert set(diffusion["goal"].unique()) == {"route", "endpoint", "none (goal dropout)",
                                               "none (zeroed embedding)"}
    assert sorted(diffusion["num_steps"].unique()) == [2, 5]
    k20 = diffusion.filter(pl.col("k") == 20).group_by("goal", "num_steps").agg(
        pl.col("min_ade").mean())
    k6 = diffusion.filter(pl.col("k") == 6).group_by("goal", "num_steps").agg(
        pl.col("min_ade").mean())
    both = k20.join(k6, on=["goal", "num_steps"], suffix="_6")
    assert (both["min_ade"] <= both["min_ade_6"] + 1e-12).all()  # more samples, lower min
    summary = json.loads((d / "summary.json").read_text())
    assert set(summary["experiments"]) == {"main", "sweep", "ablation", "guidance"}
    capsys.readouterr()
    assert _run("show", "evaluate", "--artifacts", trained) == 0
    lineage = [line.strip() for line in capsys.readouterr().out.splitlines() if "<-" in line]
    for t in _only(trained, "train"):
        assert f"<- train@{t.name}" in lineage       # every model evaluated is in its lineage
    assert _run("run", "evaluate", "--artifacts", trained, *MATCH,
                "--set", "evaluate.sweep_steps=[2, 5]", "--set", "evaluate.num_steps=5") == 0
    assert "cache hit" in capsys.readouterr().out


def test_evaluate_on_an_old_store_says_the_safety_columns_need_a_rebuild(trained, tmp_path,
                                                                        capsys):
    art = tmp_path / "art"
    shutil.copytree(trained, art)
    for split in (_only(art, "features")[0] / "samples.zarr").iterdir():
        for arr in (split.iterdir() if split.is_dir() else ()):  # a schema-1 store: no
            if arr.name.startswith("eval_"):                      # evaluation-only arrays
                shutil.rmtree(arr)
    # It still trains (training reads the model inputs only) ...
    assert _run("run", "train", "--artifacts", art, *TRAIN, "--set", "train.seed=1") == 0
    capsys.readouterr()
    assert _run("run", "evaluate", "--artifacts", art, *MATCH,
                "--set", "evaluate.experiment=main", "--set", "evaluate.num_steps=2",
                "--set", "evaluate.max_samples=4", "--no-progress") == 0
    # ... and evaluate says, in one line, what the safety columns need.
    said = [x for x in capsys.readouterr().err.splitlines() if "safety columns" in x]
    assert len(said) == 1 and "rebuilt features artifact" in said[0]
    (d,) = [p for p in _only(art, "evaluate") if _manifest(p)["config"]["max_samples"] == 4]
    results = pl.read_parquet(d / "results.parquet")
    assert results["collision_rate"].is_nan().all() and results["min_ade"].is_finite().all()
    assert "No safety columns" in (d / "tables.md").read_text()


def test_evaluate_guidance_experiment(trained, tmp_path):
    """experiment=guidance: the route model unguided (the main table's run, the same
    numbers) and at each weight with every cost and with the no-oracle costs (no route
    cost: other plans); a table per mix, the headline from the no-oracle mix; the figures;
    a chosen weight that is not a scored one is a config error."""
    art = tmp_path / "art"
    shutil.copytree(trained, art, ignore=shutil.ignore_patterns("evaluate"))
    common = ["--artifacts", art, *MATCH, "--set", "evaluate.num_steps=5",
              "--set", "evaluate.k=4", "--set", "evaluate.k_womd=2", "--no-progress"]
    assert _run("run", "evaluate", *common, "--set", "evaluate.experiment=guidance",
                "--set", "evaluate.guidance_weights=[0, 2]", "--set",
                "evaluate.guidance_chosen=2", "--set", "evaluate.guidance_active_fraction=0.4"
                ) == 0
    assert _run("run", "evaluate", *common, "--set", "evaluate.experiment=main") == 0
    guided_dir, main_dir = sorted(_only(art, "evaluate"), key=lambda p: _manifest(p)["created"])
    m = _manifest(guided_dir)
    assert {"guidance_tradeoff.png", "fanout_guidance.png"} <= set(m["files"])
    assert m["counts"]["runs"] == 3
    tables = (guided_dir / "tables.md").read_text()
    assert "## guidance, all costs (the route cost reads the oracle goal)" in tables
    assert "## guidance, no oracle input (collision, off-road, comfort)" in tables
    assert "guidance  no oracle input (collision, off-road, comfort), K = 4: at w = 2 " \
        "collision or off-road" in tables
    results = pl.read_parquet(guided_dir / "results.parquet").filter(pl.col("k") == 4)
    assert results.group_by("guidance", "guidance_costs").len().sort("guidance", "guidance_costs"
                                                                    ).rows() == [
        (0.0, "none", results.height // 3), (2.0, "all", results.height // 3),
        (2.0, "no_oracle", results.height // 3)]
    unguided = results.filter(pl.col("guidance") == 0.0)
    main_route = pl.read_parquet(main_dir / "results.parquet").filter(
        (pl.col("k") == 4) & (pl.col("method") == "diffusion"))
    np.testing.assert_array_equal(unguided["min_ade"].to_numpy(),
                                  main_route["min_ade"].to_numpy())
    ade = {c: results.filter((pl.col("guidance") == 2.0) & (pl.col("guidance_costs") == c))[
        "min_ade"].to_numpy() for c in ("all", "no_oracle")}
    assert not np.array_equal(ade["all"], unguided["min_ade"].to_numpy())
    assert not np.array_equal(ade["all"], ade["no_oracle"])
    c, o, either = (results[n].to_numpy() for n in ("collision_rate", "offroad_rate",
                                                     "collision_or_offroad_rate"))
    assert (either >= np.maximum(c, o)).all() and (either <= c + o + 1e-12).all()
    assert _run("run", "evaluate", *common, "--set", "evaluate.experiment=guidance",
                "--set", "evaluate.guidance_chosen=3") == 2
    assert _run("run", "evaluate", *common, "--set", "evaluate.guidance_mixes=[]") == 2


def test_evaluate_guidance_on_a_selection(trained, tmp_path, monkeypatch):
    """evaluate.selection with the guidance experiment: the fan-out panels are the selected
    samples at their positions in the scored arrays (the titles name them), not the split's
    samples of those sample indices."""
    from pipelines import selection
    from pipelines.artifacts import ArtifactStore
    from pipelines.evaluation import figures

    art = tmp_path / "art"
    shutil.copytree(trained, art, ignore=shutil.ignore_patterns("evaluate"))
    store = ArtifactStore(art)
    sel, _ = selection.select_where(store, store.latest("features"),
                                    "split = 'validation' AND sample_index % 2 = 1")
    drawn: list[list[str]] = []
    plot = figures.plot_fanout

    def recording(scenes, panels, samples, titles, out, agents=False):
        drawn.append(list(titles))
        return plot(scenes, panels, samples, titles, out, agents)

    monkeypatch.setattr(figures, "plot_fanout", recording)
    assert _run("run", "evaluate", "--artifacts", art, *MATCH, "--set",
                "evaluate.experiment=guidance", "--set", f"evaluate.selection={sel.ref}",
                "--set", "evaluate.guidance_weights=[0, 2]", "--set",
                "evaluate.guidance_chosen=2", "--set", "evaluate.num_steps=2", "--set",
                "evaluate.k=2", "--set", "evaluate.k_womd=1", "--no-progress") == 0
    (d,) = _only(art, "evaluate")
    assert "fanout_guidance.png" in _manifest(d)["files"]
    results = pl.read_parquet(d / "results.parquet")
    assert (results["sample_index"] % 2 == 1).all()
    scored = results.filter((pl.col("k") == 2) & (pl.col("guidance") == 0)).sort("sample_index")
    titles = [f"{r['sample_id']} ({r['maneuver']})" for r in scored.iter_rows(named=True)]
    (shown,) = drawn
    assert len(shown) == 3 and set(shown) <= set(titles)


def _train_route(art: Path, *sets: str) -> str:
    before = {p.name for p in _only(art, "train")}
    assert _run("run", "train", "--artifacts", art, *TRAIN, *[x for s in sets
                                                             for x in ("--set", s)]) == 0
    (new,) = {p.name for p in _only(art, "train")} - before
    return new


def test_evaluate_scores_the_model_of_the_train_configuration(trained, tmp_path, capsys):
    """Two route models with different [train] configs: evaluate scores the one whose config
    is the [train] section's, whichever trained last; none matching, or two differing only
    where the model is not defined (the device), is a one-line error naming the candidates
    and what differs; evaluate.models or --from train@FP names a model."""
    art = tmp_path / "art"
    shutil.copytree(trained, art, ignore=shutil.ignore_patterns("evaluate"))
    twelve = next(p.name for p in _only(art, "train")
                  if _manifest(p)["config"]["model"]["goal"] == "route"
                  and _manifest(p)["config"]["model"]["model"] == "diffusion")
    six = _train_route(art, "train.steps=6")           # the newest route model
    quick = ["--artifacts", art, "--set", "train.preset=demo", "--set",
             "evaluate.experiment=sweep", "--set", "evaluate.sweep_steps=[2]", "--set",
             "evaluate.k=2", "--set", "evaluate.k_womd=1", "--set", "evaluate.max_samples=4",
             "--no-progress"]

    def scored(*extra: str) -> str:
        """The route model of the evaluate artifact built (or found) with `extra`."""
        capsys.readouterr()
        assert _run("run", "evaluate", *quick, *extra) == 0
        (fp,) = re.findall(r"^evaluate@([0-9a-f]+):", capsys.readouterr().out, re.M)
        return _manifest(art / "evaluate" / fp)["inputs"]["train.diffusion_route"]

    assert scored("--set", "train.steps=12") == twelve
    assert scored("--set", "train.steps=6") == six
    assert scored("--set", "train.steps=12", "--set", f"evaluate.models=train@{six[:10]}") \
        == six
    assert scored("--set", "train.steps=12", "--from", f"train@{six}") == six
    capsys.readouterr()
    assert _run("run", "evaluate", *quick, "--set", "train.steps=7") == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no diffusion_route model on latents@" in err[0]
    assert f"train@{twelve} (train.steps 12 (want 7)" in err[0]
    assert f"train@{six} (train.steps 6 (want 7)" in err[0]
    cpu = _train_route(art, "train.device=cpu")        # the steps-12 model again, on the CPU
    capsys.readouterr()
    assert _run("run", "evaluate", *quick, "--set", "train.steps=12") == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "2 diffusion_route models on latents@" in err[0]
    assert f"train@{cpu} (device cpu (want auto))" in err[0] and f"train@{twelve}" in err[0]
    assert "evaluate.models" in err[0]
    assert scored("--set", "train.steps=12", "--set", f"evaluate.models={cpu}") == cpu
    assert _run("run", "evaluate", *quick, "--set",
                f"evaluate.models=train@{cpu}, train@ffffff") == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].count("evaluate.models: no committed artifact matches") == 1


def test_evaluate_refuses_a_missing_model_and_the_testing_split(data, trained, capsys):
    assert _run("run", "evaluate", "--artifacts", data / "art", *MATCH,
                "--set", "evaluate.experiment=main") == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "no trained" in err and "pipelines run train" in err
    assert _run("run", "evaluate", "--artifacts", trained, *MATCH,
                "--set", "evaluate.split=testing") == 1
    assert "testing" in capsys.readouterr().err
    assert _run("run", "evaluate", "--artifacts", trained, "--set", "evaluate.k_womd=30") == 2


def test_train_one_line_errors(data, tmp_path, capsys):
    only_features = tmp_path / "features_only"
    shutil.copytree(data / "art", only_features)
    for stage in ("stats", "pca", "latents"):
        shutil.rmtree(only_features / stage)
    assert _run("run", "train", "--artifacts", only_features, *TRAIN) == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "latents" in err
    fp = _only(data / "art", "features")[0].name
    assert _run("run", "train", "--artifacts", only_features, "--from", f"features@{fp}",
                *TRAIN) == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "has no latents artifact" in err
    assert _run("run", "train", "--artifacts", data / "art", "--set", "train.goal=left") == 2
    assert _run("run", "train", "--artifacts", data / "art", "--set", "train.model=gpt") == 2


def test_evaluate_with_ddpm_runs_all_timesteps(trained, tmp_path):
    art = tmp_path / "art"
    shutil.copytree(trained, art)
    assert _run("run", "evaluate", "--artifacts", art, *MATCH,
                "--set", "evaluate.experiment=main", "--set", "evaluate.sampler=ddpm",
                "--set", "evaluate.max_samples=4", "--no-progress") == 0
    (d,) = [p for p in _only(art, "evaluate")
            if _manifest(p)["config"]["sampler"] == "ddpm"]
    diffusion = pl.read_parquet(d / "results.parquet").filter(pl.col("method") == "diffusion")
    assert diffusion.height == 4 * 2 and set(diffusion["num_steps"]) == {500}
    assert set(diffusion["sampler"]) == {"ddpm"} and diffusion["min_ade"].is_finite().all()


def test_two_torchrun_ranks_build_the_same_artifact(data):
    """`torchrun --nproc-per-node 2 -m pipelines run train`: rank 0 alone writes one artifact,
    of the 1-process run's fingerprint, with world_size 2 in its manifest and the same loss
    curve (within 1e-5, tests/test_train_distributed.py); a rerun is a cache hit in both
    ranks."""
    import os
    import subprocess
    import sys

    one, two = data / "one_rank", data / "two_ranks"
    for art in (one, two):
        shutil.copytree(data / "art", art)
    small = [*TRAIN, "--set", "train.batch_size=16"]
    assert _run("run", "train", "--artifacts", one, *small) == 0
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node",
           "2", "-m", "pipelines", "run", "train", "--artifacts", str(two), *small]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    for attempt in ("build", "cache hit"):
        done = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
        assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
    assert done.stdout.count("cache hit, skipped") == 2                # both ranks
    (a,), (b,) = _only(one, "train"), _only(two, "train")
    assert a.name == b.name
    assert _manifest(a)["counts"]["world_size"] == 1
    assert _manifest(b)["counts"]["world_size"] == 2
    assert _manifest(b)["counts"]["backend"] == "gloo"
    curves = [[json.loads(line)["loss"] for line in (p / "metrics.jsonl").read_text().splitlines()]
              for p in (a, b)]
    np.testing.assert_allclose(curves[0], curves[1], rtol=1e-5)
    assert sorted(p.name for p in b.iterdir()) == sorted(p.name for p in a.iterdir())
