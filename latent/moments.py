"""Streamed mean and scatter matrix in float64, mergeable (the sufficient statistics of PCA).

Each chunk contributes its own mean and *centred* scatter ``sum (x - m)(x - m)^T``; two
partial results are combined with the pairwise update of Chan, Golub & LeVeque (1979):

    n = na + nb,  d = mb - ma,  m = ma + d nb / n,  S = Sa + Sb + d d^T na nb / n

This avoids the cancellation of ``X^T X - n m m^T`` and needs O(D^2) memory. The result of a
fixed sequence of chunks and merges is bit-reproducible; different chunkings agree to rounding
(~1e-15 relative), not bit for bit.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from latent.arrays import readonly_float64 as _readonly
from latent.npz import load_npz, save_npz


@dataclass(frozen=True, eq=False)  # holds arrays: identity equality
class Moments:
    """Count, mean ``(D,)`` and centred scatter ``(D, D)`` of a set of D-dimensional rows."""

    n: int
    mean: np.ndarray
    scatter: np.ndarray

    def __post_init__(self) -> None:
        object.__setattr__(self, "mean", _readonly(self.mean))
        object.__setattr__(self, "scatter", _readonly(self.scatter))
        d = self.mean.shape
        if len(d) != 1 or self.scatter.shape != (d[0], d[0]):
            raise ValueError(f"mean (D,) and scatter (D, D) expected, got {self.mean.shape}, {self.scatter.shape}")
        if self.n < 0:
            raise ValueError("n must be >= 0")

    @property
    def dim(self) -> int:
        return int(self.mean.shape[0])

    @classmethod
    def empty(cls, dim: int) -> Moments:
        return cls(0, np.zeros(dim), np.zeros((dim, dim)))

    @classmethod
    def of(cls, x: np.ndarray) -> Moments:
        """Moments of the rows of ``x (n, D)`` (converted to float64)."""
        x = np.asarray(x, dtype=np.float64)
        if x.ndim != 2:
            raise ValueError(f"x must be (n, D), got {x.shape}")
        n = len(x)
        if n == 0:
            return cls.empty(x.shape[1])
        mean = x.mean(axis=0)
        xc = x - mean
        return cls(n, mean, xc.T @ xc)

    def merge(self, other: Moments) -> Moments:
        """Moments of the union of both row sets."""
        if other.dim != self.dim:
            raise ValueError(f"dimension mismatch {self.dim} vs {other.dim}")
        if other.n == 0:
            return self
        if self.n == 0:
            return other
        n = self.n + other.n
        delta = other.mean - self.mean
        mean = self.mean + delta * (other.n / n)
        scatter = self.scatter + other.scatter + np.outer(delta, delta) * (self.n * other.n / n)
        return Moments(n, mean, scatter)

    def save(self, path: str | os.PathLike) -> Path:
        """Write to an ``.npz`` (e.g. a per-shard partial result, for resuming)."""
        return save_npz(path, {"n": np.asarray(self.n, dtype=np.int64), "mean": self.mean, "scatter": self.scatter})

    @classmethod
    def load(cls, path: str | os.PathLike) -> Moments:
        a = load_npz(path, required=("n", "mean", "scatter"))
        return cls(int(a["n"]), a["mean"], a["scatter"])

    def covariance(self, ddof: int = 1) -> np.ndarray:
        """``(D, D)`` covariance, symmetrised; ``ddof=1`` as in scikit-learn's PCA."""
        if self.n - ddof <= 0:
            raise ValueError(f"covariance needs more than {ddof} samples, got {self.n}")
        c = self.scatter / (self.n - ddof)
        return (c + c.T) / 2.0


class MomentsAccumulator:
    """Mutable convenience wrapper: ``update`` chunk after chunk, then ``result``."""

    def __init__(self, dim: int) -> None:
        self._m = Moments.empty(dim)

    def update(self, x: np.ndarray) -> None:
        """Add the rows of ``x (n, D)``."""
        self._m = self._m.merge(Moments.of(x))

    def merge(self, other: MomentsAccumulator) -> None:
        self._m = self._m.merge(other._m)

    def result(self) -> Moments:
        return self._m
