"""PCA of flattened normalised futures, fitted from streamed float64 moments.

The fit is the eigendecomposition of the sample covariance (ddof = 1) accumulated with
:class:`latent.moments.Moments`; it is the ``covariance_eigh`` solver of scikit-learn's ``PCA``
and matches ``sklearn.decomposition.PCA(n_components, whiten=True)`` fitted on the same rows:
same components (sign convention below), explained variance, ratio and transform.

Sign convention (scikit-learn's ``svd_flip(u_based_decision=False)``): the entry of largest
absolute value of each component is positive (the first such entry on ties).

All D = 160 eigenpairs are kept, so that the variance and reconstruction error for any number
of components (up to D) can be analysed from one fit; ``n_components`` says how many the
transform uses. Whitened transform (``whiten=True``):

    y = (x - mean) @ components.T / sqrt(explained_variance)      (..., D) -> (..., k)
    x = (y * sqrt(explained_variance)) @ components + mean        (..., k) -> (..., D)
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from latent.arrays import readonly_float64 as _readonly
from latent.moments import Moments
from latent.npz import load_npz, save_npz

SCHEMA = "latent.pca/1"
NPZ_NAME = "pca.npz"
JSON_NAME = "pca.json"


@dataclass(frozen=True)
class PCAConfig:
    """``n_components`` used by the transform (the paper: 16) and whitening (the paper: on)."""

    n_components: int = 16
    whiten: bool = True

    def __post_init__(self) -> None:
        if self.n_components < 1:
            raise ValueError("n_components must be >= 1")


def flip_signs(components: np.ndarray) -> np.ndarray:
    """Make the largest-|.| entry of each row ``(k, D)`` positive (scikit-learn's convention)."""
    idx = np.argmax(np.abs(components), axis=1)
    signs = np.sign(components[np.arange(len(components)), idx])
    signs[signs == 0] = 1.0
    return components * signs[:, None]


@dataclass(frozen=True, eq=False)  # holds arrays: identity equality
class PCABasis:
    """A fitted PCA with every eigenpair kept.

    Attributes:
        mean: ``(D,)`` mean of the fitted rows.
        components_all: ``(D, D)`` unit eigenvectors as rows, by decreasing variance.
        explained_variance_all: ``(D,)`` eigenvalues of the ddof=1 covariance, decreasing, >= 0
            (those below ``D * eps * largest`` set to 0: the numerical rank).
        n_components: k, the number used by :meth:`transform` / :meth:`inverse_transform`.
        whiten: divide the projections by ``sqrt(explained_variance)``.
        n_samples: rows fitted.
    """

    mean: np.ndarray
    components_all: np.ndarray
    explained_variance_all: np.ndarray
    n_components: int
    whiten: bool
    n_samples: int

    def __post_init__(self) -> None:
        for name in ("mean", "components_all", "explained_variance_all"):
            object.__setattr__(self, name, _readonly(getattr(self, name)))
        d = self.mean.shape[0]
        if self.components_all.shape != (d, d) or self.explained_variance_all.shape != (d,):
            raise ValueError("inconsistent PCA array shapes")
        if not 1 <= self.n_components <= d:
            raise ValueError(f"n_components must be in [1, {d}], got {self.n_components}")
        if self.whiten and not (self.explained_variance_all[: self.n_components] > 0).all():
            raise ValueError(
                f"whitening needs {self.n_components} non-zero variances; the fitted data has rank "
                f"{int((self.explained_variance_all > 0).sum())}"
            )

    # ---- views -----------------------------------------------------------------------------
    @property
    def n_features(self) -> int:
        return int(self.mean.shape[0])

    @property
    def components(self) -> np.ndarray:
        """``(k, D)`` the components used."""
        return self.components_all[: self.n_components]

    @property
    def explained_variance(self) -> np.ndarray:
        """``(k,)``."""
        return self.explained_variance_all[: self.n_components]

    @property
    def total_variance(self) -> float:
        """Sum of all D variances (the trace of the covariance)."""
        return float(self.explained_variance_all.sum())

    @property
    def explained_variance_ratio(self) -> np.ndarray:
        """``(k,)`` per-component share of the total variance."""
        return self.explained_variance / self.total_variance

    @property
    def singular_values(self) -> np.ndarray:
        """``(k,)`` singular values of the centred data, ``sqrt(var * (n - 1))``."""
        return np.sqrt(self.explained_variance * (self.n_samples - 1))

    def cumulative_explained_variance_ratio(self, k: int) -> float:
        """Share of the total variance kept by the first ``k`` components, 0 <= k <= D."""
        if not 0 <= k <= self.n_features:
            raise ValueError(f"k must be in [0, {self.n_features}], got {k}")
        return float(self.explained_variance_all[:k].sum() / self.total_variance)

    def explained_variance_ratio_curve(self) -> np.ndarray:
        """``(D,)`` cumulative ratio for k = 1..D."""
        return np.cumsum(self.explained_variance_all) / self.total_variance

    def with_n_components(self, k: int, whiten: bool | None = None) -> PCABasis:
        """The same fit, using the first ``k`` components."""
        return PCABasis(
            self.mean,
            self.components_all,
            self.explained_variance_all,
            k,
            self.whiten if whiten is None else whiten,
            self.n_samples,
        )

    # ---- transform -------------------------------------------------------------------------
    def transform(self, x: np.ndarray) -> np.ndarray:
        """``(..., D) -> (..., k)`` in float64 (whitened if ``whiten``)."""
        x = np.asarray(x, dtype=np.float64)
        y = (x - self.mean) @ self.components.T
        if self.whiten:
            y = y / np.sqrt(self.explained_variance)
        return y

    def inverse_transform(self, y: np.ndarray) -> np.ndarray:
        """``(..., k) -> (..., D)`` in float64 (whitening undone first)."""
        y = np.asarray(y, dtype=np.float64)
        if self.whiten:
            y = y * np.sqrt(self.explained_variance)
        return y @ self.components + self.mean

    def reconstruct(self, x: np.ndarray) -> np.ndarray:
        """Projection of ``x (..., D)`` onto the first k components, ``(..., D)``."""
        return self.inverse_transform(self.transform(x))

    # ---- storage ---------------------------------------------------------------------------
    def to_arrays(self) -> dict[str, np.ndarray]:
        """Plain float64 arrays, as stored in ``pca.npz``."""
        return {
            "mean": np.asarray(self.mean),
            "components": np.asarray(self.components),
            "explained_variance": np.asarray(self.explained_variance),
            "explained_variance_ratio": np.asarray(self.explained_variance_ratio),
            "components_all": np.asarray(self.components_all),
            "explained_variance_all": np.asarray(self.explained_variance_all),
        }

    def metadata(self) -> dict[str, Any]:
        """JSON-able scalars, as stored in ``pca.json``."""
        return {
            "schema": SCHEMA,
            "n_components": self.n_components,
            "whiten": self.whiten,
            "n_samples": self.n_samples,
            "n_features": self.n_features,
            "total_variance": self.total_variance,
            "explained_variance_ratio_kept": self.cumulative_explained_variance_ratio(self.n_components),
            "solver": "eigh of the float64 ddof=1 covariance, streamed moments (Chan merge)",
            "sign_convention": "largest-|entry| of each component positive (sklearn svd_flip, v-based)",
            "dtype": "float64",
        }

    def save(self, directory: str | os.PathLike) -> list[Path]:
        """Write ``pca.npz`` (arrays) and ``pca.json`` (scalars) into ``directory``."""
        d = Path(directory)
        d.mkdir(parents=True, exist_ok=True)
        npz = save_npz(d / NPZ_NAME, self.to_arrays())
        js = d / JSON_NAME
        js.write_text(json.dumps(self.metadata(), indent=2) + "\n")
        return [npz, js]

    @classmethod
    def load(cls, directory: str | os.PathLike) -> PCABasis:
        """Read what :meth:`save` wrote (no pickle); checks the redundant arrays agree."""
        d = Path(directory)
        meta = json.loads((d / JSON_NAME).read_text())
        if meta.get("schema") != SCHEMA:
            raise ValueError(f"{d / JSON_NAME}: unsupported PCA schema {meta.get('schema')!r}")
        a = load_npz(d / NPZ_NAME, required=("mean", "components_all", "explained_variance_all"))
        basis = cls(
            a["mean"],
            a["components_all"],
            a["explained_variance_all"],
            int(meta["n_components"]),
            bool(meta["whiten"]),
            int(meta["n_samples"]),
        )
        for name in ("components", "explained_variance"):
            if name in a and not np.array_equal(a[name], getattr(basis, name)):
                raise ValueError(f"{d / NPZ_NAME}: {name!r} disagrees with the full eigenbasis")
        return basis


def pca_from_moments(moments: Moments, config: PCAConfig = PCAConfig()) -> PCABasis:
    """Eigendecomposition of the moments' ddof=1 covariance (float64)."""
    if moments.n < 2:
        raise ValueError(f"PCA needs at least 2 samples, got {moments.n}")
    cov = moments.covariance(ddof=1)
    eigval, eigvec = np.linalg.eigh(cov)
    eigval = eigval[::-1]  # eigh is ascending
    # Numerical rank: eigenvalues at the rounding level of the largest one are zero (this also
    # clips the slightly negative ones), so that whitening a rank-deficient fit is refused.
    eigval = np.where(eigval > eigval[0] * eigval.shape[0] * np.finfo(np.float64).eps, eigval, 0.0)
    components = flip_signs(eigvec[:, ::-1].T)
    return PCABasis(moments.mean, components, eigval, config.n_components, config.whiten, moments.n)


def fit_pca_array(x: np.ndarray, config: PCAConfig = PCAConfig()) -> PCABasis:
    """One-shot PCA of ``x (N, D)`` (same code path as the streamed fit)."""
    return pca_from_moments(Moments.of(x), config)
