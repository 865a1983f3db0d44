"""PNG figures of the latent analysis (matplotlib, Agg; no pyplot global state).

- :func:`plot_reconstruction`: explained variance and metre-space error against k (the
  paper's Figure 2).
- :func:`plot_latent_anatomy`: a straight and a turning trajectory beside the bar charts of
  their latent weights, and the mean trajectory +- 2 sigma along each of the first components
  (the paper's Figure 3).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from latent.analysis import ReconstructionRecord
from latent.arrays import check_future, complete_rows, unflatten
from latent.codec import TrajectoryCodec


def _save(fig: Figure, path: str | os.PathLike, dpi: int) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    FigureCanvasAgg(fig)
    fig.savefig(path, dpi=dpi, format="png", metadata={"Software": None})
    return path


def plot_reconstruction(
    records: Sequence[ReconstructionRecord], path: str | os.PathLike, mark_k: int = 16, dpi: int = 120
) -> Path:
    """Unexplained variance (log) and mean / max error in metres (log) against k; returns ``path``."""
    ks = np.array([r.n_components for r in records])
    unexplained = np.array([max(1.0 - r.explained_variance_ratio, 1e-16) for r in records])
    mean_err = np.array([r.mean_error_m for r in records])
    max_err = np.array([r.max_error_m for r in records])
    fig = Figure(figsize=(10, 4), layout="constrained")
    ax1, ax2 = fig.subplots(1, 2)
    ax1.semilogy(ks, unexplained, "o-", color="C0")
    ax1.set_xlabel("number of PCA components k")
    ax1.set_ylabel("1 - explained variance ratio")
    ax1.set_title("variance not explained")
    ax2.semilogy(ks, mean_err, "o-", color="C1", label="mean")
    ax2.semilogy(ks, max_err, "s--", color="C3", label="max")
    ax2.set_xlabel("number of PCA components k")
    ax2.set_ylabel("waypoint reconstruction error (m)")
    ax2.set_title("reconstruction error in metres (valid waypoints)")
    ax2.legend()
    for ax in (ax1, ax2):
        ax.grid(True, which="both", alpha=0.3)
        if mark_k in ks:
            ax.axvline(mark_k, color="grey", lw=0.8, ls=":")
    if mark_k in ks:
        r = records[int(np.flatnonzero(ks == mark_k)[0])]
        ax1.annotate(f"k={mark_k}: {100 * r.explained_variance_ratio:.4f}%", (mark_k, unexplained[ks == mark_k][0]),
                     textcoords="offset points", xytext=(5, 8))
        ax2.annotate(f"k={mark_k}: {r.mean_error_m:.3f} m", (mark_k, r.mean_error_m),
                     textcoords="offset points", xytext=(5, 8))
    return _save(fig, path, dpi)


def select_straight_and_turning(
    future: np.ndarray, future_valid: np.ndarray | None = None, min_length_m: float = 20.0
) -> tuple[int, int]:
    """Indices of a straight and a turning sample among the complete ones of ``future (N, 80, 2)``.

    Candidates: complete samples with a path of at least ``min_length_m`` (else any moving
    complete sample). Straight: the smallest ``max |y| / path length``. Turning: the final
    heading (direction of the chord over the last second, which must be >= 2 m long, so that
    jitter of a stopping car does not count) closest to 90 degrees left or right.
    """
    future, valid = check_future(future, future_valid)
    seg = np.diff(future, axis=1, prepend=np.zeros_like(future[:, :1]))
    length = np.linalg.norm(seg, axis=-1).sum(axis=1)
    complete = complete_rows(valid)
    candidates = complete & (length >= min_length_m)
    if not candidates.any():
        candidates = complete & (length > 0)
    if not candidates.any():
        raise ValueError("no complete, moving sample to pick from")
    idx = np.flatnonzero(candidates)
    lateral = np.abs(future[idx, :, 1]).max(axis=1) / length[idx]
    chord = future[idx, -1] - future[idx, -11]
    heading = np.abs(np.arctan2(chord[:, 1], chord[:, 0]))
    off_ninety = np.where(np.linalg.norm(chord, axis=-1) >= 2.0, np.abs(heading - np.pi / 2), np.inf)
    return int(idx[np.argmin(lateral)]), int(idx[np.argmin(off_ninety)])


def plot_latent_anatomy(
    codec: TrajectoryCodec,
    future: np.ndarray,
    path: str | os.PathLike,
    future_valid: np.ndarray | None = None,
    indices: tuple[int, int] | None = None,
    n_modes: int = 6,
    dpi: int = 120,
) -> Path:
    """The latent-anatomy figure; returns ``path``.

    Args:
        codec: the fitted codec (its z_norm weights are shown, in [-1, 1] on training data).
        future: ``(N, 80, 2)`` metres to pick the two examples from (or index with ``indices``:
            ``(straight, turning)``).
        n_modes: how many leading components to show as mean +- 2 sigma (<= k).
    """
    n_modes = min(n_modes, codec.n_components)
    if indices is None:
        indices = select_straight_and_turning(future, future_valid)
    examples = [("straight", np.asarray(future[indices[0]], dtype=np.float64)),
                ("turning", np.asarray(future[indices[1]], dtype=np.float64))]
    n_mode_rows = -(-n_modes // 3)
    fig = Figure(figsize=(12, 3.2 * (2 + n_mode_rows)), layout="constrained")
    gs = fig.add_gridspec(2 + n_mode_rows, 6)
    k = codec.n_components
    for row, (name, traj) in enumerate(examples):
        z = codec.encode(traj)
        rec = codec.decode(z)
        ax = fig.add_subplot(gs[row, 0:3])
        ax.plot(traj[:, 0], traj[:, 1], "k.-", ms=3, lw=1, label="ground truth")
        ax.plot(rec[:, 0], rec[:, 1], "-", color="C1", lw=1.5, label=f"decoded (k={k})")
        ax.plot([0.0], [0.0], "k^", ms=8)
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        err = np.linalg.norm(rec - traj, axis=-1).mean()
        ax.set_title(f"{name} trajectory (sample {indices[row]}), mean error {err:.3f} m")
        ax.legend(loc="best", fontsize=8)
        ax.grid(alpha=0.3)
        axb = fig.add_subplot(gs[row, 3:6])
        axb.bar(np.arange(1, k + 1), z, color=np.where(z >= 0, "C0", "C3"))
        axb.set_ylim(-1.1, 1.1)
        axb.axhline(0.0, color="k", lw=0.6)
        axb.set_xticks(np.arange(1, k + 1))
        axb.set_xlabel("latent component")
        axb.set_ylabel("z_norm")
        axb.set_title(f"{name}: latent weights")
    pca, iso = codec.pca, codec.isotropic
    mean = unflatten(iso.denormalise(pca.mean))
    for i in range(n_modes):
        ax = fig.add_subplot(gs[2 + i // 3, 2 * (i % 3) : 2 * (i % 3) + 2])
        step = 2.0 * np.sqrt(pca.explained_variance_all[i]) * pca.components_all[i]
        # Markers every second show the speed profile of the longitudinal modes.
        for sgn, colour, label in ((1.0, "C0", "+2 sigma"), (-1.0, "C3", "-2 sigma")):
            t = unflatten(iso.denormalise(pca.mean + sgn * step))
            ax.plot(t[:, 0], t[:, 1], "-", color=colour, lw=2.5, alpha=0.8, label=label)
            ax.plot(t[9::10, 0], t[9::10, 1], "o", color=colour, ms=4)
        ax.plot(mean[:, 0], mean[:, 1], "k--", lw=1, label="mean")
        ax.plot(mean[9::10, 0], mean[9::10, 1], "k|", ms=8)
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_title(f"component {i + 1} ({100 * pca.explained_variance_all[i] / pca.total_variance:.2f}% var)")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.grid(alpha=0.3)
        if i == 0:
            ax.legend(fontsize=8)
    return _save(fig, path, dpi)
