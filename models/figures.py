"""Evaluation figures (PNG): the goal fan-out, the sampler sweep, the error by maneuver, the
guidance trade-off."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np


def _plt():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def plot_fanout(scenes: Sequence[Mapping[str, np.ndarray]], panels: Sequence[str],
                samples: Mapping[tuple[int, str], np.ndarray], titles: Sequence[str],
                out: Path, agents: bool = False) -> Path:
    """One row per scene, one column per panel (e.g. no goal / endpoint / route).

    scenes[i]: one sample's arrays (map (P, K, 17), map_valid, ego_history, future,
    future_valid, goal_route, goal_endpoint, agents, agents_valid ...); samples[(i, panel)]:
    (K, 80, 2) metres; a panel named like "route ..." or "endpoint ..." draws that goal's
    points; `agents` draws the other agents' boxes at the current step (parked ones hatched)
    with their velocity.
    """
    plt = _plt()
    fig, axes = plt.subplots(len(scenes), len(panels), figsize=(4.2 * len(panels),
                                                                 3.6 * len(scenes)),
                             squeeze=False)
    for i, scene in enumerate(scenes):
        fut, fv = scene["future"], scene["future_valid"].astype(bool)
        for j, panel in enumerate(panels):
            ax = axes[i, j]
            for poly, ok in zip(scene["map"], scene["map_valid"]):
                if ok:
                    ax.plot(poly[:, 0], poly[:, 1], color="0.8", lw=0.8, zorder=1)
            if agents:
                _draw_agents(ax, scene["agents"], scene["agents_valid"])
            for traj in samples[(i, panel)]:
                ax.plot(traj[:, 0], traj[:, 1], color="tab:blue", alpha=0.35, lw=1, zorder=2)
            hist = scene["ego_history"][scene["ego_history_valid"].astype(bool)][:, :2]
            ax.plot(hist[:, 0], hist[:, 1], color="k", lw=2, zorder=3, label="history")
            ax.plot(fut[fv, 0], fut[fv, 1], color="tab:green", lw=2, ls="--", zorder=3,
                    label="ground truth")
            if panel.startswith("route"):
                g = scene["goal_route"][scene["goal_route_valid"].astype(bool)]
                ax.scatter(g[:, 0], g[:, 1], marker="*", s=80, color="tab:red", zorder=4,
                           label="goal")
            elif panel.startswith("endpoint") and scene["goal_endpoint_valid"]:
                g = scene["goal_endpoint"]
                ax.scatter([g[0]], [g[1]], marker="*", s=120, color="tab:red", zorder=4,
                           label="goal")
            pts = np.concatenate([samples[(i, panel)].reshape(-1, 2), fut[fv], hist])
            lo, hi = pts.min(axis=0) - 8, pts.max(axis=0) + 8
            ax.set_xlim(lo[0], hi[0])
            ax.set_ylim(lo[1], hi[1])
            ax.set_aspect("equal")
            ax.set_title(f"{titles[i]}\n{panel}", fontsize=8)
            if i == 0 and j == 0:
                ax.legend(fontsize=7, loc="best")
    fig.tight_layout()
    fig.savefig(out, dpi=90)
    plt.close(fig)
    return out


def _draw_agents(ax, agents: np.ndarray, valid: np.ndarray) -> None:
    """Agents (A, 11) as oriented boxes at the current step, an arrow for 1 s of velocity."""
    from matplotlib.patches import Polygon
    for a, ok in zip(agents, valid):
        if not ok:
            continue
        x, y, vx, vy, c, s, length, width = (float(v) for v in a[:8])
        corners = np.array([[1, 1], [1, -1], [-1, -1], [-1, 1]]) * [length / 2, width / 2]
        xy = corners @ np.array([[c, s], [-s, c]]) + [x, y]
        ax.add_patch(Polygon(xy, closed=True, fill=False, ec="tab:purple", lw=0.8,
                             hatch="///" if a[10] > 0.5 else None, zorder=2))
        if vx * vx + vy * vy > 0.25:
            ax.arrow(x, y, vx, vy, color="tab:purple", width=0.05, head_width=0.6, zorder=2)


def plot_guidance_tradeoff(rows: Sequence[Mapping[str, float | None]]
                           | Mapping[str, Sequence[Mapping[str, float | None]]], chosen: float,
                           out: Path) -> Path:
    """rows: one per guidance weight w ("guidance"), with collision_rate, offroad_rate,
    unsafe (collision or off-road), uncomfortable_rate (shares of the plans), min_ade and
    time_ratio; or {cost mix: such rows}. One panel per mix (the rates and minADE against
    w), then the time against the unguided sampler (a line per mix)."""
    plt = _plt()
    curves = dict(rows) if isinstance(rows, Mapping) else {"": rows}
    fig, axes = plt.subplots(1, len(curves) + 1, figsize=(5 * (len(curves) + 1), 3.8),
                             squeeze=False)
    for a, (mix, mrows) in zip(axes[0], curves.items()):
        _tradeoff_panel(a, mrows, chosen, mix)
    b = axes[0, -1]
    for mix, mrows in curves.items():
        b.plot([r["guidance"] for r in mrows], _column(mrows, "time_ratio"), "o-",
               label=mix or None)
    b.axhline(3.0, color="0.6", ls=":", lw=1)
    b.set_xlabel("guidance weight w")
    b.set_ylabel("time per scene / unguided")
    if len(curves) > 1:
        b.legend(fontsize=7, loc="best")
    fig.tight_layout()
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out


def _column(rows: Sequence[Mapping[str, float | None]], name: str) -> list[float]:
    return [np.nan if r.get(name) is None else float(r[name]) for r in rows]


def _tradeoff_panel(a, rows: Sequence[Mapping[str, float | None]], chosen: float,
                    title: str) -> None:
    w = [r["guidance"] for r in rows]
    for name, label in (("collision_rate", "collision"), ("offroad_rate", "off-road"),
                        ("unsafe", "collision or off-road"),
                        ("uncomfortable_rate", "uncomfortable")):
        a.plot(w, _column(rows, name), "o-", label=label)
    a.set_xlabel("guidance weight w")
    a.set_ylabel("share of the plans")
    a.axvline(chosen, color="0.6", ls=":", lw=1)
    if title:
        a.set_title(title, fontsize=8)
    ade = a.twinx()
    ade.plot(w, _column(rows, "min_ade"), "ks--", label="minADE")
    ade.set_ylabel("minADE (m)")
    lines = a.get_legend_handles_labels()
    more = ade.get_legend_handles_labels()
    a.legend(lines[0] + more[0], lines[1] + more[1], fontsize=7, loc="best")


def plot_sweep(steps: Sequence[int], min_ade: Sequence[float], min_fde: Sequence[float],
               ms_per_scene: Sequence[float], out: Path) -> Path:
    plt = _plt()
    fig, (a, b) = plt.subplots(1, 2, figsize=(9, 3.6))
    a.plot(steps, min_ade, "o-", label="minADE")
    a.plot(steps, min_fde, "s-", label="minFDE")
    a.set_xscale("log")
    a.set_xlabel("DDIM steps N")
    a.set_ylabel("metres")
    a.legend()
    b.plot(steps, ms_per_scene, "o-", color="tab:orange")
    b.set_xscale("log")
    b.set_xlabel("DDIM steps N")
    b.set_ylabel("ms per scene (batched)")
    fig.tight_layout()
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out


def plot_by_maneuver(table: Mapping[str, Mapping[str, float]], out: Path) -> Path:
    """table[method][maneuver] = minADE (m): grouped bars."""
    plt = _plt()
    methods = list(table)
    maneuvers = sorted({m for row in table.values() for m in row})
    fig, ax = plt.subplots(figsize=(1.6 + 1.2 * len(maneuvers), 3.6))
    width = 0.8 / max(len(methods), 1)
    for i, method in enumerate(methods):
        xs = np.arange(len(maneuvers)) + i * width
        ax.bar(xs, [table[method].get(m, np.nan) for m in maneuvers], width, label=method)
    ax.set_xticks(np.arange(len(maneuvers)) + 0.4 - width / 2, maneuvers)
    ax.set_ylabel("minADE (m)")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out
