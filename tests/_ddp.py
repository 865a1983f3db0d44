"""A tiny training job for the torch.distributed tests: the same store, model and config in one
process (``train(...)``) or in each rank under torchrun (``python -m torch.distributed.run
--standalone --nproc-per-node 2 tests/_ddp.py STORE CKPT [--pause-at STEP]``).

Rank 0 trains into CKPT and writes CKPT/history.json at the end. A rank r > 0 is given its own
checkpoint folder, CKPT.rank<r> (the trainer never reads it: rank 0 broadcasts the checkpoint
it resumes from), so that a file written by that rank shows there. With --pause-at, rank 1
writes CKPT/paused.<pid> when it reaches that step and sleeps there (for the test to kill it).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
import zarr

from latent.codec import TrajectoryCodec
from latent.fit import fit_codec_arrays
from latent.synthetic import smooth_trajectories, truncated_valid
from latent.torch_codec import TorchTrajectoryCodec
from models import distributed
from models.config import ModelConfig, TrainConfig
from models.data import load_split_data
from models.inputs import input_statistics
from models.networks import InputShapes, build_model
from models.train import Trainer

A, P, K, N, CHUNK = 4, 6, 4, 48, 8
SHAPES = InputShapes(map_points=K)
MODEL = ModelConfig(d_model=32, num_layers=1, num_heads=4, ff_dim=64, time_dim=16,
                    denoiser_hidden=64, bc_hidden=64, goal_dropout=0.5, prediction="v")
TRAIN = TrainConfig(steps=20, batch_size=12, lr=3e-3, restart_period=8, eta_min=1e-5,
                    checkpoint_every=5, val_every=5, val_samples=0, log_every=1, seed=3,
                    ema_decay=0.9, noise_draws=2, precision="fp32")
LINEAGE = {"features": "f", "latents": "l", "pca": "p"}


def make_store(root: Path) -> None:
    """A 48-sample split (chunks of 8), its latents and codec under `root`."""
    r = np.random.default_rng(7)
    agents_valid = r.random((N, A)) < 0.6
    agents_valid[:, -1] = False
    agents_valid[::5, -1] = True                    # a few batches use the last agent slot
    map_valid = r.random((N, P)) < 0.6
    map_valid[:, 0] = True
    map_valid[1::7, -1] = True
    arrays = {
        "ego_history": r.normal(size=(N, 11, 6)).astype(np.float32),
        "ego_history_valid": np.ones((N, 11), bool),
        "agents": r.normal(size=(N, A, 11)).astype(np.float32),
        "agents_valid": agents_valid,
        "map": r.normal(size=(N, P, K, 17)).astype(np.float32),
        "map_valid": map_valid,
        "goal_route": (r.normal(size=(N, 5, 2)) * 10).astype(np.float32),
        "goal_route_valid": np.ones((N, 5), bool),
        "goal_endpoint": (r.normal(size=(N, 2)) * 20).astype(np.float32),
        "goal_endpoint_valid": np.ones(N, bool),
        "future": smooth_trajectories(N, seed=8).astype(np.float32),
        "future_valid": truncated_valid(N, seed=9, share=0.2),
    }
    group = zarr.open_group(root / "split", mode="w")
    for name, a in arrays.items():
        group.create_array(name, data=a, chunks=(CHUNK,) + a.shape[1:])
    codec = fit_codec_arrays(smooth_trajectories(1000, seed=1, noise_m=0.02))
    codec.save(root / "codec")
    np.save(root / "z.npy", codec.encode(arrays["future"].astype(np.float64)).astype(np.float32))


def trainer(root: Path, ckpt: Path, place: distributed.Dist = distributed.Dist(),
            model: ModelConfig = MODEL, cls: type = Trainer, **kw) -> Trainer:
    group = zarr.open_group(root / "split", mode="r")
    z = np.load(root / "z.npy")
    train = load_split_data(group, z, np.arange(N) < 40)
    val = load_split_data(group, z, np.arange(N) >= 40)
    torch.manual_seed(TRAIN.seed)
    stats = input_statistics(train.small | {"map": train.map_in_memory[0],
                                            "map_valid": train.map_in_memory[1]}, model.goal)
    net = build_model(model, SHAPES, stats, (-150.0, 190.0))
    codec = TorchTrajectoryCodec.from_codec(TrajectoryCodec.load(root / "codec"),
                                            dtype=torch.float64)
    return cls(net, model, TRAIN, train, val, ckpt, codec, SHAPES, LINEAGE, "demo",
               place=place, **kw)


def rank_dir(ckpt: Path, rank: int) -> Path:
    """The checkpoint folder rank `rank` is given (CKPT for rank 0)."""
    return ckpt if rank == 0 else ckpt.with_name(f"{ckpt.name}.rank{rank}")


def curve(history: list[dict]) -> list[tuple]:
    return [(r["step"], r["loss"], r.get("val_loss")) for r in history]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("root", type=Path)
    ap.add_argument("ckpt", type=Path)
    ap.add_argument("--pause-at", type=int, default=-1)
    ap.add_argument("--model", default="diffusion")
    args = ap.parse_args()
    torch.set_num_threads(1)
    place, _ = distributed.init(distributed.from_env(), torch.device("cpu"), 60.0)

    class Pausing(Trainer):
        def _train_step(self, step: int):
            if step == args.pause_at and place.rank == 1:
                (args.ckpt / f"paused.{os.getpid()}").write_text("")
                time.sleep(600)
            return super()._train_step(step)

    t = trainer(args.root, rank_dir(args.ckpt, place.rank), place,
                replace(MODEL, model=args.model), Pausing)
    result = t.run()
    if place.is_main:
        (args.ckpt / "history.json").write_text(json.dumps(result.history))
    distributed.shutdown()
    sys.exit(0)


if __name__ == "__main__":
    main()
