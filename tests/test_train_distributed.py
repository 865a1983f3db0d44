"""Training on 2 gloo ranks (torchrun on CPU) against one process: the same loss curve within
a stated tolerance, a rank killed with SIGKILL fails the whole job cleanly, the job resumes
exactly with the same world size and within the tolerance with another. Rank 1 trains with a
checkpoint folder of its own (tests/_ddp.py), which must stay absent: only rank 0 writes.

TOLERANCE: the two runs draw the same batches and random numbers (models.draws) and differ
only in how float32 sums are grouped (each rank's half batch, DDP's gradient average): the
measured relative difference over 20 steps is below 2e-7; the tests allow 1e-5.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import psutil
import pytest
import torch

import _ddp
from models.checkpoint import load_checkpoint
from models.train import BEST, LATEST

TOLERANCE = 1e-5
HERE = Path(__file__).resolve().parent
pytestmark = pytest.mark.usefixtures("one_torch_thread")


def torchrun(root: Path, ckpt: Path, *extra: str) -> subprocess.Popen:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(HERE.parent)}
    return subprocess.Popen([sys.executable, "-m", "torch.distributed.run", "--standalone",
                             "--nproc-per-node", "2", str(HERE / "_ddp.py"), str(root),
                             str(ckpt), *extra], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)


def finish(proc: subprocess.Popen, timeout: float = 120) -> tuple[int, str]:
    out, _ = proc.communicate(timeout=timeout)
    return proc.returncode, out


@pytest.fixture(scope="module")
def store(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("ddp")
    _ddp.make_store(root)
    return root


@pytest.fixture(scope="module")
def two_ranks(store) -> tuple[Path, list[dict]]:
    """An uninterrupted 2-rank run: (checkpoint dir, metric history)."""
    ckpt = store / "two"
    rc, out = finish(torchrun(store, ckpt))
    assert rc == 0, out[-3000:]
    return ckpt, json.loads((ckpt / "history.json").read_text())


def close(a: list[dict], b: list[dict]) -> None:
    assert [r["step"] for r in a] == [r["step"] for r in b] == list(range(1, 21))
    assert [r["lr"] for r in a] == [r["lr"] for r in b]
    for key in ("loss", "val_loss"):
        x = np.array([r[key] for r in a if key in r])
        y = np.array([r[key] for r in b if key in r])
        assert len(x) == len(y) > 0
        np.testing.assert_allclose(x, y, rtol=TOLERANCE, err_msg=key)


def test_two_ranks_follow_the_one_process_curve(store, two_ranks, tmp_path):
    ckpt, two = two_ranks
    one = _ddp.trainer(store, tmp_path / "one").run()
    close(one.history, two)
    assert two[0]["loss"] != two[1]["loss"]                  # it trains (not a constant)
    # without the prefetch thread: bit for bit the same one-process run
    again = _ddp.trainer(store, tmp_path / "nothread", prefetch=0).run()
    assert _ddp.curve(again.history) == _ddp.curve(one.history)
    # the EMA weights kept by rank 0 agree too, and rank 0 alone wrote the files
    a, b = load_checkpoint(tmp_path / "one" / BEST), load_checkpoint(ckpt / BEST)
    assert a["step"] == b["step"]
    for k in a["model"]:   # atol: the attention's key bias has a zero gradient up to
        # rounding, which AdamW's normalisation turns into steps of up to lr (3e-3) x 0.1 (EMA)
        torch.testing.assert_close(a["model"][k], b["model"][k], rtol=1e-3, atol=1e-4)
    assert load_checkpoint(ckpt / LATEST)["world_size"] == 2
    assert sorted(p.name for p in ckpt.iterdir()) == [BEST, "history.json", LATEST]
    assert not _ddp.rank_dir(ckpt, 1).exists()     # rank 1 (own folder) wrote nothing


def _wait_for(pattern: str, directory: Path, proc: subprocess.Popen, timeout: float) -> Path:
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        found = sorted(directory.glob(pattern)) if directory.exists() else []
        if found:
            return found[0]
        if proc.poll() is not None:
            raise AssertionError(f"the job ended early: {proc.communicate()[0][-3000:]}")
        time.sleep(0.2)
    raise AssertionError(f"no {pattern} in {directory} after {timeout} s")


def test_killed_rank_fails_cleanly_then_resumes_exactly(store, two_ranks, tmp_path):
    full_dir, full = two_ranks
    ckpt = tmp_path / "killed"
    proc = torchrun(store, ckpt, "--pause-at", "12")
    marker = _wait_for("paused.*", ckpt, proc, timeout=120)
    workers = psutil.Process(proc.pid).children(recursive=True)
    assert len(workers) >= 2
    t0 = time.monotonic()
    os.kill(int(marker.name.split(".")[1]), signal.SIGKILL)          # rank 1, mid-step 12
    rc, out = finish(proc, timeout=90)
    assert rc != 0, out[-3000:]
    assert time.monotonic() - t0 < 60                                # no rank hangs
    assert not [w for w in workers if w.is_running() and w.status() != psutil.STATUS_ZOMBIE]
    assert load_checkpoint(ckpt / LATEST)["step"] == 10
    assert not (ckpt / "history.json").exists()
    assert not _ddp.rank_dir(ckpt, 1).exists()
    marker.unlink()
    other = tmp_path / "other_world"
    shutil.copytree(ckpt, other)

    rc, out = finish(torchrun(store, ckpt))                          # same world size
    assert rc == 0, out[-3000:]
    resumed2 = json.loads((ckpt / "history.json").read_text())
    assert [(*c, r["lr"]) for c, r in zip(_ddp.curve(resumed2), resumed2)] == \
        [(*c, r["lr"]) for c, r in zip(_ddp.curve(full), full)]        # exactly
    a, b = load_checkpoint(full_dir / LATEST), load_checkpoint(ckpt / LATEST)
    for key in ("model", "train_model", "ema"):
        assert all(torch.equal(a[key][k], b[key][k]) for k in a[key]), key
    assert not _ddp.rank_dir(ckpt, 1).exists()     # nor when resuming

    resumed = _ddp.trainer(store, other).run()                       # 1 process, from 2
    assert resumed.resumed_from == 10
    close(resumed.history, full)
    assert load_checkpoint(other / LATEST)["world_size"] == 1
