"""The simulate stage's figures (matplotlib, Agg, no pyplot state), from its metrics and
rollouts tables and the scored store's map and logged agents.

- ``rollouts.png``: `figure_scenes` scenes, one panel each, in the scene frame (the start
  sample's ego frame): lanes (thin grey), road edges (black), the other agents' logged
  positions (light dots), the logged ego future (dashed), each planner's closed-loop rollout
  with its ego box at the last step.
- ``rollout.gif`` (with `animation`): the first of those scenes step by step (10 Hz): every
  planner's ego box and trail, the logged agents' boxes.
- ``metric_distributions.png``: per planner, box plots of progress, log ADE and the
  composite score over the rollouts, and the collision, off-road and uncomfortable rates.

Every figure uses the main runs with non-reactive agents (``agents == "log"``, or the first
agents mode without one) at R = `replan_every`, and only rollouts that ran (status "ok").
Scenes are chosen deterministically: most planners that ran first, then the largest spread
of log ADE across planners (where they differ most), then store order.
"""

from __future__ import annotations

import io
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl
import zarr
from matplotlib.animation import PillowWriter
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import LineCollection
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Polygon

from features.config import FUTURE_STEPS, STEP_S
from pipelines.simulation.runs import SimRun

OK = "ok"
SCENE_ARRAYS = ("eval_lanes", "eval_lanes_valid", "eval_road_edges", "eval_road_edges_valid",
                "eval_agents_future", "eval_agents_future_heading",
                "eval_agents_future_valid", "agents", "agents_valid", "eval_ego_size",
                "future", "future_valid")
DISTRIBUTIONS = (("progress", "progress ratio"), ("ade", "log ADE (m)"),
                 ("score", "composite score"))
RATES = (("collision", "collision"), ("offroad", "off-road"),
         ("uncomfortable", "uncomfortable"))
MARGIN_M = 10.0
GIF_DPI = 60
GIF_FPS = 10


def _figure(width: float, height: float) -> Figure:
    fig = Figure(figsize=(width, height))
    FigureCanvasAgg(fig)
    return fig


def main_runs(metrics: pl.DataFrame, config: Mapping[str, Any]) -> pl.DataFrame:
    """The rows of the main non-reactive runs at R = replan_every that ran, run order kept."""
    modes = list(config.get("agents", ["log"]))
    mode = "log" if "log" in modes else modes[0]
    return metrics.filter((pl.col("agents") == mode)
                          & (pl.col("replan_every") == config["replan_every"])
                          & (pl.col("status") == OK))


def run_labels(rows: pl.DataFrame) -> dict[str, str]:
    """{run key: label} in the order the runs first appear."""
    first = rows.unique("run", maintain_order=True)
    return {r["run"]: SimRun(r["planner"], r["select"], r["agents"], r["replan_every"],
                             bool(r.get("safety_stop", False))).label
            for r in first.iter_rows(named=True)}


def choose_scenes(rows: pl.DataFrame, n: int) -> list[int]:
    """n sample indices: most runs that ran, then the widest log-ADE spread, then store order."""
    if rows.is_empty() or n <= 0:
        return []
    per = (rows.group_by("sample_index")
           .agg(pl.len().alias("runs"),
                (pl.col("ade").max() - pl.col("ade").min()).fill_nan(0.0).alias("spread"))
           .with_columns(pl.col("spread").fill_null(0.0))
           .sort(["runs", "spread", "sample_index"], descending=[True, True, False]))
    return [int(i) for i in per["sample_index"].head(n)]


def read_scenes(group: str, indices: Sequence[int]) -> dict[int, dict[str, np.ndarray]]:
    """{sample index: {array: its value}} from the features store split `group`."""
    g = zarr.open_group(group, mode="r")
    return {i: {name: np.asarray(g[name][i]) for name in SCENE_ARRAYS} for i in indices}


def rollout_tracks(rollouts: pl.DataFrame, rows: pl.DataFrame, index: int,
                   runs: Sequence[str]) -> dict[str, np.ndarray]:
    """{run key: (80, 4) x, y, heading, speed} of the sample's rollouts that ran."""
    sid = rows.filter(pl.col("sample_index") == index)["sample_id"]
    if sid.is_empty():
        return {}
    mine = rollouts.filter(pl.col("sample_id") == sid[0]).sort("step")
    out = {}
    for run in runs:
        r = mine.filter(pl.col("run") == run)
        if r.height and rows.filter((pl.col("sample_index") == index)
                                    & (pl.col("run") == run)).height:
            out[run] = r.select("x", "y", "heading", "speed").to_numpy()
    return out


def _box(x: float, y: float, heading: float, length: float, width: float) -> np.ndarray:
    """(4, 2) corners of an oriented box."""
    c, s = np.cos(heading), np.sin(heading)
    local = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]]) * [length / 2, width / 2]
    return local @ np.array([[c, s], [-s, c]]) + [x, y]


def _draw_map(ax: Any, scene: Mapping[str, np.ndarray]) -> None:
    lanes = scene["eval_lanes"][scene["eval_lanes_valid"].astype(bool)]
    edges = scene["eval_road_edges"][scene["eval_road_edges_valid"].astype(bool)]
    ax.add_collection(LineCollection(list(lanes), colors="0.75", linewidths=0.5, zorder=1))
    ax.add_collection(LineCollection(list(edges), colors="black", linewidths=0.9, zorder=1))


def _limits(ax: Any, points: np.ndarray) -> None:
    lo, hi = points.min(axis=0) - MARGIN_M, points.max(axis=0) + MARGIN_M
    half = max(hi - lo) / 2  # a square view: equal aspect without empty bands
    mid = (lo + hi) / 2
    ax.set_xlim(mid[0] - half, mid[0] + half)
    ax.set_ylim(mid[1] - half, mid[1] + half)
    ax.set_aspect("equal")


def _extent(scene: Mapping[str, np.ndarray], tracks: Mapping[str, np.ndarray]) -> np.ndarray:
    fv = scene["future_valid"].astype(bool)
    parts = [np.zeros((1, 2)), scene["future"][fv], *(t[:, :2] for t in tracks.values())]
    return np.concatenate(parts)


def _rollout_panel(ax: Any, scene: Mapping[str, np.ndarray], tracks: Mapping[str, np.ndarray],
                   colours: Mapping[str, str], title: str) -> None:
    _draw_map(ax, scene)
    av = scene["eval_agents_future_valid"].astype(bool)
    pts = scene["eval_agents_future"][av]
    ax.scatter(pts[:, 0], pts[:, 1], s=1.5, color="tab:purple", alpha=0.3, lw=0, zorder=2)
    fv = scene["future_valid"].astype(bool)
    fut = scene["future"][fv]
    ax.plot(fut[:, 0], fut[:, 1], color="black", ls="--", lw=1.4, zorder=4)
    length, width = (float(v) for v in scene["eval_ego_size"])
    for run, t in tracks.items():
        ax.plot(t[:, 0], t[:, 1], color=colours[run], lw=1.2, zorder=5)
        ax.add_patch(Polygon(_box(*t[-1, :3], length, width), closed=True, fc=colours[run],
                             ec="black", lw=0.5, alpha=0.8, zorder=6))
    _limits(ax, _extent(scene, tracks))
    ax.set_title(title, fontsize=8)
    ax.tick_params(labelsize=7)
    ax.grid(True, lw=0.3, alpha=0.4)


def _legend_handles(labels: Mapping[str, str], colours: Mapping[str, str]) -> list[Line2D]:
    return [Line2D([], [], color="black", ls="--", label="logged ego"),
            Line2D([], [], color="tab:purple", marker=".", ls="", alpha=0.5,
                   label="agents (logged)"),
            *(Line2D([], [], color=colours[r], label=lab) for r, lab in labels.items())]


def rollouts_figure(scenes: Mapping[int, Mapping[str, np.ndarray]],
                    tracks: Mapping[int, Mapping[str, np.ndarray]], labels: Mapping[str, str],
                    titles: Mapping[int, str]) -> Figure:
    """One panel per scene (at most 3 a row); tracks[i]: {run key: (80, 4)}."""
    colours = {r: f"C{i % 10}" for i, r in enumerate(labels)}
    n = max(len(scenes), 1)
    cols = min(n, 3)
    rows = -(-n // cols)
    fig = _figure(4.2 * cols, 4.0 * rows + 0.6)
    for k, (i, scene) in enumerate(scenes.items()):
        ax = fig.add_subplot(rows, cols, k + 1)
        _rollout_panel(ax, scene, tracks[i], colours, titles[i])
        ax.set_xlabel("x (m)", fontsize=7)
        if k % cols == 0:
            ax.set_ylabel("y (m)", fontsize=7)
    fig.legend(handles=_legend_handles(labels, colours), loc="lower center",
               ncol=min(len(labels) + 2, 4), fontsize=7, frameon=False)
    fig.tight_layout(rect=(0, 0.6 / (4.0 * rows + 0.6) + 0.04, 1, 1))
    return fig


def animate_rollout(path: Path, scene: Mapping[str, np.ndarray],
                    tracks: Mapping[str, np.ndarray], labels: Mapping[str, str],
                    title: str) -> Path:
    """A GIF, one frame per simulated step (10 fps: real time)."""
    colours = {r: f"C{i % 10}" for i, r in enumerate(labels)}
    fig = _figure(4.6, 4.6)
    ax = fig.add_subplot(1, 1, 1)
    _draw_map(ax, scene)
    fv = scene["future_valid"].astype(bool)
    ax.plot(scene["future"][fv, 0], scene["future"][fv, 1], color="black", ls="--", lw=1,
            zorder=3)
    _limits(ax, _extent(scene, tracks))
    ax.tick_params(labelsize=6)
    shown = ("logged ego", *(labels[r] for r in tracks))
    ax.legend(handles=[h for h in _legend_handles(labels, colours) if h.get_label() in shown],
              loc="upper left", fontsize=6, framealpha=0.8)
    fig.subplots_adjust(left=0.1, right=0.98, bottom=0.07, top=0.93)
    _freeze_background(fig, ax)
    length, width = (float(v) for v in scene["eval_ego_size"])
    hidden = np.zeros((4, 2))
    agents = [ax.add_patch(Polygon(hidden, closed=True, fc="tab:purple", ec="indigo",
                                   alpha=0.5, lw=0.5, zorder=4))
              for _ in range(len(scene["agents"]))]
    egos = {r: ax.add_patch(Polygon(hidden, closed=True, fc=colours[r], ec="black", lw=0.5,
                                    alpha=0.85, zorder=6)) for r in tracks}
    trails = {r: ax.plot([], [], color=colours[r], lw=1.0, zorder=5)[0] for r in tracks}
    clock = ax.set_title("", fontsize=7)
    xy, hd = scene["eval_agents_future"], scene["eval_agents_future_heading"]
    av = scene["eval_agents_future_valid"].astype(bool)
    size = np.maximum(scene["agents"][:, 6:8], 0.3)
    writer = PillowWriter(fps=GIF_FPS)
    with writer.saving(fig, str(path), dpi=GIF_DPI):
        for t in range(FUTURE_STEPS):
            for a, patch in enumerate(agents):
                patch.set_visible(bool(av[a, t]))
                if av[a, t]:
                    patch.set_xy(_box(*xy[a, t], hd[a, t], *size[a]))
            for r, s in tracks.items():
                egos[r].set_xy(_box(*s[t, :3], length, width))
                trails[r].set_data(s[:t + 1, 0], s[:t + 1, 1])
            clock.set_text(f"{title}  t = {(t + 1) * STEP_S:.1f} s")
            writer.grab_frame()
    return path


def _freeze_background(fig: Figure, ax: Any) -> None:
    """Render what the axes hold so far (map, logged path, ticks, legend) once, at the GIF's
    dpi, and show it as a figure image behind the axes from then on: PillowWriter redraws
    the whole figure per frame, and the text alone made a frame ~4x slower."""
    ax.set_autoscale_on(False)
    buffer = io.BytesIO()
    fig.savefig(buffer, format="rgba", dpi=GIF_DPI)
    w, h = (int(round(v * GIF_DPI)) for v in fig.get_size_inches())
    background = np.frombuffer(buffer.getvalue(), np.uint8).reshape(h, w, 4)
    for child in (*ax.collections, *ax.lines, *ax.patches, ax.get_legend()):
        if child is not None:
            child.set_visible(False)
    ax.axis("off")
    ax.patch.set_visible(False)
    fig.figimage(background, zorder=-1)  # behind the axes


def plot_distributions(path: Path, rows: pl.DataFrame, labels: Mapping[str, str]) -> Path:
    """Box plots (with the rollouts as dots) of DISTRIBUTIONS and bars of RATES per run."""
    runs = list(labels)
    names = [labels[r] for r in runs]
    fig = _figure(4.0 * (len(DISTRIBUTIONS) + 1), max(2.4, 0.9 + 0.42 * len(runs)))
    for j, (col, title) in enumerate(DISTRIBUTIONS):
        ax = fig.add_subplot(1, len(DISTRIBUTIONS) + 1, j + 1)
        values = [_finite(rows, r, col) for r in runs]
        ax.boxplot([v if v.size else np.array([np.nan]) for v in values],
                   orientation="horizontal", widths=0.6, showfliers=False,
                   medianprops={"color": "black"})
        for k, v in enumerate(values):
            jitter = (np.arange(v.size) % 5 - 2) * 0.06
            ax.scatter(v, np.full(v.size, k + 1.0) + jitter, s=6, color=f"C{k % 10}",
                       alpha=0.7, zorder=3)
        ax.set_yticks(range(1, len(runs) + 1), names if j == 0 else [""] * len(runs),
                      fontsize=7)
        ax.invert_yaxis()
        if col == "ade" and any(v.size and v.max() > 20 * max(np.median(v), 1e-3)
                                for v in values):
            ax.set_xscale("symlog", linthresh=0.1)
        ax.set_title(title, fontsize=8)
        ax.tick_params(axis="x", labelsize=7)
        ax.grid(True, axis="x", lw=0.3, alpha=0.5)
    ax = fig.add_subplot(1, len(DISTRIBUTIONS) + 1, len(DISTRIBUTIONS) + 1)
    pos = np.arange(len(runs))
    h = 0.8 / len(RATES)
    for k, (col, title) in enumerate(RATES):
        rates = [float(_finite(rows, r, col).mean()) if _finite(rows, r, col).size else 0.0
                 for r in runs]
        ax.barh(pos + (k - (len(RATES) - 1) / 2) * h, rates, height=h, label=title)
    ax.set_yticks(pos, [""] * len(runs))
    ax.invert_yaxis()
    ax.set_xlim(0, 1)
    ax.set_title("rate over the rollouts", fontsize=8)
    ax.tick_params(axis="x", labelsize=7)
    ax.legend(fontsize=6, loc="lower right", framealpha=0.8)
    ax.grid(True, axis="x", lw=0.3, alpha=0.5)
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    return path


def _finite(rows: pl.DataFrame, run: str, col: str) -> np.ndarray:
    if col not in rows.columns:
        return np.zeros(0)
    v = rows.filter(pl.col("run") == run)[col].cast(pl.Float64).to_numpy()
    return v[np.isfinite(v)]


def write_figures(out: Path, metrics: pl.DataFrame, rollouts: pl.DataFrame, group: str,
                  config: dict) -> list[str]:
    """rollouts.png, rollout.gif (with config["animation"]) and metric_distributions.png
    into `out`; their names (none when no main non-reactive rollout ran)."""
    rows = main_runs(metrics, config)
    if rows.is_empty() or rollouts.is_empty():
        return []
    labels = run_labels(rows)
    picks = choose_scenes(rows, int(config.get("figure_scenes", 3)))
    scenes = read_scenes(group, picks)
    tracks = {i: rollout_tracks(rollouts, rows, i, list(labels)) for i in picks}
    ids = dict(rows.select("sample_index", "sample_id").unique().iter_rows())
    titles = {i: f"#{i}: {ids[i]}" for i in picks}
    rollouts_figure(scenes, tracks, labels, titles).savefig(out / "rollouts.png", dpi=80)
    written = [out / "rollouts.png"]
    if config.get("animation", False) and picks:
        first = picks[0]
        written.append(animate_rollout(out / "rollout.gif", scenes[first], tracks[first],
                                       labels, titles[first]))
    written.append(plot_distributions(out / "metric_distributions.png", rows, labels))
    return [p.name for p in written]
