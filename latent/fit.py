"""Streamed fitting of the whole codec from chunks of training futures.

Three passes over the same chunks (each pass O(chunk) + O(160^2) memory):

1. :func:`fit_isotropic` (in :mod:`latent.isotropic`): min/max over all valid waypoints.
2. :func:`fit_pca_stream`: moments of the flattened, isotropically normalised futures.
3. :func:`fit_latent_range`: per-component min/max of their whitened PCA latents.

Passes 2 and 3 use only the *complete* samples (all 80 waypoints valid): a PCA of rows with
filled-in invalid waypoints would learn the fill. The counts say how many rows were used.
Each pass also has a mergeable per-chunk form (``pca_moments_of_chunk`` / ``Moments.merge``,
``IsotropicAccumulator.merge``, ``LatentRangeAccumulator.merge``) for a per-shard map and a
reduce in a fixed order.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable

import numpy as np

from latent.arrays import FUTURE_DIM, Chunk, check_future, complete_rows, flatten, iter_chunks
from latent.codec import TrajectoryCodec
from latent.isotropic import IsotropicConfig, IsotropicStats, fit_isotropic
from latent.latent_range import LatentRange, LatentRangeAccumulator
from latent.moments import Moments
from latent.pca import PCABasis, PCAConfig, pca_from_moments


def normalised_complete_rows(
    stats: IsotropicStats, future: np.ndarray, future_valid: np.ndarray | None = None
) -> np.ndarray:
    """``(m, 160)`` float64: the complete samples of the chunk, isotropically normalised, flat."""
    future, valid = check_future(future, future_valid)
    rows = complete_rows(valid)
    if not rows.all():
        future = future[rows]
    return flatten(stats.normalise(future))


def pca_moments_of_chunk(stats: IsotropicStats, future: np.ndarray, future_valid: np.ndarray | None = None) -> Moments:
    """Moments (160-d) of one chunk's complete, normalised samples (the map step of pass 2)."""
    return Moments.of(normalised_complete_rows(stats, future, future_valid))


def fit_pca_stream(chunks: Iterable[Chunk], stats: IsotropicStats, config: PCAConfig = PCAConfig()) -> PCABasis:
    """Pass 2: PCA of the complete normalised futures, streamed over ``(future, valid)`` chunks."""
    moments = Moments.empty(FUTURE_DIM)
    for future, valid in chunks:
        moments = moments.merge(pca_moments_of_chunk(stats, future, valid))
    return pca_from_moments(moments, config)


def latents_of_chunk(
    stats: IsotropicStats, basis: PCABasis, future: np.ndarray, future_valid: np.ndarray | None = None
) -> np.ndarray:
    """``(m, k)`` whitened PCA latents of one chunk's complete samples (before the latent range)."""
    return basis.transform(normalised_complete_rows(stats, future, future_valid))


def fit_latent_range(chunks: Iterable[Chunk], stats: IsotropicStats, basis: PCABasis) -> LatentRange:
    """Pass 3: per-component min/max of the training latents, streamed."""
    acc = LatentRangeAccumulator(basis.n_components)
    for future, valid in chunks:
        acc.update(latents_of_chunk(stats, basis, future, valid))
    return acc.result()


def fit_codec(
    make_chunks: Callable[[], Iterable[Chunk]],
    isotropic_config: IsotropicConfig = IsotropicConfig(),
    pca_config: PCAConfig = PCAConfig(),
    isotropic: IsotropicStats | None = None,
) -> TrajectoryCodec:
    """The three passes; ``make_chunks()`` must return a fresh iterable of the same chunks each call.

    Pass ``isotropic`` (e.g. the committed stats artifact) to skip pass 1.
    """
    stats = isotropic if isotropic is not None else fit_isotropic(make_chunks(), isotropic_config)
    basis = fit_pca_stream(make_chunks(), stats, pca_config)
    latent_range = fit_latent_range(make_chunks(), stats, basis)
    return TrajectoryCodec(stats, basis, latent_range)


def fit_codec_arrays(
    future: np.ndarray,
    future_valid: np.ndarray | None = None,
    isotropic_config: IsotropicConfig = IsotropicConfig(),
    pca_config: PCAConfig = PCAConfig(),
    chunk_size: int = 65536,
) -> TrajectoryCodec:
    """:func:`fit_codec` on arrays in memory, ``future (N, 80, 2)``, ``future_valid (N, 80)``."""
    return fit_codec(lambda: iter_chunks(future, future_valid, chunk_size), isotropic_config, pca_config)
