"""A mergeable quantile sketch with a relative-error guarantee (streamed robust bounds).

Logarithmic buckets as in DDSketch (Masson, Rim, Lee, VLDB 2019): a value ``x`` with
``|x| >= min_abs`` goes to bucket ``i = ceil(log_gamma(|x| / min_abs))`` of its sign,
``gamma = (1 + alpha) / (1 - alpha)``; values with ``|x| < min_abs`` are counted as zero.
A bucket is represented by ``sign * min_abs * 2 gamma**i / (gamma + 1)``, which is within a
relative error ``alpha`` of every value in it.

Guarantee: ``quantile(q)`` returns ``v`` with ``|v - x_r| <= alpha * |x_r|`` (or ``<= min_abs``
when ``|x_r| < min_abs``), where ``x_r`` is the exact order statistic of 0-based rank
``r = floor(q * (n - 1))`` (``numpy.quantile(..., method="lower")``), clamped to the exact
data min/max. The counts are integers, so the result is identical for any chunking and any
merge order. Memory is fixed: two dense int64 arrays of about
``log(max_abs / min_abs) / log(gamma)`` buckets (2.4 MB for the defaults).
"""

from __future__ import annotations

import math

import numpy as np


class QuantileSketch:
    """Mergeable relative-error quantile sketch over float values (mutable accumulator)."""

    def __init__(self, relative_accuracy: float = 1e-4, min_abs: float = 1e-6, max_abs: float = 1e7) -> None:
        if not 0.0 < relative_accuracy < 1.0:
            raise ValueError("relative_accuracy must be in (0, 1)")
        if not 0.0 < min_abs < max_abs:
            raise ValueError("need 0 < min_abs < max_abs")
        self.relative_accuracy = float(relative_accuracy)
        self.min_abs = float(min_abs)
        self.max_abs = float(max_abs)
        self._log_gamma = math.log1p(2.0 * relative_accuracy / (1.0 - relative_accuracy))
        self.n_buckets = int(math.ceil(math.log(max_abs / min_abs) / self._log_gamma)) + 1
        self._pos = np.zeros(self.n_buckets, dtype=np.int64)
        self._neg = np.zeros(self.n_buckets, dtype=np.int64)
        self._zero = 0
        self.count = 0
        self.min = math.inf
        self.max = -math.inf

    def _params(self) -> tuple[float, float, float]:
        return (self.relative_accuracy, self.min_abs, self.max_abs)

    def _index(self, absval: np.ndarray) -> np.ndarray:
        idx = np.ceil(np.log(absval / self.min_abs) / self._log_gamma)
        return np.clip(idx, 0, self.n_buckets - 1).astype(np.int64)

    _BLOCK = 1 << 20

    def add(self, values: np.ndarray) -> None:
        """Add values (any shape, finite); processed in blocks of 2**20 to bound temporaries."""
        flat = np.asarray(values).ravel()
        for start in range(0, flat.size, self._BLOCK):
            self._add_block(flat[start : start + self._BLOCK].astype(np.float64, copy=False))

    def _add_block(self, v: np.ndarray) -> None:
        if v.size == 0:
            return
        if not np.isfinite(v).all():
            raise ValueError("QuantileSketch.add: non-finite value")
        self.count += int(v.size)
        self.min = min(self.min, float(v.min()))
        self.max = max(self.max, float(v.max()))
        a = np.abs(v)
        small = a < self.min_abs
        self._zero += int(small.sum())
        pos = (v > 0) & ~small
        neg = (v < 0) & ~small
        if pos.any():
            self._pos += np.bincount(self._index(a[pos]), minlength=self.n_buckets)
        if neg.any():
            self._neg += np.bincount(self._index(a[neg]), minlength=self.n_buckets)

    def merge(self, other: QuantileSketch) -> None:
        """Add the counts of ``other`` (same parameters) into this sketch."""
        if other._params() != self._params():
            raise ValueError("cannot merge sketches with different parameters")
        self._pos += other._pos
        self._neg += other._neg
        self._zero += other._zero
        self.count += other.count
        self.min = min(self.min, other.min)
        self.max = max(self.max, other.max)

    def _value(self, sign: float, index: int) -> float:
        gamma = math.exp(self._log_gamma)
        return sign * self.min_abs * 2.0 * math.exp(index * self._log_gamma) / (gamma + 1.0)

    def quantile(self, q: float) -> float:
        """Approximate ``numpy.quantile(values, q, method="lower")`` (see the module docstring)."""
        if not 0.0 <= q <= 1.0:
            raise ValueError("q must be in [0, 1]")
        if self.count == 0:
            raise ValueError("quantile of an empty sketch")
        rank = int(math.floor(q * (self.count - 1)))
        if rank == 0:
            return self.min
        if rank == self.count - 1:
            return self.max
        # Ascending order: negative buckets from the largest |x| down, zero, positive buckets up.
        neg_desc = self._neg[::-1]
        n_neg = int(neg_desc.sum())
        if rank < n_neg:
            i = int(np.searchsorted(np.cumsum(neg_desc), rank, side="right"))
            v = self._value(-1.0, self.n_buckets - 1 - i)
        elif rank < n_neg + self._zero:
            v = 0.0
        else:
            i = int(np.searchsorted(np.cumsum(self._pos), rank - n_neg - self._zero, side="right"))
            v = self._value(1.0, i)
        return float(min(max(v, self.min), self.max))
