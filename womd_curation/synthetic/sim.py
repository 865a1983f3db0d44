"""A small vectorised traffic simulation for the synthetic generator.

Every on-road agent (the SDC, other vehicles, cyclists) drives along a path (its route's lane
polylines, or an explicit path such as a lane change) with a longitudinal model stepped for
all agents at once: a target speed capped by a curvature envelope, Gipps-style safe speeds
behind leaders and in front of stop lines (red lights, stop signs), a start-up delay after
standing, and acceleration / jerk limits. Positions, headings (path tangent) and velocities
come from the same arc-length profile, so velocity is consistent with position differences.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from womd_curation.synthetic import fmath as fm
from womd_curation.synthetic.lateral import Offsets, offsets, shift
from womd_curation.synthetic.map import Lane, RoadMap
from womd_curation.synthetic.signals import CAUTION, GO, STOP

NUM_STEPS = 91
CURRENT_INDEX = 10
DT = 0.1
DS = 0.5  # path grid, metres
EXTENSION = 220.0  # straight path beyond the route's end (agents leaving the map)
K_LEADERS = 5



# ---------------------------------------------------------------- movers


@dataclass
class Mover:
    """An agent of the simulation and its driver parameters (SI units)."""

    route: list[int]
    s0: float
    v0: float
    v_target: float
    length: float
    width: float
    height: float
    object_type: int = 1
    a_max: float = 1.6
    b: float = 2.5
    tau: float = 1.0
    g0: float = 2.0
    a_lat: float = 2.0
    lateral: float = 0.0  # path offset to the right (cyclists)
    path: np.ndarray | None = None  # explicit (n, 2) path instead of the route's lanes
    force_yellow_stop: bool = False
    dwell: float = 1.5  # stop-sign standing time
    start_delay: float = 0.8
    leader_ok: bool = True  # others may follow it
    designed: bool = False  # placed for the SDC's maneuver: keep fully valid
    role: str = "vehicle"
    # filled by prepare():
    s_line: float = field(default=np.inf)
    group: int = -1
    stop_sign: bool = False
    map_len: float = 0.0


def _route_points(lanes: list[Lane], route: list[int]) -> np.ndarray:
    parts = [lanes[route[0]].pts] + [lanes[r].pts[1:] for r in route[1:]]
    return np.concatenate(parts) if len(parts) > 1 else parts[0]


def prepare(m: Mover, rmap: RoadMap) -> np.ndarray:
    """The mover's raw path (n, 2); fills its stop line, signal group and on-map length."""
    lanes = rmap.lanes
    if m.path is not None:
        pts = m.path
        m.map_len = float(fm.hypot(*np.diff(pts, axis=0).T).sum())
        return pts
    pts = _route_points(lanes, m.route)
    acc = 0.0
    for r in m.route:
        lane = lanes[r]
        if lane.kind == "junction" and not np.isfinite(m.s_line):
            m.s_line = acc
            m.group = lane.group
            m.stop_sign = lane.stop_sign
        acc += lane.length
    m.map_len = acc
    if m.lateral:
        from womd_curation.synthetic.geometry import offset

        pts = offset(pts, -m.lateral)
    return pts


@dataclass
class SimResult:
    """(n, 91) arrays: arc length s, speed v, x, y, heading (unwrapped); map_len (n,)."""

    s: np.ndarray
    v: np.ndarray
    x: np.ndarray
    y: np.ndarray
    heading: np.ndarray
    map_len: np.ndarray


def _grid_paths(raw: list[np.ndarray], start: np.ndarray, span: float
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Each path resampled on a DS grid from arc length start[i] over `span` metres (extended
    straight past its end): x, y, heading (n, M), heading unwrapped along the path."""
    m = int(np.ceil(span / DS)) + 2
    steps = np.arange(m) * DS
    px = np.empty((len(raw), m))
    py = np.empty((len(raw), m))
    for i, p in enumerate(raw):
        if len(p) < 2:
            p = np.vstack((p, p + [DS, 0.0]))
        d = p[1:] - p[:-1]
        seg = np.sqrt(d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1])
        cs = np.empty(len(p) + 1)
        cs[0] = 0.0
        np.cumsum(seg, out=cs[1:-1])
        need = start[i] + steps[-1] - cs[-2]
        cs[-1] = cs[-2] + max(need, 0.0) + 1.0
        u = d[-1] / max(seg[-1], 1e-9)
        xs = np.append(p[:, 0], p[-1, 0] + u[0] * (cs[-1] - cs[-2]))
        ys = np.append(p[:, 1], p[-1, 1] + u[1] * (cs[-1] - cs[-2]))
        g = start[i] + steps
        px[i] = np.interp(g, cs, xs)
        py[i] = np.interp(g, cs, ys)
    return px, py, _tangent(px, py)


def _tangent(px: np.ndarray, py: np.ndarray) -> np.ndarray:
    """Tangent heading (n, M) of grid paths, unwrapped along each path."""
    dx = np.empty_like(px)
    dy = np.empty_like(py)
    dx[:, 1:-1], dy[:, 1:-1] = px[:, 2:] - px[:, :-2], py[:, 2:] - py[:, :-2]
    dx[:, 0], dy[:, 0] = px[:, 1] - px[:, 0], py[:, 1] - py[:, 0]
    dx[:, -1], dy[:, -1] = px[:, -1] - px[:, -2], py[:, -1] - py[:, -2]
    hd = fm.arctan2(dy, dx)
    jumps = np.diff(hd, axis=1)
    hd[:, 1:] -= 2 * np.pi * np.cumsum(np.round(jumps / (2 * np.pi)), axis=1)
    return hd


def _envelope(hd: np.ndarray, v_target: np.ndarray, a_lat: np.ndarray, b_curve: float = 1.6
              ) -> np.ndarray:
    """Speed allowed at each grid point (n, M): curvature limit, braking-feasible ahead of it."""
    kappa = np.abs(np.gradient(hd, DS, axis=1))
    c = np.cumsum(np.pad(kappa, ((0, 0), (5, 4)), mode="edge"), axis=1)
    kappa = (c[:, 9:] - c[:, :-9]) / 9.0  # ~4 m moving average
    v_lim = np.sqrt(a_lat[:, None] / np.maximum(kappa, 1e-4))
    v_lim = np.minimum(v_lim, np.maximum(v_target, 0.0)[:, None])
    grid2b = 2.0 * b_curve * (np.arange(hd.shape[1]) * DS)
    q = v_lim * v_lim + grid2b
    rmin = np.minimum.accumulate(q[:, ::-1], axis=1)[:, ::-1]
    return np.sqrt(np.maximum(rmin - grid2b, 0.0))


def leaders(movers: list[Mover], rmap: RoadMap
            ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """For each mover, up to K_LEADERS others sharing a lane of its route, as (n, K) arrays:
    index (-1: none); offset (other's s + offset = its position projected on this mover's
    path); the other's s from which it counts (it has entered the junction lane before the
    shared lane, or the shared lane); and its s where the shared part ends. In the simulation
    another mover is followed while it counts, is on the shared part and is ahead: vehicles
    on one lane queue, vehicles merging into a lane zip in by their distance to the merge."""
    n = len(movers)
    lanes = rmap.lanes
    starts: list[dict[int, float]] = []
    on_lane: dict[int, list[int]] = {}
    for j, m in enumerate(movers):
        acc, st = 0.0, {}
        for r in m.route:
            st.setdefault(r, acc)
            acc += lanes[r].length
        starts.append(st)
        if m.leader_ok:
            for r in m.route:
                on_lane.setdefault(r, []).append(j)
    idx = np.full((n, K_LEADERS), -1, dtype=np.int64)
    off = np.zeros((n, K_LEADERS))
    thr = np.zeros((n, K_LEADERS))
    end = np.full((n, K_LEADERS), -np.inf)
    for i, m in enumerate(movers):
        if not m.route:
            continue
        seen = {i}
        cands = []
        for k, lane_id in enumerate(m.route):
            for j in on_lane.get(lane_id, ()):
                if j in seen:
                    continue
                seen.add(j)
                o = movers[j]
                kj = o.route.index(lane_id)
                sj = starts[j][lane_id]
                shared = sj
                for a, b in zip(o.route[kj:], m.route[k:]):
                    if a != b:
                        break
                    shared += lanes[a].length
                prev = o.route[kj - 1] if kj > 0 else -1
                t = starts[j][prev] if prev >= 0 and lanes[prev].kind == "junction" else sj
                if kj == 0:
                    t = -np.inf
                o_ij = starts[i][lane_id] - sj
                if o.s0 >= shared:
                    continue
                ahead = o.s0 + o_ij - m.s0
                cands.append((ahead < 0.0, abs(ahead), j, o_ij, t, shared))  # nearest ahead first
        cands.sort()
        for c, (_, _, j, o_ij, t, shared) in enumerate(cands[:K_LEADERS]):
            idx[i, c], off[i, c], thr[i, c], end[i, c] = j, o_ij, t, shared
    return idx, off, thr, end


K_CONFLICTS = 6
T_GAP = 4.5  # s: an oncoming vehicle closer than this (in time) has the right of way
LEFT_WAIT = 0.22  # share of its connector a permissive left turn waits in (deeper: in the oncoming lane)


def conflicts(movers: list[Mover], rmap: RoadMap
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Right of way at the junction, as (n, K) arrays: for a mover about to enter a junction
    lane, the others it must let pass (index, -1: none), their stop line and junction-exit arc
    lengths (their coordinates), and whether they have priority when merely approaching
    (oncoming traffic of a permissive left turn; the main road of a minor stop) rather than
    only while inside the junction (all-way stop: first come, first served); and (n,) how far
    past the stop line a mover waits for them (permissive left turns wait in the junction)."""
    n = len(movers)
    lanes = rmap.lanes
    entry: list[tuple[int, float, float] | None] = []  # (junction lane, line s, clear s)
    for m in movers:
        acc, e = 0.0, None
        for r in m.route:
            if lanes[r].kind == "junction":
                e = (r, acc, acc + lanes[r].length)
                break
            acc += lanes[r].length
        entry.append(e)
    idx = np.full((n, K_CONFLICTS), -1, dtype=np.int64)
    line = np.zeros((n, K_CONFLICTS))
    clear = np.zeros((n, K_CONFLICTS))
    prio = np.zeros((n, K_CONFLICTS), dtype=bool)
    for i, m in enumerate(movers):
        if entry[i] is None or entry[i][1] < m.s0 - 1.0:
            continue
        c = lanes[entry[i][0]]
        if not (c.stop_sign or (c.group >= 0 and c.turn == "left")):
            continue
        opp = [ln.to_arm for ln in lanes if ln.kind == "junction" and ln.arm == c.arm
               and ln.turn == "straight"]
        cands = []
        for j, o in enumerate(movers):
            if j == i or entry[j] is None or entry[j][2] < o.s0:
                continue
            cj = lanes[entry[j][0]]
            if cj.arm == c.arm:
                continue
            if c.stop_sign:
                pr = not cj.stop_sign
            elif opp and cj.arm == opp[0] and cj.turn == "straight":
                pr = True
            else:
                continue
            cands.append((entry[j][1] - o.s0, j, entry[j][1], entry[j][2], pr))
        cands.sort()
        for k, (_, j, a, b, pr) in enumerate(cands[:K_CONFLICTS]):
            idx[i, k], line[i, k], clear[i, k], prio[i, k] = j, a, b, pr
    wait = np.array([LEFT_WAIT * lanes[e[0]].length if e is not None and lanes[e[0]].turn == "left"
                     and not lanes[e[0]].stop_sign else 0.0 for e in entry])
    return idx, line, clear, prio, wait


SUB = 3  # internal steps of SUB * DT; the 0.1 s output is exact constant-acceleration in between
SIM_DT = SUB * DT


def simulate(movers: list[Mover], rmap: RoadMap, group_states: np.ndarray,
             lateral: Offsets | None = None) -> SimResult:
    """Step all movers over the 9 s; `group_states` is (num_groups, 91) true signal states;
    `lateral`: where in their lanes the movers drive (`.lateral`; None: on the paths)."""
    n = len(movers)
    raw = [prepare(m, rmap) for m in movers]
    p = np.array([[m.s0, m.v0, m.v_target, m.a_max, m.b, m.tau, m.g0, m.length / 2, m.s_line,
                   m.dwell, m.start_delay, m.a_lat, m.map_len] for m in movers], dtype=float)
    s, v, vt, a_max, b, tau, g0, half, s_line, dwell, delay, a_lat, map_len = p.T.copy()
    g_start = np.round(np.maximum(s - 2.0, 0.0) / DS) * DS  # grid: where each mover can get to
    span = float(np.max(np.maximum(v, vt)) * 9.3 + 12.0)
    px, py, hd = _grid_paths(raw, g_start, span)
    if lateral is not None:
        grid_s = g_start[:, None] + DS * np.arange(px.shape[1])
        px, py = shift(px, py, offsets(lateral, grid_s, hd, DS))
        hd = _tangent(px, py)
    env = _envelope(hd, vt, a_lat)
    m_grid = env.shape[1]
    env_flat = env.ravel()
    gi0 = np.round((s - g_start) / DS).astype(np.intp)
    v = np.minimum(v, np.maximum(env[np.arange(n), gi0], 0.5 * v))  # start where the curve allows
    g_idx = np.round(g_start / DS).astype(np.intp)
    base = np.arange(n) * m_grid - g_idx
    n_coarse = (NUM_STEPS - 1) // SUB
    grp = np.array([m.group for m in movers], dtype=np.int64)
    signals = len(group_states) > 0 and bool((grp >= 0).any())
    if signals:
        states = np.vstack((group_states, np.full((1, NUM_STEPS), GO, dtype=np.int64)))[grp][:, ::SUB]
        red, yellow = states == STOP, states == CAUTION
        force_y = np.array([m.force_yellow_stop for m in movers])
    signs = any(m.stop_sign for m in movers)
    sign_done = ~np.array([m.stop_sign for m in movers])
    sign_t = np.zeros(n)
    li, lo, lt, le = leaders(movers, rmap)
    has_l = li >= 0
    li = np.where(has_l, li, 0)
    le = np.where(has_l, le, -np.inf)
    half_sum = half[:, None] + half[li]
    ci, c_line, c_clear, c_prio, c_wait = conflicts(movers, rmap)
    yielding = bool((ci >= 0).any())
    if yielding:
        has_c = ci >= 0
        ci = np.where(has_c, ci, 0)
        c_front = c_line - half[ci]  # the other's centre where its front reaches its line
        c_back = c_clear + half[ci]  # ... where its rear leaves the junction
    b2, g0c, tau_c = (2 * b)[:, None], g0[:, None], tau[:, None]
    slh = s_line - half
    gaps = np.empty((n, K_LEADERS + 1))
    vo = np.zeros((n, K_LEADERS + 1))
    start_at = np.full(n, np.inf)
    acc = np.zeros(n)
    S = np.empty((n, n_coarse + 1))
    V = np.empty((n, n_coarse + 1))
    S[:, 0], V[:, 0] = s, v
    inv_ds = 1.0 / DS
    lim = (m_grid - 1) + g_idx
    no_line = np.full(n, np.inf)
    lines = signals or signs
    for k in range(n_coarse):
        t = k * SIM_DT
        gi = ((s + 0.6 * v) * inv_ds).astype(np.intp)
        np.minimum(gi, lim, out=gi)
        vd = np.minimum(env_flat[base + gi], vt)
        if lines:
            gap_line = slh - s
            if yielding:  # someone with the right of way is in, or (priority) coming into, the junction
                so, vc = s[ci], v[ci]
                inside = (so >= c_front) & (so < c_back)
                coming = c_prio & (so < c_front) & (c_front - so < vc * T_GAP + 3.0) & (vc > 1.0)
                blocked = (has_c & (inside | coming)).any(axis=1)
            if signals:
                stop = red[:, k] | (yellow[:, k] & (force_y | (v * v < 6.0 * (gap_line - 1.0))))
                if signs:
                    stop |= ~sign_done
            else:
                stop = ~sign_done
            on = stop & (gap_line > -0.3)
            gaps[:, 0] = np.where(on, gap_line, np.inf)
            if yielding and signals:  # permissive left turns wait inside the junction
                gap_wait = gap_line + c_wait
                gaps[:, 0] = np.minimum(gaps[:, 0], np.where(blocked & (gap_wait > -0.3), gap_wait, np.inf))
        else:
            gaps[:, 0] = no_line
        sl = s[li]
        rel = (sl - s[:, None]) + lo  # the other's centre ahead of this one's, projected
        gaps[:, 1:] = np.where((sl < le) & (sl >= lt) & (rel > 0.0), rel - half_sum, np.inf)
        vo[:, 1:] = v[li]
        # standstill gap, the control lag (~0.6 s) and, behind leaders, a time headway
        room = gaps - g0c - 0.6 * v[:, None]
        room[:, 1:] -= tau_c * np.minimum(v[:, None], vo[:, 1:])
        free = room.min(axis=1)
        safe2 = vo * vo + b2 * room  # closer than wanted behind a leader: slower than it
        np.maximum(safe2, 0.0, out=safe2)
        np.minimum(vd, np.sqrt(safe2.min(axis=1)), out=vd)
        stopped = v < 0.05  # standing: move off (no creeping) only after a start-up delay
        go = (vd > 0.5) & (free > 0.8)
        start_at = np.where(stopped, np.minimum(start_at, np.where(go, t + delay, np.inf)), np.inf)
        vd[stopped & ~(go & (start_at <= t))] = 0.0
        a_cmd = np.maximum(np.minimum(1.6 * (vd - v), a_max), -6.0)
        np.minimum(np.maximum(a_cmd, acc - 1.8), acc + 0.6, out=acc)  # jerk 9 / 3 m/s^3
        vn = np.maximum(v + acc * SIM_DT, 0.0)
        np.multiply(vn - v, 1.0 / SIM_DT, out=acc)
        s = np.add(s, (0.5 * SIM_DT) * (v + vn), out=S[:, k + 1])
        v = V[:, k + 1] = vn
        if signs:
            at_sign = ~sign_done & (v < 0.3) & (gap_line < g0 + 2.5)
            sign_t += at_sign * SIM_DT
            sign_done |= (sign_t > dwell) & ~blocked if yielding else sign_t > dwell
    Sf = np.empty((n, NUM_STEPS))
    Vf = np.empty((n, NUM_STEPS))
    Sf[:, ::SUB], Vf[:, ::SUB] = S, V
    a = (V[:, 1:] - V[:, :-1]) * (1.0 / SIM_DT)
    for j in range(1, SUB):  # constant acceleration within each internal step
        h = j * DT
        Sf[:, j::SUB] = S[:, :-1] + V[:, :-1] * h + 0.5 * a * h * h
        Vf[:, j::SUB] = V[:, :-1] + a * h
    x, y, h = _sample(px, py, hd, Sf - g_start[:, None])
    return SimResult(Sf, Vf, x, y, h, map_len)


def _sample(px: np.ndarray, py: np.ndarray, hd: np.ndarray, S: np.ndarray
            ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    fi = np.maximum(S, 0.0) / DS
    i0 = np.minimum(fi.astype(np.int64), px.shape[1] - 2)
    fr = fi - i0
    rows = np.arange(len(S))[:, None]
    out = []
    for arr in (px, py, hd):
        out.append(arr[rows, i0] * (1 - fr) + arr[rows, i0 + 1] * fr)
    return out[0], out[1], out[2]


def follow_paths(raw: list[np.ndarray], S: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Positions and tangent headings (n, 91) at arc lengths S (n, 91) along raw paths."""
    start = np.round(np.maximum(S.min(axis=1) - 1.0, 0.0) / DS) * DS
    px, py, hd = _grid_paths(raw, start, float((S.max(axis=1) - start).max()) + 2.0)
    return _sample(px, py, hd, S - start[:, None])
