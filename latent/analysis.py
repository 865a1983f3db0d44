"""Latent-space analysis: explained variance and metre-space reconstruction error against k.

For each number of components k, the futures are isotropically normalised, projected onto the
first k PCA components, reconstructed and denormalised, and compared with the *raw* futures in
metres at their valid waypoints (the latent min/max step is exactly invertible and does not
change the reconstruction, so it is not involved). Figures: :mod:`latent.figures`.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass, fields
from typing import Any

import numpy as np

from latent.arrays import Chunk, check_future, complete_rows, flatten, iter_chunks, unflatten
from latent.isotropic import IsotropicStats
from latent.pca import PCABasis

DEFAULT_KS: tuple[int, ...] = (1, 2, 4, 6, 8, 12, 16, 24, 32)


@dataclass(frozen=True)
class ReconstructionRecord:
    """One row of the analysis table (errors in metres, over valid waypoints only).

    Attributes:
        n_components: k.
        explained_variance_ratio: share of the PCA's total variance kept by the first k.
        mean_error_m: mean Euclidean waypoint error; max_error_m: its maximum.
        final_mean_error_m: mean error at the last step (t = 8 s), where valid.
        n_samples, n_waypoints: samples and valid waypoints evaluated.
    """

    n_components: int
    explained_variance_ratio: float
    mean_error_m: float
    max_error_m: float
    final_mean_error_m: float
    n_samples: int
    n_waypoints: int

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def reconstruction_table_from_chunks(
    chunks: Iterable[Chunk],
    isotropic: IsotropicStats,
    pca: PCABasis,
    ks: Sequence[int] = DEFAULT_KS,
    complete_only: bool = False,
) -> list[ReconstructionRecord]:
    """Variance and reconstruction error for each k in ``ks``, streamed over chunks.

    Args:
        chunks: ``(future (n, 80, 2) metres, future_valid (n, 80) | None)``.
        isotropic, pca: the fitted stages (``pca`` must keep at least ``max(ks)`` eigenpairs,
            which a basis from :func:`latent.pca.pca_from_moments` does up to 160).
        complete_only: evaluate only samples whose 80 waypoints are all valid (as the fit
            does); otherwise every sample, with the error taken at its valid waypoints (the
            projection then also sees whatever the invalid waypoints were filled with).
    """
    ks = sorted(set(int(k) for k in ks))
    if not ks or ks[0] < 1 or ks[-1] > pca.n_features:
        raise ValueError(f"ks must be in [1, {pca.n_features}], got {ks}")
    kmax = ks[-1]
    w = pca.components_all[:kmax]  # (kmax, 160)
    err_sum = np.zeros(len(ks))
    err_max = np.zeros(len(ks))
    final_sum = np.zeros(len(ks))
    n_samples = n_waypoints = n_final = 0
    for future, valid in chunks:
        future, valid = check_future(future, valid)
        if complete_only:
            rows = complete_rows(valid)
            future, valid = future[rows], valid[rows]
        elif not np.isfinite(future).all():
            raise ValueError("non-finite values at invalid waypoints: pass complete_only=True or fill them")
        if len(future) == 0:
            continue
        n_samples += len(future)
        n_waypoints += int(valid.sum())
        n_final += int(valid[:, -1].sum())
        xc = flatten(isotropic.normalise(future)) - pca.mean  # (n, 160)
        y = xc @ w.T  # (n, kmax)
        for j, k in enumerate(ks):
            rec = unflatten(isotropic.denormalise(y[:, :k] @ w[:k] + pca.mean))  # (n, 80, 2)
            err = np.linalg.norm(rec - future, axis=-1)  # (n, 80)
            err = np.where(valid, err, 0.0)
            err_sum[j] += err.sum()
            err_max[j] = max(err_max[j], float(err.max()))
            final_sum[j] += err[:, -1].sum()
    if n_waypoints == 0:
        raise ValueError("no valid waypoint to evaluate")
    return [
        ReconstructionRecord(
            n_components=k,
            explained_variance_ratio=pca.cumulative_explained_variance_ratio(k),
            mean_error_m=float(err_sum[j] / n_waypoints),
            max_error_m=float(err_max[j]),
            final_mean_error_m=float(final_sum[j] / n_final) if n_final else float("nan"),
            n_samples=n_samples,
            n_waypoints=n_waypoints,
        )
        for j, k in enumerate(ks)
    ]


def reconstruction_table(
    future: np.ndarray,
    future_valid: np.ndarray | None,
    isotropic: IsotropicStats,
    pca: PCABasis,
    ks: Sequence[int] = DEFAULT_KS,
    complete_only: bool = False,
    chunk_size: int = 65536,
) -> list[ReconstructionRecord]:
    """:func:`reconstruction_table_from_chunks` on arrays ``future (N, 80, 2)``, ``future_valid (N, 80)``."""
    return reconstruction_table_from_chunks(
        iter_chunks(future, future_valid, chunk_size), isotropic, pca, ks, complete_only
    )


def records_to_columns(records: Sequence[ReconstructionRecord]) -> dict[str, list[Any]]:
    """Column dict for ``polars.DataFrame(...)`` / Parquet."""
    return {f.name: [getattr(r, f.name) for r in records] for f in fields(ReconstructionRecord)}


def format_table(records: Sequence[ReconstructionRecord]) -> str:
    """A Markdown table of the records."""
    lines = ["| k | explained variance | mean error (m) | max error (m) | error at 8 s (m) |", "|---|---|---|---|---|"]
    for r in records:
        lines.append(
            f"| {r.n_components} | {r.explained_variance_ratio:.6f} | {r.mean_error_m:.4f} | "
            f"{r.max_error_m:.3f} | {r.final_mean_error_m:.4f} |"
        )
    return "\n".join(lines)


__all__ = [
    "DEFAULT_KS",
    "ReconstructionRecord",
    "format_table",
    "reconstruction_table",
    "reconstruction_table_from_chunks",
    "records_to_columns",
]
