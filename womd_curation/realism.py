"""How the vehicles of a set of scenarios move: the statistics of REAL_WOMD_STATS.md, computed
the same way for any shards (real WOMD or synthetic), and two sets side by side.

Definitions (10 Hz states, current step `c` = current_time_index, future = the 80 steps after):

- *complete vehicle*: a vehicle track valid at step c and at all 80 future steps; *moving*:
  its 8 s displacement (first to last of those 81 states) is >= 5 m.
- *CV ADE / FDE*: constant-velocity prediction from the logged velocity at step c; mean /
  final distance over the 80 future steps (at multiples of 0.1 s).
- *|heading change|*: |unwrapped heading at +8 s - heading at c|.
- *max |dv| over 1 s*: max over t in [c, c + 70] of |speed(t + 10) - speed(t)|, speed = |velocity|.
- *tracking jitter*: RMS over the future steps of the position residual (norm) from a centred
  cubic Savitzky-Golay fit over 11 steps; only the 70 future steps whose window lies inside
  the future are scored; *max |jerk|*: max norm of that fit's third derivative there.
- *ego distance to the nearest lane centreline*: every future position of an ego (the SDC and
  the tracks to predict that are moving complete vehicles) to the nearest segment of any
  lane that is not a bike lane; *off-centreline share*: egos ever > 1.85 m from every
  centreline.

Everything per scenario is vectorised over tracks (and over lane segments); a scenario with
no lane contributes no ego distances.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np

from womd_curation.errors import NoShardsError
from womd_curation.scenario import FeatureKind, ObjectType, Scenario
from womd_curation.sources import find_shards, iter_shard

FUTURE = 80
MOVING_M = 5.0
OFF_CENTRELINE_M = 1.85
SG_WINDOW, SG_ORDER = 11, 3
DT = 0.1
LANE_BIKE = 3
TARGET = (0.67, 1.5)  # synthetic / real ratio the generator aims for


def _savgol(deriv: int) -> np.ndarray:
    from scipy.signal import savgol_coeffs  # scipy comes with scikit-learn

    return savgol_coeffs(SG_WINDOW, SG_ORDER, deriv=deriv, delta=DT, use="dot")


# ---------------------------------------------------------------- one scenario


@dataclass(frozen=True)
class MotionStats:
    """Pooled statistics of some scenarios: per moving vehicle (m,) unless said.

    Attributes:
        scenarios, complete: scenario and complete-vehicle counts.
        speed_now (m/s), displacement (m), cv_ade, cv_fde (m), heading_change (rad),
            max_dv (m/s), jitter_rms (m), max_jerk (m/s^3): (m,) per moving vehicle.
        ego_distance: (k,) metres, every future step of every ego (scenarios with lanes).
        ego_max_distance: (e,) metres, each ego's largest distance.
    """

    scenarios: int
    complete: int
    speed_now: np.ndarray
    displacement: np.ndarray
    cv_ade: np.ndarray
    cv_fde: np.ndarray
    heading_change: np.ndarray
    max_dv: np.ndarray
    jitter_rms: np.ndarray
    max_jerk: np.ndarray
    ego_distance: np.ndarray
    ego_max_distance: np.ndarray

    @property
    def moving(self) -> int:
        return int(self.speed_now.size)

    @staticmethod
    def concat(parts: Sequence[MotionStats]) -> MotionStats:
        vals = {}
        for f in fields(MotionStats):
            got = [getattr(p, f.name) for p in parts]
            vals[f.name] = sum(got) if f.type == "int" else (
                np.concatenate(got) if got else np.zeros(0))
        return MotionStats(**vals)


def lane_segments(scenario: Scenario) -> tuple[np.ndarray, np.ndarray]:
    """Start and end points (n, 2) of every segment of every non-bike lane (a one-point lane
    is a zero-length segment)."""
    mf = scenario.map_features
    lanes = np.flatnonzero((mf.kind == FeatureKind.LANE) & (mf.type_code != LANE_BIKE))
    if not len(lanes):
        return np.zeros((0, 2)), np.zeros((0, 2))
    off = mf.point_offsets
    a_idx, b_idx = [], []
    for i in lanes.tolist():
        lo, hi = int(off[i]), int(off[i + 1])
        if hi - lo == 1:
            a_idx.append(np.array([lo]))
            b_idx.append(np.array([lo]))
        elif hi - lo > 1:
            a_idx.append(np.arange(lo, hi - 1))
            b_idx.append(np.arange(lo + 1, hi))
    if not a_idx:
        return np.zeros((0, 2)), np.zeros((0, 2))
    pts = mf.points[:, :2]
    return pts[np.concatenate(a_idx)], pts[np.concatenate(b_idx)]


def segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray, chunk: int = 4096) -> np.ndarray:
    """Distance (k,) of points p (k, 2) to the nearest of the segments a -> b (n, 2).

    Exact; only the segments that can be nearest are measured: a point's nearest segment is
    at most its distance d to the nearest segment end away, so its midpoint lies within
    d + (longest segment) / 2 (a k-d tree finds those)."""
    from scipy.spatial import cKDTree

    if not len(a) or not len(p):
        return np.full(len(p), np.inf)
    d_end = cKDTree(np.concatenate((a, b))).query(p)[0]
    half = 0.5 * float(np.sqrt(((b - a) ** 2).sum(axis=1)).max())
    near = cKDTree(0.5 * (a + b)).query_ball_point(p, d_end + half + 1e-9)
    cand = np.unique(np.concatenate([np.asarray(c, dtype=np.int64) for c in near]))
    a, b = a[cand], b[cand]
    out = np.full(len(p), np.inf)
    for lo in range(0, len(a), chunk):
        sa, sb = a[lo:lo + chunk], b[lo:lo + chunk]
        d = sb - sa
        dd = np.maximum((d * d).sum(axis=1), 1e-12)
        rel = p[:, None, :] - sa[None, :, :]
        t = np.clip((rel * d[None]).sum(axis=2) / dd, 0.0, 1.0)
        q = rel - t[..., None] * d[None]
        out = np.minimum(out, np.sqrt((q * q).sum(axis=2)).min(axis=1))
    return out


def scenario_stats(scenario: Scenario) -> MotionStats:
    """The statistics of one decoded scenario."""
    tr = scenario.tracks
    c = int(scenario.current_time_index)
    none = MotionStats(1, 0, *([np.zeros(0)] * 10))
    if tr.num_tracks == 0 or tr.num_steps < c + FUTURE + 1:
        return none
    win = slice(c, c + FUTURE + 1)
    complete = (tr.object_type == ObjectType.VEHICLE) & tr.valid[:, win].all(axis=1)
    idx = np.flatnonzero(complete)
    xy = np.stack((tr.x[idx, win], tr.y[idx, win]), axis=-1)  # (n, 81, 2)
    disp = np.linalg.norm(xy[:, -1] - xy[:, 0], axis=1)
    moving = disp >= MOVING_M
    m_idx, xy = idx[moving], xy[moving]
    vel = np.stack((tr.velocity_x[m_idx, win], tr.velocity_y[m_idx, win]), axis=-1).astype(np.float64)
    speed = np.linalg.norm(vel, axis=2)
    t = DT * np.arange(1, FUTURE + 1)
    cv = xy[:, :1] + vel[:, :1] * t[None, :, None]
    err = np.linalg.norm(cv - xy[:, 1:], axis=2)
    hd = np.unwrap(tr.heading[m_idx, win].astype(np.float64), axis=1)
    fut = xy[:, 1:]
    windows = np.lib.stride_tricks.sliding_window_view(fut, SG_WINDOW, axis=1)  # (m, 70, 2, 11)
    h = SG_WINDOW // 2
    resid = fut[:, h:-h] - windows @ _savgol(0)
    jerk = np.linalg.norm(windows @ _savgol(3), axis=2)
    ego_d, ego_max = _ego_distances(scenario, c, set(m_idx.tolist()))
    return MotionStats(
        scenarios=1, complete=int(complete.sum()), speed_now=speed[:, 0], displacement=disp[moving],
        cv_ade=err.mean(axis=1), cv_fde=err[:, -1],
        heading_change=np.abs(hd[:, -1] - hd[:, 0]),
        max_dv=np.abs(speed[:, 10:] - speed[:, :-10]).max(axis=1),
        jitter_rms=np.sqrt((resid * resid).sum(axis=2).mean(axis=1)),
        max_jerk=jerk.max(axis=1) if jerk.size else np.zeros(len(m_idx)),
        ego_distance=ego_d, ego_max_distance=ego_max)


def _ego_distances(scenario: Scenario, c: int, moving: set[int]) -> tuple[np.ndarray, np.ndarray]:
    egos = [int(scenario.sdc_track_index)] + [int(i) for i in scenario.tracks_to_predict]
    egos = sorted({i for i in egos if i in moving})
    a, b = lane_segments(scenario)
    if not egos or not len(a):
        return np.zeros(0), np.zeros(0)
    tr = scenario.tracks
    fut = slice(c + 1, c + FUTURE + 1)
    pts = np.stack((tr.x[egos, fut], tr.y[egos, fut]), axis=-1).reshape(-1, 2)
    d = segment_distance(pts, a, b).reshape(len(egos), FUTURE)
    return d.ravel(), d.max(axis=1)


# ---------------------------------------------------------------- many scenarios


def resolve(spec: str | os.PathLike) -> list[Path]:
    """Shards named by a file, a folder (recursive), a glob, or several of these joined by
    commas.

    Raises:
        NoShardsError: a part names nothing.
    """
    out: list[Path] = []
    for part in str(spec).split(","):
        if part:
            out += find_shards(part)
    if not out:
        raise NoShardsError(f"{spec}: no TFRecord shards found")
    return out


def shard_stats(shards: Iterable[str | os.PathLike], limit: int | None = None) -> MotionStats:
    """Pooled statistics of every scenario (the first `limit`) of the shards."""
    parts = []
    for shard in shards:
        for rec in iter_shard(shard):
            parts.append(scenario_stats(rec.scenario))
            if limit is not None and len(parts) >= limit:
                return MotionStats.concat(parts)
    return MotionStats.concat(parts)


# ---------------------------------------------------------------- the table

# (row name, MotionStats attribute or special, issue-30 target)
ROWS = (
    ("moving share of complete vehicles", "moving_share", True),
    ("speed now (m/s)", "speed_now", False),
    ("8 s displacement (m)", "displacement", False),
    ("CV ADE over 8 s (m)", "cv_ade", True),
    ("CV FDE at 8 s (m)", "cv_fde", True),
    ("|heading change| over 8 s (rad)", "heading_change", True),
    ("max |dv| over 1 s (m/s)", "max_dv", False),
    ("tracking jitter RMS (m)", "jitter_rms", True),
    ("max |jerk| (m/s^3)", "max_jerk", False),
    ("ego distance to nearest lane centreline, all steps (m)", "ego_distance", True),
    ("egos ever > 1.85 m from every centreline", "off_centreline_share", False),
)

# REAL_WOMD_STATS.md: 19 real WOMD scenarios (362 complete vehicles, 152 moving, 73 egos).
WOMD19 = {"scenarios": 19, "complete": 362, "moving": 152, "egos": 73,
          "moving_share": (0.42,), "speed_now": (6.45, 12.72), "displacement": (53.0, 106.5),
          "cv_ade": (6.12, 14.12), "cv_fde": (16.0, 38.5), "heading_change": (0.032, 1.90),
          "max_dv": (1.55, 2.84), "jitter_rms": (0.010, 0.019), "max_jerk": (3.57, 7.96),
          "ego_distance": (0.28, 1.31), "off_centreline_share": (0.16,)}


def summary(s: MotionStats) -> dict:
    """Counts and (p50, p90) per row ((share,) for the share rows; NaN where nothing to
    measure)."""
    out: dict = {"scenarios": s.scenarios, "complete": s.complete, "moving": s.moving,
                 "egos": int(s.ego_max_distance.size)}
    out["moving_share"] = (s.moving / s.complete if s.complete else float("nan"),)
    out["off_centreline_share"] = (float(np.mean(s.ego_max_distance > OFF_CENTRELINE_M))
                                   if s.ego_max_distance.size else float("nan"),)
    for _, key, _ in ROWS:
        if key not in out:
            v = getattr(s, key)
            out[key] = tuple(float(q) for q in np.percentile(v, [50, 90])) if v.size else \
                (float("nan"), float("nan"))
    return out


def _fmt(v: float) -> str:
    if not np.isfinite(v):
        return "-"
    return f"{v:.3f}" if abs(v) < 1 else f"{v:.2f}" if abs(v) < 100 else f"{v:.1f}"


def _ratio(a: float, b: float) -> float:
    return b / a if np.isfinite(a) and np.isfinite(b) and a > 0 else float("nan")


def compare(a: dict, b: dict) -> list[dict]:
    """Rows: name, a and b values, ratios b / a, and whether each ratio is within TARGET."""
    rows = []
    for name, key, target in ROWS:
        ratios = tuple(_ratio(x, y) for x, y in zip(a[key], b[key]))
        ok = [TARGET[0] <= r <= TARGET[1] for r in ratios if np.isfinite(r)]
        rows.append({"statistic": name, "key": key, "target": target, "a": a[key], "b": b[key],
                     "ratio": ratios, "within": bool(ok) and all(ok) and len(ok) == len(ratios)})
    return rows


def markdown(a: dict, b: dict, labels: tuple[str, str] = ("A", "B")) -> str:
    """The side-by-side table (p50 / p90, ratio B / A, check against TARGET)."""
    la, lb = labels
    lines = [f"| statistic (moving vehicles unless said) | {la} p50 / p90 | {lb} p50 / p90 | "
             f"{lb} / {la} | check ({TARGET[0]}x-{TARGET[1]}x) |", "|---|---|---|---|---|"]
    for key in ("scenarios", "complete", "moving", "egos"):
        lines.append(f"| {key} | {a[key]} | {b[key]} | | |")
    for r in compare(a, b):
        check = ("ok" if r["within"] else "MISS") + (" (target)" if r["target"] else "")
        if not any(np.isfinite(x) for x in r["ratio"]):
            check = "-"
        lines.append(f"| {r['statistic']} | {' / '.join(map(_fmt, r['a']))} | "
                     f"{' / '.join(map(_fmt, r['b']))} | {' / '.join(map(_fmt, r['ratio']))} | "
                     f"{check} |")
    return "\n".join(lines)
