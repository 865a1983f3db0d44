"""The report's own figures: matplotlib (Agg, no pyplot state) -> PNG data URIs.

Every figure is small (a few tens of KB) so that the page of a whole chain stays a few MB.
"""

from __future__ import annotations

import base64
import io
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

DPI = 72
MIME = {".png": "image/png", ".svg": "image/svg+xml", ".jpg": "image/jpeg",
        ".jpeg": "image/jpeg", ".gif": "image/gif", ".webp": "image/webp"}


def data_uri(data: bytes, mime: str = "image/png") -> str:
    return f"data:{mime};base64,{base64.b64encode(data).decode('ascii')}"


def file_uri(path: Path) -> str:
    """An image file of an artifact as a data URI (so the page needs no other file)."""
    return data_uri(path.read_bytes(), MIME[path.suffix.lower()])


def _figure(width: float, height: float) -> Figure:
    fig = Figure(figsize=(width, height))
    FigureCanvasAgg(fig)
    return fig


def to_uri(fig: Figure, dpi: int = DPI, tight: bool = True) -> str:
    """PNG data URI; ``tight=False`` keeps the figure's own margins (tight_layout costs
    about as much as drawing)."""
    buf = io.BytesIO()
    if tight:
        fig.tight_layout()
    fig.savefig(buf, format="png", dpi=dpi)
    return data_uri(buf.getvalue())


def stacked_bars(categories: Sequence[str], parts: Mapping[str, Sequence[int]],
                 xlabel: str) -> str:
    """Horizontal stacked bars: one bar per category, one segment per part (e.g. per split:
    kept and each rejection reason)."""
    fig = _figure(7.0, 0.6 + 0.45 * max(len(categories), 1))
    ax = fig.add_subplot(1, 1, 1)
    left = np.zeros(len(categories))
    for name, values in parts.items():
        v = np.asarray(values, dtype=float)
        ax.barh(list(categories), v, left=left, label=name)
        left += v
    ax.set_xlabel(xlabel)
    ax.invert_yaxis()
    ax.legend(fontsize=7, loc="lower right", framealpha=0.8)
    return to_uri(fig)


def histogram(groups: Mapping[str, np.ndarray], xlabel: str, bins: int | np.ndarray = 30,
              integer: bool = False) -> str:
    """Overlaid step histograms of one quantity, one per group (NaN dropped)."""
    fig = _figure(4.6, 3.0)
    ax = fig.add_subplot(1, 1, 1)
    finite = [np.asarray(v, float)[np.isfinite(np.asarray(v, float))] for v in groups.values()]
    every = np.concatenate(finite) if finite else np.zeros(0)
    if integer and every.size:
        bins = np.arange(every.min() - 0.5, every.max() + 1.5)
    elif every.size:
        bins = np.histogram_bin_edges(every, bins=bins)
    for name, v in zip(groups, finite):
        if v.size:
            ax.hist(v, bins=bins, histtype="step", lw=1.4, label=f"{name} ({v.size})")
    ax.set_xlabel(xlabel)
    ax.set_ylabel("count")
    if len(groups) > 1:
        ax.legend(fontsize=7)
    ax.grid(True, lw=0.3, alpha=0.5)
    return to_uri(fig)


def training_curves(curves: Mapping[str, Sequence[Mapping[str, float]]]) -> str:
    """Training loss (lines) and validation loss (markers) per model against the step."""
    fig = _figure(7.0, 3.4)
    ax = fig.add_subplot(1, 1, 1)
    for i, (name, rows) in enumerate(curves.items()):
        color = f"C{i}"
        steps = [r["step"] for r in rows if r.get("loss") is not None]
        ax.plot(steps, [r["loss"] for r in rows if r.get("loss") is not None], color=color,
                lw=1.2, label=f"{name}: training")
        val = [(r["step"], r["val_loss"]) for r in rows if r.get("val_loss") is not None]
        if val:
            ax.plot(*zip(*val), "o--", color=color, ms=4, lw=0.8, label=f"{name}: validation")
    ax.set_xlabel("step")
    ax.set_ylabel("loss")
    ax.set_yscale("log")
    ax.grid(True, which="both", lw=0.3, alpha=0.5)
    ax.legend(fontsize=7)
    return to_uri(fig)


def sample_figure(sample: Mapping[str, np.ndarray], title: str) -> str:
    """One sample in the ego frame (features.plot.draw_sample), gallery-sized."""
    from features.plot import draw_sample

    fig = _figure(5.2, 4.8)
    ax = fig.add_subplot(1, 1, 1)
    draw_sample(ax, sample, title)
    legend = ax.get_legend()
    if legend is not None:
        legend.remove()  # one legend for the whole gallery, in the page
    ax.title.set_fontsize(8)
    fig.subplots_adjust(left=0.13, right=0.97, bottom=0.1, top=0.9)
    return to_uri(fig, dpi=72, tight=False)
