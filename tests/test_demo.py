"""`pipelines demo`, the README's main command, on a small embedded default."""

from __future__ import annotations

from pipelines.cli import main


def test_demo_runs_every_stage_and_summarises(tmp_path, capsys):
    assert main(["demo", "--out", str(tmp_path), "--scenarios", "48", "--workers", "1"]) == 0
    out = capsys.readouterr().out
    for stage in ("curate@", "features@", "stats@", "pca@", "latents@"):
        assert stage in out
    assert "records read" in out and "samples written" in out and "of the variance" in out
    assert len(list((tmp_path / "figures").glob("sample_*.png"))) == 6
    # a second run is all cache hits
    assert main(["demo", "--out", str(tmp_path), "--scenarios", "48", "--workers", "1"]) == 0
    assert capsys.readouterr().out.count("cache hit") == 5
