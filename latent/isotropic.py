"""Isotropic min/max normalisation of future trajectories (the paper's first stage).

One scalar ``min`` and one scalar ``max`` over every *valid* waypoint of the training futures,
x and y pooled (so the aspect ratio of a trajectory is kept):

    X_norm = 2 (X - min) / (max - min) - 1          X = (X_norm + 1) / 2 (max - min) + min

The paper reports min = -48.31 m, max = 92.14 m on WOMD. Optional robust bounds replace
min/max by the ``lower_quantile`` / ``upper_quantile`` of the pooled values; they come from a
mergeable relative-error sketch (:mod:`latent.quantile_sketch`, default relative accuracy
1e-4, i.e. at most 1 cm at 100 m), which is exact-count based and hence independent of how the
data is chunked. With robust bounds, values outside the bounds map outside [-1, 1]; nothing is
clipped (clipping would make the codec non-invertible).
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Iterable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from latent.arrays import Chunk, check_future
from latent.quantile_sketch import QuantileSketch

SCHEMA = "latent.isotropic/1"


@dataclass(frozen=True)
class IsotropicConfig:
    """How the bounds are chosen. ``None`` quantiles mean the exact min / max (the paper)."""

    lower_quantile: float | None = None
    upper_quantile: float | None = None
    sketch_relative_accuracy: float = 1e-4

    def __post_init__(self) -> None:
        lo, hi = self.lower_quantile, self.upper_quantile
        if (lo is None) != (hi is None):
            raise ValueError("set both lower_quantile and upper_quantile, or neither")
        if lo is not None and not (0.0 <= lo < hi <= 1.0):  # type: ignore[operator]
            raise ValueError(f"need 0 <= lower_quantile < upper_quantile <= 1, got {lo}, {hi}")
        if not 0.0 < self.sketch_relative_accuracy < 0.1:
            raise ValueError("sketch_relative_accuracy must be in (0, 0.1)")

    @property
    def robust(self) -> bool:
        return self.lower_quantile is not None


@dataclass(frozen=True)
class IsotropicStats:
    """Fitted isotropic bounds, in metres.

    Attributes:
        min, max: the bounds used by :meth:`normalise` (metres).
        data_min, data_max: exact min / max of the valid values (equal to min/max unless robust).
        n_samples: samples seen; n_samples_with_valid: of those, with >= 1 valid waypoint.
        n_waypoints: valid waypoints counted (each gives an x and a y value).
        lower_quantile, upper_quantile: the quantiles used, or None.
        method: "minmax" or "quantile-sketch(relative_accuracy=...)".
    """

    min: float
    max: float
    data_min: float
    data_max: float
    n_samples: int
    n_samples_with_valid: int
    n_waypoints: int
    lower_quantile: float | None = None
    upper_quantile: float | None = None
    method: str = "minmax"

    def __post_init__(self) -> None:
        if not (math.isfinite(self.min) and math.isfinite(self.max) and self.max > self.min):
            raise ValueError(f"isotropic bounds need finite min < max, got {self.min}, {self.max}")

    @property
    def scale(self) -> float:
        """``max - min`` in metres."""
        return self.max - self.min

    def normalise(self, x: np.ndarray) -> np.ndarray:
        """Metres -> normalised units, any shape; computed and returned in float64."""
        x = np.asarray(x, dtype=np.float64)
        return 2.0 * (x - self.min) / (self.max - self.min) - 1.0

    def denormalise(self, x_norm: np.ndarray) -> np.ndarray:
        """Normalised units -> metres, any shape, float64."""
        x_norm = np.asarray(x_norm, dtype=np.float64)
        return (x_norm + 1.0) / 2.0 * (self.max - self.min) + self.min

    def to_dict(self) -> dict[str, Any]:
        """JSON-able dict (floats round-trip exactly through ``json``)."""
        return {"schema": SCHEMA, **asdict(self)}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> IsotropicStats:
        d = dict(d)
        schema = d.pop("schema", SCHEMA)
        if schema != SCHEMA:
            raise ValueError(f"unsupported isotropic stats schema {schema!r}")
        return cls(**d)

    def save_json(self, path: str | os.PathLike) -> Path:
        path = Path(path)
        path.write_text(json.dumps(self.to_dict(), indent=2) + "\n")
        return path

    @classmethod
    def load_json(cls, path: str | os.PathLike) -> IsotropicStats:
        return cls.from_dict(json.loads(Path(path).read_text()))


class IsotropicAccumulator:
    """Streams chunks into isotropic stats; mergeable (e.g. one per shard, then reduce).

    Exact min/max accumulation is order independent, so any chunking gives the one-shot
    result bit for bit; the robust quantiles are too (integer bucket counts).
    """

    def __init__(self, config: IsotropicConfig = IsotropicConfig()) -> None:
        self.config = config
        self.min = math.inf
        self.max = -math.inf
        self.n_samples = 0
        self.n_samples_with_valid = 0
        self.n_waypoints = 0
        self.sketch = QuantileSketch(config.sketch_relative_accuracy) if config.robust else None

    def update(self, future: np.ndarray, future_valid: np.ndarray | None = None) -> None:
        """Add one chunk: ``future (n, 80, 2)`` metres, ``future_valid (n, 80)`` bool."""
        future, valid = check_future(future, future_valid)
        self.n_samples += len(future)
        self.n_samples_with_valid += int(valid.any(axis=1).sum())
        n_valid = int(valid.sum())
        if n_valid == 0:
            return
        self.n_waypoints += n_valid
        if valid.all():
            values = future
        else:
            values = future[valid]  # (n_valid, 2)
        self.min = min(self.min, float(values.min()))
        self.max = max(self.max, float(values.max()))
        if self.sketch is not None:
            self.sketch.add(values)

    def merge(self, other: IsotropicAccumulator) -> None:
        if other.config != self.config:
            raise ValueError("cannot merge accumulators with different configs")
        self.min = min(self.min, other.min)
        self.max = max(self.max, other.max)
        self.n_samples += other.n_samples
        self.n_samples_with_valid += other.n_samples_with_valid
        self.n_waypoints += other.n_waypoints
        if self.sketch is not None and other.sketch is not None:
            self.sketch.merge(other.sketch)

    def result(self) -> IsotropicStats:
        if self.n_waypoints == 0:
            raise ValueError("no valid waypoint seen: cannot compute isotropic stats")
        cfg = self.config
        if self.sketch is None:
            lo, hi, method = self.min, self.max, "minmax"
        else:
            lo = self.sketch.quantile(cfg.lower_quantile)  # type: ignore[arg-type]
            hi = self.sketch.quantile(cfg.upper_quantile)  # type: ignore[arg-type]
            method = f"quantile-sketch(relative_accuracy={cfg.sketch_relative_accuracy})"
        return IsotropicStats(
            min=lo,
            max=hi,
            data_min=self.min,
            data_max=self.max,
            n_samples=self.n_samples,
            n_samples_with_valid=self.n_samples_with_valid,
            n_waypoints=self.n_waypoints,
            lower_quantile=cfg.lower_quantile,
            upper_quantile=cfg.upper_quantile,
            method=method,
        )


def fit_isotropic(chunks: Iterable[Chunk], config: IsotropicConfig = IsotropicConfig()) -> IsotropicStats:
    """Isotropic stats streamed over ``(future (n, 80, 2), future_valid (n, 80) | None)`` chunks."""
    acc = IsotropicAccumulator(config)
    for future, valid in chunks:
        acc.update(future, valid)
    return acc.result()


def isotropic_stats(
    future: np.ndarray, future_valid: np.ndarray | None = None, config: IsotropicConfig = IsotropicConfig()
) -> IsotropicStats:
    """One-shot isotropic stats of ``future (N, 80, 2)`` / ``future_valid (N, 80)`` (same code path)."""
    return fit_isotropic([(future, future_valid)], config)
