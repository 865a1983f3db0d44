"""torch.distributed for the trainer: the process group from torchrun's environment, and the few
collectives the train stage needs.

Launch with torchrun (``torchrun --nproc-per-node N -m pipelines run train ...``): it sets
RANK, WORLD_SIZE, LOCAL_RANK, LOCAL_WORLD_SIZE, MASTER_ADDR and MASTER_PORT in every worker,
restarts nothing (``--max-restarts`` defaults to 0) and, when one worker dies, stops the
others and exits non-zero. Without those variables (or with WORLD_SIZE=1) training is one
plain process and no process group is made.

Backend: "nccl" on CUDA, "gloo" on CPU. Every collective has `timeout_s` (the train stage's
``train.dist_timeout_s``): a rank that waits longer for its peers (a peer that hangs, or one
whose launcher did not stop it) raises instead of waiting for ever.
"""

from __future__ import annotations

import datetime
import os
from dataclasses import dataclass
from typing import Any

import torch
import torch.distributed as dist


@dataclass(frozen=True)
class Dist:
    """This process's place: rank of world_size (local_rank of local_world_size on its node)."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    local_world_size: int = 1
    backend: str | None = None

    @property
    def enabled(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def from_env() -> Dist:
    """The launcher's variables (torchrun's), or one process."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return Dist()
    return Dist(int(os.environ["RANK"]), world, int(os.environ.get("LOCAL_RANK", "0")),
                int(os.environ.get("LOCAL_WORLD_SIZE", str(world))))


def init(place: Dist, device: torch.device, timeout_s: float) -> tuple[Dist, torch.device]:
    """Join the process group (if `place` is distributed); the device of this rank (CUDA:
    the LOCAL_RANK-th GPU)."""
    if not place.enabled:
        return place, device
    if device.type == "cuda":
        device = torch.device("cuda", place.local_rank)
        torch.cuda.set_device(device)
    backend = "nccl" if device.type == "cuda" else "gloo"
    if not dist.is_initialized():
        dist.init_process_group(backend, timeout=datetime.timedelta(seconds=timeout_s),
                                device_id=device if device.type == "cuda" else None)
    return Dist(place.rank, place.world_size, place.local_rank, place.local_world_size,
                backend), device


def shutdown() -> None:
    if dist.is_initialized():
        dist.destroy_process_group()


def broadcast(obj: Any, place: Dist, group: Any = None) -> Any:
    """Rank 0's `obj` in every rank (picklable objects); over `group` (None: the default
    process group)."""
    if not place.enabled:
        return obj
    box = [obj if place.is_main else None]
    dist.broadcast_object_list(box, src=0, group=group)
    return box[0]


def waiting_group(place: Dist, timeout_s: float) -> Any:
    """A gloo group of every rank whose collectives wait up to `timeout_s` (the default
    group's timeout is the train stage's, too short for ranks that wait while rank 0 runs a
    long stage alone); None when `place` is not distributed. Every rank must call it."""
    if not place.enabled:
        return None
    return dist.new_group(backend="gloo", timeout=datetime.timedelta(seconds=timeout_s))


def barrier(place: Dist) -> None:
    if place.enabled:
        dist.barrier()


def all_sum(x: torch.Tensor, place: Dist) -> torch.Tensor:
    """The sum of x over the ranks (a new tensor)."""
    x = x.clone()
    if place.enabled:
        dist.all_reduce(x)
    return x
