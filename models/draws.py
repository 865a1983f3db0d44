"""Random draws of a training step that do not depend on how its batch is split.

A training step's global batch (the configured batch size) may be computed by several
processes (torch.distributed ranks), each on a contiguous slice of its rows. Every random
draw of the step (goal dropout, diffusion timesteps and noise, dropout masks) comes from one
generator seeded by (seed, step) and is drawn for the whole global batch; each process keeps
its rows. Sample i's draws are therefore a function of (seed, step, i) only: one process or
N give the same draws, and a resumed run the same draws as an uninterrupted one (no RNG
state to carry).

While a :class:`BatchShard` is active (``with batch_shard(shard):``), models.transformer's
dropout draws its masks this way, and models.encoder keeps every entity slot of the batch:
the caller has already trimmed the slots to those the *global* batch uses, so that every
process sees the same token layout.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from contextvars import ContextVar
from dataclasses import dataclass

import numpy as np
import torch

_SHARD: ContextVar[BatchShard | None] = ContextVar("batch_shard", default=None)


@dataclass(frozen=True)
class BatchShard:
    """This process computes rows [lo, hi) of a global batch of `total` rows; the step's
    draws come from `generator` (the same seed in every process)."""

    lo: int
    hi: int
    total: int
    generator: torch.Generator

    def rows(self, x: torch.Tensor, per_row: int = 1) -> torch.Tensor:
        """This shard's rows of a global draw x (total * per_row, ...)."""
        return x[self.lo * per_row:self.hi * per_row]


def step_generator(seed: int, step: int, device: torch.device | str = "cpu"
                   ) -> torch.Generator:
    """A generator on `device` seeded by (seed, step) (numpy's SeedSequence mixes them)."""
    state = np.random.SeedSequence([int(seed), int(step), 21]).generate_state(2, np.uint32)
    return torch.Generator(device=device).manual_seed(int(state[0]) << 32 | int(state[1]))


def shard_slices(total: int, world_size: int) -> list[tuple[int, int]]:
    """[lo, hi) of each rank: contiguous, sizes differing by at most one (np.array_split)."""
    base, extra = divmod(total, world_size)
    bounds = np.cumsum([0] + [base + (r < extra) for r in range(world_size)])
    return [(int(bounds[r]), int(bounds[r + 1])) for r in range(world_size)]


@contextmanager
def batch_shard(shard: BatchShard) -> Iterator[BatchShard]:
    token = _SHARD.set(shard)
    try:
        yield shard
    finally:
        _SHARD.reset(token)


def current_shard() -> BatchShard | None:
    return _SHARD.get()
