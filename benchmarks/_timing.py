"""Timing helpers of the model benchmarks: medians over repeats, CPU share, FLOP counts."""

from __future__ import annotations

import os
import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass

from torch.utils.flop_counter import FlopCounterMode



@dataclass
class Timed:
    wall: list[float]
    cpu: list[float]

    @property
    def median(self) -> float:
        return statistics.median(self.wall)

    @property
    def busy(self) -> float:
        """Process CPU seconds per wall second during the timed calls."""
        return sum(self.cpu) / max(sum(self.wall), 1e-12)


def timed(fn: Callable[[], object]) -> tuple[float, float]:
    c0, t0 = time.process_time(), time.perf_counter()
    fn()
    return time.perf_counter() - t0, time.process_time() - c0


def repeat(fn: Callable[[], object], repeats: int, warmup: int = 1,
           budget_s: float = float("inf")) -> Timed:
    """`warmup` untimed calls, then up to `repeats` timed ones (at least one) while the timed
    total stays under `budget_s`."""
    for _ in range(warmup):
        fn()
    out = Timed([], [])
    while len(out.wall) < repeats:
        w, c = timed(fn)
        out.wall.append(w)
        out.cpu.append(c)
        if sum(out.wall) + w > budget_s:
            break
    return out


def load_average() -> str:
    return f"load average {os.getloadavg()[0]:.2f}"


def flops_of(fn: Callable[[], object]) -> int:
    with FlopCounterMode(display=False) as counter:
        fn()
    return int(counter.get_total_flops())


# -- 1. training ---------------------------------------------------------------------------------
