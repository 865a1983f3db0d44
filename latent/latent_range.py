"""Per-component min/max normalisation of the PCA latents (the paper's second stage).

    z_norm = 2 (z - min) / (max - min) - 1        z = (z_norm + 1) / 2 (max - min) + min

with ``min``, ``max`` of shape ``(k,)`` taken over the training latents, so that those lie in
[-1, 1]. Latents of other splits may fall slightly outside; nothing is clipped.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from latent.arrays import readonly_float64 as _readonly

SCHEMA = "latent.latent_range/1"


@dataclass(frozen=True, eq=False)  # holds arrays: identity equality
class LatentRange:
    """``min``, ``max``: ``(k,)`` per-component bounds of the training latents; ``n_samples``."""

    min: np.ndarray
    max: np.ndarray
    n_samples: int

    def __post_init__(self) -> None:
        object.__setattr__(self, "min", _readonly(self.min))
        object.__setattr__(self, "max", _readonly(self.max))
        if self.min.ndim != 1 or self.min.shape != self.max.shape:
            raise ValueError(f"min and max must be (k,), got {self.min.shape}, {self.max.shape}")
        if not (np.isfinite(self.min).all() and np.isfinite(self.max).all() and (self.max > self.min).all()):
            raise ValueError("latent range needs finite min < max for every component")

    @property
    def n_components(self) -> int:
        return int(self.min.shape[0])

    def normalise(self, z: np.ndarray) -> np.ndarray:
        """``(..., k)`` latents -> z_norm, float64."""
        z = np.asarray(z, dtype=np.float64)
        return 2.0 * (z - self.min) / (self.max - self.min) - 1.0

    def denormalise(self, z_norm: np.ndarray) -> np.ndarray:
        """``(..., k)`` z_norm -> latents, float64."""
        z_norm = np.asarray(z_norm, dtype=np.float64)
        return (z_norm + 1.0) / 2.0 * (self.max - self.min) + self.min

    def to_dict(self) -> dict[str, Any]:
        """JSON-able (Python floats round-trip float64 exactly)."""
        return {
            "schema": SCHEMA,
            "min": [float(v) for v in self.min],
            "max": [float(v) for v in self.max],
            "n_samples": self.n_samples,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> LatentRange:
        if d.get("schema", SCHEMA) != SCHEMA:
            raise ValueError(f"unsupported latent range schema {d.get('schema')!r}")
        return cls(np.asarray(d["min"], dtype=np.float64), np.asarray(d["max"], dtype=np.float64), int(d["n_samples"]))


class LatentRangeAccumulator:
    """Streams latent chunks ``(n, k)`` into per-component min/max (exact, order independent)."""

    def __init__(self, n_components: int) -> None:
        self.min = np.full(n_components, np.inf)
        self.max = np.full(n_components, -np.inf)
        self.n_samples = 0

    def update(self, z: np.ndarray) -> None:
        z = np.asarray(z, dtype=np.float64)
        if z.ndim != 2 or z.shape[1] != len(self.min):
            raise ValueError(f"expected latents (n, {len(self.min)}), got {z.shape}")
        if len(z) == 0:
            return
        if not np.isfinite(z).all():
            raise ValueError("non-finite latent")
        np.minimum(self.min, z.min(axis=0), out=self.min)
        np.maximum(self.max, z.max(axis=0), out=self.max)
        self.n_samples += len(z)

    def merge(self, other: LatentRangeAccumulator) -> None:
        np.minimum(self.min, other.min, out=self.min)
        np.maximum(self.max, other.max, out=self.max)
        self.n_samples += other.n_samples

    def result(self) -> LatentRange:
        if self.n_samples == 0:
            raise ValueError("no latent seen: cannot compute the latent range")
        return LatentRange(self.min, self.max, self.n_samples)
