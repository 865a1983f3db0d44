"""The trajectory codec: metres ``(..., 80, 2)`` <-> z_norm ``(..., k)`` (k = 16 in the paper).

Encode applies the paper's three steps; decode applies their inverses in reverse order:

    encode:  isotropic normalise  ->  PCA transform (whitened)  ->  latent min/max normalise
    decode:  latent un-normalise  ->  inverse PCA (whitening undone)  ->  isotropic denormalise

The numpy path computes in float64; `latent.torch_codec.TorchTrajectoryCodec.from_codec` gives a batched,
differentiable ``torch.nn.Module`` on any device and dtype (:mod:`latent.torch_codec`).

A codec directory (:meth:`TrajectoryCodec.save`) holds, without any pickle:

    codec.json          schema, file list, n_components, future_steps
    isotropic.json      IsotropicStats.to_dict()
    pca.npz, pca.json   PCABasis arrays (float64) and scalars
    latent_range.json   LatentRange.to_dict()
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from latent.arrays import FUTURE_DIM, FUTURE_STEPS, flatten, unflatten
from latent.isotropic import IsotropicStats
from latent.latent_range import LatentRange
from latent.pca import PCABasis

SCHEMA = "latent.codec/1"
CODEC_JSON = "codec.json"
ISOTROPIC_JSON = "isotropic.json"
LATENT_RANGE_JSON = "latent_range.json"


def _write_json(path: Path, obj: dict[str, Any]) -> Path:
    path.write_text(json.dumps(obj, indent=2) + "\n")
    return path


@dataclass(frozen=True, eq=False)  # holds arrays: identity equality
class TrajectoryCodec:
    """Fitted isotropic stats + PCA basis + latent range, applied as one codec."""

    isotropic: IsotropicStats
    pca: PCABasis
    latent_range: LatentRange

    def __post_init__(self) -> None:
        if self.pca.n_features != FUTURE_DIM:
            raise ValueError(f"PCA has {self.pca.n_features} features, the codec needs {FUTURE_DIM}")
        if self.latent_range.n_components != self.pca.n_components:
            raise ValueError(
                f"latent range has {self.latent_range.n_components} components, PCA {self.pca.n_components}"
            )

    @property
    def n_components(self) -> int:
        return self.pca.n_components

    # ---- the two directions (float64) ------------------------------------------------------
    def encode(self, future: np.ndarray) -> np.ndarray:
        """Metres ``(..., 80, 2)`` -> z_norm ``(..., k)``, float64."""
        x_norm = self.isotropic.normalise(future)  # (..., 80, 2), in [-1, 1] on training data
        z = self.pca.transform(flatten(x_norm))  # (..., k), whitened
        return self.latent_range.normalise(z)  # (..., k), in [-1, 1] on training data

    def decode(self, z_norm: np.ndarray) -> np.ndarray:
        """z_norm ``(..., k)`` -> metres ``(..., 80, 2)``, float64."""
        z = self.latent_range.denormalise(z_norm)  # 1. undo the latent min/max
        x_norm = self.pca.inverse_transform(z)  # 2. undo whitening, back to (..., 160)
        return unflatten(self.isotropic.denormalise(x_norm))  # 3. back to metres

    def reconstruct(self, future: np.ndarray) -> np.ndarray:
        """``decode(encode(future))``, ``(..., 80, 2)`` metres: the rank-k approximation."""
        return self.decode(self.encode(future))

    def metres_per_unit(self) -> np.ndarray:
        """``(k,)``: the RMS displacement over the 80 steps, in metres, of a unit change of each
        z_norm component (decode is affine, and the PCA's directions are orthogonal, so a latent
        error e moves the trajectory by sqrt(sum_k (e_k metres_per_unit_k)^2) RMS). On WOMD-like
        data the first component is worth tens of metres, the last centimetres."""
        k = self.n_components
        moved = self.decode(np.eye(k)) - self.decode(np.zeros(k))       # (k, 80, 2)
        return np.sqrt((moved ** 2).sum(axis=-1).mean(axis=-1))

    # ---- storage ---------------------------------------------------------------------------
    def save(self, directory: str | os.PathLike) -> list[Path]:
        """Write the codec files (see the module docstring) into ``directory``; returns them.

        Plain writes into ``directory`` (created if needed); atomic commit is the caller's job.
        """
        d = Path(directory)
        d.mkdir(parents=True, exist_ok=True)
        written = [_write_json(d / ISOTROPIC_JSON, self.isotropic.to_dict())]
        written += self.pca.save(d)
        written.append(_write_json(d / LATENT_RANGE_JSON, self.latent_range.to_dict()))
        index = {
            "schema": SCHEMA,
            "n_components": self.n_components,
            "future_steps": FUTURE_STEPS,
            "files": sorted(p.name for p in written),
        }
        written.append(_write_json(d / CODEC_JSON, index))
        return written

    @classmethod
    def load(cls, directory: str | os.PathLike) -> TrajectoryCodec:
        """Read a directory written by :meth:`save`."""
        d = Path(directory)
        if not (d / CODEC_JSON).is_file():
            raise FileNotFoundError(f"{d}: not a trajectory codec directory (no {CODEC_JSON})")
        index = json.loads((d / CODEC_JSON).read_text())
        if index.get("schema") != SCHEMA:
            raise ValueError(f"{d / CODEC_JSON}: unsupported codec schema {index.get('schema')!r}")
        codec = cls(
            IsotropicStats.load_json(d / ISOTROPIC_JSON),
            PCABasis.load(d),
            LatentRange.from_dict(json.loads((d / LATENT_RANGE_JSON).read_text())),
        )
        if codec.n_components != index["n_components"]:
            raise ValueError(f"{d}: codec.json says {index['n_components']} components, pca.json {codec.n_components}")
        return codec
