"""PNG figures of samples in the ego frame (matplotlib, Agg; no pyplot state).

Each figure shows the map polylines (lanes grey, lanes with a signal state coloured by it:
red stop, amber caution, green go, blue unknown; road lines dashed; road edges black;
polygons purple; stop signs red octagons), the agents as oriented boxes (vehicles blue,
parked vehicles grey and hatched, pedestrians orange, cyclists/other green) with a short
velocity arrow, the ego at the origin (a nominal 4.8 m x 2.0 m box: the sample does not store
the ego's size), its history (red), its future (black line; valid steps filled dots,
interpolated ones hollow), the route goals (magenta stars) and the endpoint goal (a large
star). The title gives the maneuver class, speed, path length and heading change.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Patch, Polygon

from features.schema import AGENT_CHANNELS, MAP_CHANNELS
from features.summary import sample_summary

EGO_BOX_M = (4.8, 2.0)
_C = {name: i for i, name in enumerate(MAP_CHANNELS)}
_A = {name: i for i, name in enumerate(AGENT_CHANNELS)}


def _box(x: float, y: float, c: float, s: float, length: float, width: float) -> np.ndarray:
    """(4, 2) corners of an oriented box."""
    hl, hw = length / 2.0, width / 2.0
    local = np.array([[hl, hw], [-hl, hw], [-hl, -hw], [hl, -hw]])
    rot = np.array([[c, -s], [s, c]])
    return local @ rot.T + np.array([x, y])


def _polyline_style(p: np.ndarray) -> dict[str, Any]:
    if p[_C["has_signal"]] > 0.5:
        color = ("tab:red" if p[_C["signal_stop"]] > 0.5 else
                 "orange" if p[_C["signal_caution"]] > 0.5 else
                 "tab:green" if p[_C["signal_go"]] > 0.5 else "tab:blue")
        return {"color": color, "lw": 2.0, "zorder": 2}
    if p[_C["is_road_line"]] > 0.5:
        return {"color": "0.45", "lw": 0.8, "ls": "--", "zorder": 1}
    if p[_C["is_road_edge"]] > 0.5:
        return {"color": "black", "lw": 1.2, "zorder": 1}
    if max(p[_C["is_crosswalk"]], p[_C["is_speed_bump"]], p[_C["is_driveway"]]) > 0.5:
        return {"color": "tab:purple", "lw": 1.0, "zorder": 1}
    return {"color": "0.7", "lw": 1.0, "zorder": 1}


def draw_sample(ax: Any, sample: Mapping[str, Any], title: str | None = None) -> None:
    """Draw one sample on a matplotlib Axes."""
    a = {k: np.asarray(v) for k, v in sample.items()}
    summary = sample_summary(a)
    for poly, ok in zip(a["map"], a["map_valid"]):
        if not ok:
            continue
        p0 = poly[0]
        if p0[_C["is_stop_sign"]] > 0.5:
            ax.plot(p0[0], p0[1], marker="8", color="tab:red", ms=7, zorder=2)
            continue
        ax.plot(poly[:, 0], poly[:, 1], **_polyline_style(p0))
        if p0[_C["is_lane"]] > 0.5:  # direction tick at the middle point
            m = poly[len(poly) // 2]
            ax.annotate("", xy=(m[0] + m[2], m[1] + m[3]), xytext=(m[0], m[1]),
                        arrowprops={"arrowstyle": "->", "color": "0.6", "lw": 0.8}, zorder=1)

    for ag, ok in zip(a["agents"], a["agents_valid"]):
        if not ok:
            continue
        parked = ag[_A["is_parked"]] > 0.5
        if ag[_A["is_vehicle"]] > 0.5:
            style = ({"fc": "0.75", "ec": "0.3", "hatch": "////"} if parked
                     else {"fc": "tab:blue", "ec": "navy", "alpha": 0.6})
        elif ag[_A["is_pedestrian"]] > 0.5:
            style = {"fc": "orange", "ec": "darkorange"}
        else:
            style = {"fc": "tab:green", "ec": "darkgreen", "alpha": 0.7}
        length, width = max(float(ag[_A["length"]]), 0.3), max(float(ag[_A["width"]]), 0.3)
        ax.add_patch(Polygon(_box(ag[0], ag[1], ag[_A["cos_yaw"]], ag[_A["sin_yaw"]], length,
                                  width), closed=True, lw=0.8, zorder=4, **style))
        if np.hypot(ag[2], ag[3]) > 0.5:
            ax.arrow(ag[0], ag[1], ag[2] * 0.5, ag[3] * 0.5, width=0.08, color="navy",
                     length_includes_head=True, head_width=0.8, zorder=5)

    ax.add_patch(Polygon(_box(0.0, 0.0, 1.0, 0.0, *EGO_BOX_M), closed=True, fc="tab:red",
                         ec="darkred", zorder=6))
    hv = a["ego_history_valid"].astype(bool)
    h = a["ego_history"][hv]
    ax.plot(h[:, 0], h[:, 1], "-o", color="tab:red", ms=2.5, lw=1.2, zorder=7)
    fv = a["future_valid"].astype(bool)
    last = int(np.flatnonzero(fv)[-1]) if fv.any() else -1
    f = a["future"]
    if last >= 0:
        path = np.concatenate([np.zeros((1, 2)), f[:last + 1]])
        ax.plot(path[:, 0], path[:, 1], "-", color="black", lw=1.2, zorder=7)
        ax.plot(f[fv, 0], f[fv, 1], "o", color="black", ms=2.5, zorder=8)
        gap = ~fv[:last + 1]
        ax.plot(f[:last + 1][gap, 0], f[:last + 1][gap, 1], "o", mfc="white", mec="black",
                ms=4, zorder=8)
    gr = a["goal_route"][a["goal_route_valid"].astype(bool)]
    ax.plot(gr[:, 0], gr[:, 1], "*", color="magenta", ms=11, mec="k", mew=0.5, zorder=9)
    if bool(a["goal_endpoint_valid"]):
        ge = a["goal_endpoint"]
        ax.plot(ge[0], ge[1], "*", color="magenta", ms=18, mec="k", mew=0.8, zorder=9)

    xs = [-20.0, 85.0] + list(f[:last + 1, 0]) + list(gr[:, 0])
    ys = [-35.0, 35.0] + list(f[:last + 1, 1]) + list(gr[:, 1])
    ax.set_xlim(min(xs) - 5, max(xs) + 5)
    ax.set_ylim(min(ys) - 5, max(ys) + 5)
    ax.set_aspect("equal")
    ax.grid(True, lw=0.3, alpha=0.5)
    ax.set_xlabel("x (m, ego heading)")
    ax.set_ylabel("y (m, left)")
    head = (f"{summary['maneuver']}: v={summary['ego_speed_mps']:.1f} m/s, "
            f"path {summary['future_path_length_m']:.1f} m, "
            f"dh {np.degrees(summary['heading_change_rad']):.0f} deg, "
            f"{summary['num_agents']} agents ({summary['num_parked']} parked)")
    ax.set_title(f"{title}\n{head}" if title else head, fontsize=9)
    ax.legend(handles=[
        Patch(fc="tab:blue", ec="navy", alpha=0.6, label="vehicle"),
        Patch(fc="0.75", ec="0.3", hatch="////", label="parked vehicle"),
        Patch(fc="orange", label="pedestrian"),
        Patch(fc="tab:green", alpha=0.7, label="cyclist / other"),
        Line2D([], [], color="tab:red", marker="o", ms=3, label="ego history"),
        Line2D([], [], color="black", marker="o", ms=3, label="future (hollow: filled gap)"),
        Line2D([], [], color="magenta", marker="*", ls="", ms=9, label="goals"),
    ], loc="upper left", fontsize=7, framealpha=0.8)


def plot_samples(samples: Sequence[Mapping[str, Any]], out_dir: str | Path,
                 titles: Sequence[str] | None = None, prefix: str = "sample",
                 dpi: int = 110) -> list[Path]:
    """Write one PNG per sample to out_dir (created): ``{prefix}_{i:03d}.png``.

    Args:
        samples: dicts of sample arrays (numpy arrays or tensors), as from extract_sample or
            the Dataset.
        out_dir: folder for the figures.
        titles: optional first title line per sample (e.g. the scenario id and ego id).
    Returns:
        The written paths, in sample order.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for i, sample in enumerate(samples):
        fig = Figure(figsize=(8, 7))
        FigureCanvasAgg(fig)
        ax = fig.add_subplot(1, 1, 1)
        draw_sample(ax, sample, titles[i] if titles is not None else None)
        fig.tight_layout()
        path = out / f"{prefix}_{i:03d}.png"
        fig.savefig(path, dpi=dpi)
        paths.append(path)
    return paths
