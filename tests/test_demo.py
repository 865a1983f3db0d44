"""`pipelines demo`, the README's main command, on a small embedded default."""

from __future__ import annotations

from pipelines.cli import main


def test_demo_runs_every_stage_and_summarises(tmp_path, capsys):
    assert main(["demo", "--out", str(tmp_path), "--scenarios", "48", "--steps", "30", "--workers", "1"]) == 0
    out = capsys.readouterr().out
    for stage in ("curate@", "features@", "stats@", "pca@", "latents@", "train@", "evaluate@",
                  "simulate@"):
        assert stage in out
    assert "records read" in out and "samples written" in out and "of the variance" in out
    assert len(list((tmp_path / "figures").glob("sample_*.png"))) == 6
    assert "## main" in out and "## sweep" in out and "## ablation" in out
    assert "## guidance" in out and "guidance_tradeoff.png" in out
    assert "constant_velocity" in out and "bc_mlp" in out and "none (goal dropout)" in out
    safety = [x for x in out.splitlines() if x.startswith("safety    ")]
    assert len(safety) == 1 and "ground_truth " in safety[0] and "diffusion " in safety[0]
    assert "within 10 m of the logged path" in safety[0]
    assert "collision/off-road/collision or off-road/uncomfortable share" in safety[0]
    headline = [x for x in out.splitlines() if x.startswith("guidance  ")]
    assert len(headline) == 1 and headline[0].startswith(
        "guidance  no oracle input (collision, off-road, comfort), K = 20: at w = 4 collision "
        "or off-road ")
    assert "## guidance, all costs" in out and "## guidance, no oracle input" in out
    for figure in ("fanout.png", "sampler_sweep.png", "error_by_maneuver.png", "loss_curve.png"):
        assert figure in out
    closed = [x for x in out.splitlines() if x.startswith("simulate  ")]
    assert len(closed) == 1 and " heldout samples closed loop, 19 runs" in closed[0]
    assert "| planner | collision or off-road | progress | log ADE (m) | composite | " \
           "open-loop minADE, K = 20 (m) |" in out
    assert "| log replay |" in out and "| diffusion guided (cost) |" in out
    assert "| diffusion guided (cost) + safety stop |" in out
    assert "rollouts.png" in out and "rollout.gif" in out
    # a second run is all cache hits
    assert main(["demo", "--out", str(tmp_path), "--scenarios", "48", "--steps", "30", "--workers", "1"]) == 0
    assert capsys.readouterr().out.count("cache hit") == 5 + 3 + 1 + 1  # 3 models, evaluate,
    # simulate
