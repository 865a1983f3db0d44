"""`torchrun --nproc-per-node 2 -m pipelines run ...` on CPU (gloo): rank 0 alone runs the
stages that are not train (pipelines.ranks), the other rank waits and reads what rank 0
committed; a stage that fails in rank 0 fails both ranks, each with one line."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest

from pipelines.cli import main
from womd_curation.synthetic import SyntheticConfig, generate_shards

REPO = Path(__file__).resolve().parents[1]
SMALL = ["--set", "train.preset=demo", "--set", "train.steps=4", "--set",
         "train.checkpoint_every=2", "--set", "train.batch_size=16", "--set",
         "evaluate.experiment=main", "--set", "evaluate.num_steps=2", "--set",
         "evaluate.batch_scenes=8", "--set", "evaluate.max_samples=4", "--set",
         "simulate.max_samples=2", "--set", "simulate.agents=[\"log\"]", "--set",
         "simulate.replan_sweep=[]", "--set", "simulate.k=2", "--set", "simulate.num_steps=2",
         "--set", "simulate.animation=false", "--workers", "1", "--no-progress"]
NOT_TRAIN = ("curate", "features", "stats", "pca", "latents", "evaluate", "simulate")


def torchrun(*args: str | Path, timeout: float = 600) -> tuple[int, dict[int, list[str]]]:
    """(exit code, {rank: the lines it printed, stdout then stderr}; -1: torchrun's own).

    Each rank's lines come from its own log files (``--log-dir``, ``--redirects 3``), not
    from torchrun's ``--tee`` stream: there a rank's partial line and another rank's line can
    meet on one line under load, and the second rank's words get the first rank's tag."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO)}
    with tempfile.TemporaryDirectory(prefix="torchrun-logs-") as logs:
        done = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone",
                               "--nproc-per-node", "2", "--log-dir", logs, "--redirects", "3",
                               "-m", "pipelines", *map(str, args)], env=env,
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                              timeout=timeout, cwd=REPO)
        by_rank: dict[int, list[str]] = {-1: done.stdout.splitlines()}
        for rank in (0, 1):
            (folder,) = Path(logs).glob(f"*/attempt_0/{rank}")
            by_rank[rank] = [line for name in ("stdout.log", "stderr.log")
                             for line in (folder / name).read_text().splitlines()]
    return done.returncode, by_rank


def _artifact_lines(lines: list[str]) -> dict[str, list[str]]:
    """stage -> the `STAGE@FP: verdict; counts` lines among `lines`."""
    found: dict[str, list[str]] = {}
    for line in lines:
        m = re.match(r"^(\w+)@[0-9a-f]+: ", line)
        if m:
            found.setdefault(m.group(1), []).append(line)
    return found


@pytest.fixture(scope="module")
def shards(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("ranks")
    generate_shards(root / "in" / "training", SyntheticConfig(num_scenarios=40, num_shards=2,
                                                              seed=31))
    generate_shards(root / "in" / "validation", SyntheticConfig(num_scenarios=12, num_shards=1,
                                                                seed=32))
    return root / "in"


def test_run_all_runs_every_stage_but_train_in_rank_0_alone(shards, tmp_path):
    art = tmp_path / "art"
    rc, out = torchrun("run", "all", "--input", shards, "--artifacts", art, *SMALL)
    assert rc == 0, "\n".join(out[-1] + out[0] + out[1])[-4000:]
    zero, one = _artifact_lines(out[0]), _artifact_lines(out[1])
    for stage in NOT_TRAIN:
        # rank 0 built it; rank 1 waited and read its manifest (before, rank 1 ran the
        # stage too, found it committed by rank 0 and printed a cache hit)
        (built,), (waited,) = zero[stage], one[stage]
        assert "built in" in built and "by rank" not in built
        assert "by rank 0 (rank 1 waited)" in waited
        assert built.split(":")[0] == waited.split(":")[0]            # the same artifact
    # train ran in both ranks (3 models, as `run all` trains them)
    assert len(zero["train"]) == len(one["train"]) == 3
    assert [x.split(":")[0] for x in zero["train"]] == [x.split(":")[0] for x in one["train"]]
    assert not any("by rank" in x for x in zero["train"] + one["train"])
    assert not any("cache hit" in x for x in out[0] + out[1])
    # rank 1 ran no task of a data stage and committed nothing
    ran = [x for x in out[1] if re.search(r"(curate|features|simulate): \d+/\d+ shards|committed ", x)]
    assert not ran, ran
    assert sum("curate: 3/3 shards" in x for x in out[0]) == 1
    for stage in NOT_TRAIN:
        (d,) = [p for p in (art / stage).iterdir() if not p.name.startswith(".")]
        assert json.loads((d / "manifest.json").read_text())["stage"] == stage
    assert len([p for p in (art / "train").iterdir() if not p.name.startswith(".")]) == 3
    assert main(["verify", "--artifacts", str(art)]) == 0

    rc, out = torchrun("run", "all", "--input", shards, "--artifacts", art, *SMALL)
    assert rc == 0, "\n".join(out[-1] + out[0] + out[1])[-4000:]
    zero, one = _artifact_lines(out[0]), _artifact_lines(out[1])
    for stage in NOT_TRAIN:
        (a,), (b,) = zero[stage], one[stage]
        assert "cache hit, skipped" in a and "by rank" not in a
        assert "cache hit, skipped by rank 0" in b


def test_a_stage_failing_in_rank_0_fails_both_ranks_in_one_line(tmp_path):
    rc, out = torchrun("run", "data", "--input", tmp_path / "missing", "--artifacts",
                       tmp_path / "art", *SMALL, timeout=300)
    assert rc != 0
    said = "\n".join(out[-1] + out[0] + out[1])[-4000:]
    # rank 0: the cause; rank 1: that rank 0 failed (before, each failed on its own)
    assert [x for x in out[0] if "error" in x] == [
        f"pipelines: error: {tmp_path / 'missing'}: no such file or folder"], said
    assert [x for x in out[1] if "error" in x] == [
        f"pipelines: error: rank 1: curate failed in rank 0 ({tmp_path / 'missing'}: no such "
        f"file or folder); this rank ran none of it"], said
    assert str(REPO / "pipelines") not in said          # no traceback of ours (torchrun
    # prints its own ChildFailedError)
    curate = tmp_path / "art" / "curate"
    assert not curate.exists() or not [p for p in curate.iterdir() if not p.name.startswith(".")]


def test_the_gate_leaves_the_process_group_when_the_command_ends(tmp_path):
    """`pipelines run` under torchrun leaves the process group before the interpreter exits:
    a gloo group still live at exit aborted rank 0 with SIGABRT in 3 of 16 runs."""
    import torch.distributed as dist

    from models.distributed import Dist
    from pipelines.ranks import RankGate

    dist.init_process_group("gloo", init_method=f"file://{tmp_path / 'store'}", rank=0,
                            world_size=1)
    try:
        with pytest.raises(RuntimeError, match="stage failed"):
            with RankGate(Dist(), None):
                assert dist.is_initialized()
                raise RuntimeError("stage failed")
        assert not dist.is_initialized()
    finally:
        if dist.is_initialized():
            dist.destroy_process_group()
