"""Isotropic normalisation, PCA, latent normalisation and the trajectory codec, on numpy arrays.

Works on plain arrays (``future (N, 80, 2)`` metres, ``future_valid (N, 80)`` bool) and
imports nothing from the other packages of the project. ``torch`` is imported only by
:mod:`latent.torch_codec` (``TorchTrajectoryCodec.from_codec(codec)``), which depends on
:mod:`latent.codec` and not the other way round; matplotlib only by :mod:`latent.figures`.

Modules: ``arrays`` (shapes, chunks), ``isotropic``, ``quantile_sketch``, ``moments``, ``pca``,
``latent_range``, ``codec``, ``torch_codec``, ``fit`` (streamed three-pass fit), ``analysis``
(tables), ``figures`` (PNGs), ``synthetic`` (smooth test trajectories), ``npz``.
"""

from latent.analysis import DEFAULT_KS, ReconstructionRecord, reconstruction_table, reconstruction_table_from_chunks
from latent.arrays import FUTURE_DIM, FUTURE_STEPS, Chunk, iter_chunks
from latent.codec import TrajectoryCodec
from latent.fit import fit_codec, fit_codec_arrays, fit_latent_range, fit_pca_stream
from latent.isotropic import IsotropicAccumulator, IsotropicConfig, IsotropicStats, fit_isotropic, isotropic_stats
from latent.latent_range import LatentRange, LatentRangeAccumulator
from latent.moments import Moments
from latent.pca import PCABasis, PCAConfig, fit_pca_array, pca_from_moments

__all__ = [
    "DEFAULT_KS",
    "FUTURE_DIM",
    "FUTURE_STEPS",
    "Chunk",
    "IsotropicAccumulator",
    "IsotropicConfig",
    "IsotropicStats",
    "LatentRange",
    "LatentRangeAccumulator",
    "Moments",
    "PCABasis",
    "PCAConfig",
    "ReconstructionRecord",
    "TrajectoryCodec",
    "fit_codec",
    "fit_codec_arrays",
    "fit_isotropic",
    "fit_latent_range",
    "fit_pca_array",
    "fit_pca_stream",
    "isotropic_stats",
    "iter_chunks",
    "pca_from_moments",
    "reconstruction_table",
    "reconstruction_table_from_chunks",
]
