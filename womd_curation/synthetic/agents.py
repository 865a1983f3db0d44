"""The other agents of a synthetic scenario and the assembled tracks (local frame).

`make_agents` takes the SDC's plan (`.sdc`) and the signal timing it needs, places the
other agents (vehicles and cyclists on the lanes: `.traffic`; parked cars at the curb,
pedestrians on sidewalks and crosswalks, a few other objects), simulates the on-road ones
together (`.sim`; where in its lane each drives: `.lateral`), and returns per-track arrays
with WOMD-like validity (tracks appear and disappear; gaps injected into a share of SDC
tracks), tracking noise (`.noise`), sizes, tracks_to_predict, and the ground truth of the
SDC's maneuver.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from womd_curation.synthetic import fmath as fm
from womd_curation.synthetic.geometry import normals
from womd_curation.synthetic.lateral import draw_offsets
from womd_curation.synthetic.map import RoadMap
from womd_curation.synthetic.noise import add_tracking_noise
from womd_curation.synthetic.sdc import FastRng, choose_maneuver, plan_sdc, vehicle_dims
from womd_curation.synthetic.signals import (ARROW_CAUTION, ARROW_GO, ARROW_STOP, CAUTION, GO, STOP,
                                             UNKNOWN, signal_plan)
from womd_curation.synthetic.sim import CURRENT_INDEX, DT, NUM_STEPS, follow_paths, simulate
from womd_curation.synthetic.traffic import spawn_curb, spawn_cyclists, spawn_traffic

VEHICLE, PEDESTRIAN, CYCLIST, OTHER = 1, 2, 3, 4
TIMES = np.arange(NUM_STEPS) * DT


@dataclass
class Tracks:
    """Per-track arrays, (N, 91) unless noted; local frame, before world placement.

    heading is continuous along a track (not wrapped). `lane_signals` maps a junction lane's
    index to its 91 emitted TrafficSignalLaneState codes.
    """

    x: np.ndarray
    y: np.ndarray
    heading: np.ndarray
    vx: np.ndarray
    vy: np.ndarray
    length: np.ndarray
    width: np.ndarray
    height: np.ndarray
    valid: np.ndarray
    object_type: np.ndarray  # (N,)
    sdc_index: int
    tracks_to_predict: list[tuple[int, int]]
    objects_of_interest: list[int]  # track indices (written as object ids)
    lane_signals: dict[int, np.ndarray]
    truth: dict = field(default_factory=dict)


# ---------------------------------------------------------------- other agents


def _strip_frame(strip: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Points (k, 2) and unit left normals (k, 2) at arc lengths s along a polyline."""
    cs = np.concatenate(([0.0], np.cumsum(fm.hypot(*np.diff(strip, axis=0).T))))
    p = np.column_stack((np.interp(s, cs, strip[:, 0]), np.interp(s, cs, strip[:, 1])))
    nrm = normals(strip)
    nn = np.column_stack((np.interp(s, cs, nrm[:, 0]), np.interp(s, cs, nrm[:, 1])))
    return p, nn / fm.hypot(nn[:, 0], nn[:, 1])[:, None]


def spawn_parked(rng: np.random.Generator, rmap: RoadMap, n: int,
                 keep_clear: list[tuple[int, float, float]] = ()) -> list[dict]:
    """Parked vehicles on the parking strips (and in driveways): position, heading, dims."""
    slots = []
    for k, strip in enumerate(rmap.parking):
        length = float(fm.hypot(*np.diff(strip, axis=0).T).sum())
        s = 10.0 + float(rng.uniform(0, 4)) + np.cumsum(rng.uniform(5.8, 7.6, int(length / 5.8) + 1))
        s = s[s < length - 4.0]
        for kk, lo, hi in keep_clear:
            if kk == k:
                s = s[(s < lo) | (s > hi)]
        if len(s):
            p, nn = _strip_frame(strip, s)
            slots += [(k, p[i], nn[i]) for i in range(len(s))]
    out = []
    for k in sorted(int(i) for i in rng.permutation(len(slots))[: max(n, 0)]):
        _, p, nn = slots[k]
        ln, wd, ht = vehicle_dims(rng)
        if ln > 7.0:
            ln = float(rng.uniform(4.2, 5.2))
        tan = fm.arctan2(float(-nn[0]), float(nn[1]))
        r = rng.random()
        # mostly aligned with the curb, some at an angle (not so steep that a corner sticks
        # into the travel lane)
        mis = rng.normal(0, 0.03) if r < 0.85 else rng.uniform(0.08, 0.25) * rng.choice([-1.0, 1.0])
        if r > 0.97:
            mis += np.pi  # parked facing the other way
        off = -abs(rng.normal(0.0, 0.15))  # off the strip's centre, towards the curb
        out.append({"pos": p + nn * off, "heading": tan + mis, "dims": (ln, wd, ht)})
    for poly in rmap.driveways:  # some cars stand in driveways, across the curb
        if len(out) < n and rng.random() < 0.25:
            c = poly.mean(axis=0)
            d = poly[2] - poly[1]
            ln, wd, ht = vehicle_dims(rng)
            out.append({"pos": c + d * 0.3,
                        "heading": fm.arctan2(float(d[1]), float(d[0])) + rng.normal(0, 0.1),
                        "dims": (min(ln, 5.2), wd, ht)})
    return out


def pedestrians(rng: np.random.Generator, rmap: RoadMap, n: int, crossable: list[int]
                ) -> tuple[list[np.ndarray], np.ndarray, np.ndarray, np.ndarray]:
    """Pedestrians on sidewalks (walking or standing) and crossing crosswalks: their paths,
    arc-length profiles S (n, 91), whether they walk (n,), and the arc length where they are
    no longer seen (n,)."""
    sw_len = [float(fm.hypot(*np.diff(p, axis=0).T).sum()) for p in rmap.sidewalks]
    paths, s0, speed, t0, ends = [], np.zeros(n), np.zeros(n), np.zeros(n), np.zeros(n)
    for i in range(n):
        r = rng.random()
        if r < 0.2 and crossable:
            p = rmap.crosswalk_paths[crossable[int(rng.integers(len(crossable)))]]
            path = p if rng.random() < 0.5 else p[::-1]
            s0[i], t0[i], speed[i] = rng.uniform(0.0, 1.5), rng.uniform(0.0, 6.0), rng.uniform(1.1, 1.6)
            ends[i] = fm.hypot(*(p[1] - p[0]).tolist()) + 8.0
        else:
            k = int(rng.integers(len(rmap.sidewalks)))
            sw = rmap.sidewalks[k]
            path = (sw if rng.random() < 0.5 else sw[::-1]) + rng.normal(0.0, 0.4, size=2)
            s0[i] = rng.uniform(0.0, sw_len[k])
            speed[i] = 0.0 if r > 0.75 else rng.uniform(0.8, 1.7)
            ends[i] = sw_len[k] + 8.0
        paths.append(path)
    period, phase = rng.uniform(2.0, 6.0, (n, 1)), rng.uniform(0, 2 * np.pi, (n, 1))
    v = speed[:, None] * (1 + 0.08 * fm.sin(2 * np.pi * TIMES / period + phase)) * (TIMES >= t0[:, None])
    S = s0[:, None] + np.concatenate((np.zeros((n, 1)), np.cumsum(0.5 * (v[:, 1:] + v[:, :-1]) * DT, axis=1)),
                                     axis=1)
    return paths, S, speed > 0, ends


# ---------------------------------------------------------------- assembly


def _validity(rng: np.random.Generator, full: np.ndarray) -> np.ndarray:
    """WOMD-like presence of non-SDC tracks (n, 91): appear late, leave early, short dropouts;
    a share `full` (n,) of them is seen from the first to the last step (but for dropouts)."""
    n = len(full)
    valid = np.ones((n, NUM_STEPS), dtype=bool)
    r = rng.random(n)
    late, early = full + 0.33 * (1 - full), full + 0.77 * (1 - full)
    first = np.where((r >= full) & (r < late), rng.integers(1, 70, n), 0)
    last = np.where((r >= late) & (r < early), rng.integers(6, 90, n), NUM_STEPS - 1)
    both = r >= early
    first = np.where(both, rng.integers(1, 40, n), first)
    last = np.where(both, np.minimum(first + rng.integers(6, 60, n), NUM_STEPS - 1), last)
    steps = np.arange(NUM_STEPS)
    valid &= (steps >= first[:, None]) & (steps <= last[:, None])
    for i in np.flatnonzero(rng.random(n) < 0.08):  # tracker dropouts
        for _ in range(int(rng.integers(1, 3))):
            a = int(rng.integers(first[i], max(first[i] + 1, last[i])))
            valid[i, a:a + int(rng.integers(1, 4))] = False
    return valid


def _inject_gaps(rng: np.random.Generator, valid: np.ndarray) -> int:
    """Validity gaps inside the SDC track (1-4 or 5-20 steps, sometimes over the current
    step); modifies `valid` (91,) in place and returns the number of gaps injected."""
    n = 1 if rng.random() < 0.75 else 2
    for g in range(n):
        ln = int(rng.integers(1, 5)) if rng.random() < 0.5 else int(rng.integers(5, 21))
        if g == 0 and rng.random() < 0.3:
            a = int(rng.integers(max(1, CURRENT_INDEX - ln + 1), CURRENT_INDEX + 1))
        else:
            a = int(rng.integers(1, NUM_STEPS - 1 - ln))
        valid[a:a + ln] = False
    return n


def longest_gap(valid: np.ndarray) -> int:
    """Longest run of invalid states between the first and the last valid one."""
    idx = np.flatnonzero(valid)
    return int(np.diff(idx).max() - 1) if len(idx) > 1 else 0


def _lane_signals(rng: np.random.Generator, rmap: RoadMap, gstates: np.ndarray, sdc_lane: int,
                  drop_all: bool) -> dict[int, np.ndarray]:
    out: dict[int, np.ndarray] = {}
    if rmap.control == "all_stop" and rng.random() < 0.15:
        for ln in rmap.lanes:
            if ln.kind == "junction":
                out[ln.idx] = np.full(NUM_STEPS, 7, dtype=np.int64)  # FLASHING_STOP
        return out
    if rmap.control != "signal" or drop_all:
        return out
    arrows = rng.random() < 0.3
    to_arrow = np.zeros(7, dtype=np.int64)
    to_arrow[[GO, CAUTION, STOP]] = [ARROW_GO, ARROW_CAUTION, ARROW_STOP]
    for ln in rmap.lanes:
        if ln.kind != "junction" or ln.group < 0:
            continue
        codes = gstates[ln.group].copy()
        if arrows and ln.turn == "left":
            codes = to_arrow[codes]
        if ln.idx != sdc_lane and rng.random() < 0.08:
            codes[:] = UNKNOWN
        out[ln.idx] = codes
    return out


def make_agents(rng: np.random.Generator, rmap: RoadMap, n_tracks: int, p_static: float,
                p_gap: float, density: float) -> Tracks:
    """The SDC and about `n_tracks - 1` other agents on `rmap` (see module docstring)."""
    rng = FastRng(rng)
    maneuver = choose_maneuver(rng, rmap, p_static)
    plan = plan_sdc(rng, rmap, maneuver)
    if rmap.control == "signal":
        g = plan.group if plan.group >= 0 else int(rng.integers(2))
        gstates = signal_plan(rng, g, plan.need, plan.need_t).states(TIMES)
    else:
        gstates = np.zeros((0, NUM_STEPS), dtype=np.int64)
    n_bg = max(0, n_tracks - 1 - len(plan.designed))
    n_cyc, n_other = int(rng.binomial(n_bg, 0.03)), int(rng.binomial(n_bg, 0.015))
    n_move = int(n_bg * rng.uniform(0.55, 0.7))
    reserved = {k: list(v) for k, v in plan.reserved.items()}
    curb, clear = spawn_curb(rng, rmap, n_move // 3, reserved)
    traffic = curb + spawn_traffic(rng, rmap, n_move - len(curb), gstates[:, 0], reserved, density)
    cyclists = spawn_cyclists(rng, rmap, n_cyc, reserved, traffic)
    n_park = min(n_bg - len(traffic) - len(cyclists) - n_other,
                 int(n_bg * rng.uniform(0.2, 0.3)) + n_move - len(traffic))
    parked = spawn_parked(rng, rmap, n_park, clear + ([plan.parked_slot] if plan.parked_slot else []))
    n_ped = max(0, n_bg - len(traffic) - len(cyclists) - len(parked) - n_other)
    movers = [plan.mover] + plan.designed + traffic + cyclists
    first = [rmap.lanes[m.route[0]] if m.route else None for m in movers]
    sim = simulate(movers, rmap, gstates, draw_offsets(
        rng, [m.role for m in movers], np.array([m.length for m in movers]),
        np.array([ln is not None and ln.left is None for ln in first]),
        np.array([ln is not None and ln.right is None for ln in first]),
        np.array([ln.extra_width if ln is not None else 0.0 for ln in first])))
    n_mov = len(movers)

    # pedestrians: crossing where no SDC path and (at lights) no green runs over the crosswalk
    sdc_arms = {rmap.lanes[r].arm for r in plan.mover.route} | \
               {rmap.lanes[r].to_arm for r in plan.mover.route}
    crossable = []
    for k, arm in enumerate(rmap.crosswalk_arms):
        if arm < 0:
            ok = maneuver == "static"
        else:
            ok = arm not in sdc_arms and (rmap.control != "signal" or gstates[arm % 2, 0] != GO)
        if ok:
            crossable.append(k)
    ped_paths, ped_s, ped_moving, ped_end = pedestrians(rng, rmap, n_ped, crossable)

    n = n_mov + len(parked) + n_ped + n_other
    x, y, hd = np.zeros((n, NUM_STEPS)), np.zeros((n, NUM_STEPS)), np.zeros((n, NUM_STEPS))
    spd = np.zeros((n, NUM_STEPS))
    dims = np.zeros((n, 3))
    otype = np.full(n, VEHICLE, dtype=np.int64)
    valid = np.ones((n, NUM_STEPS), dtype=bool)
    x[:n_mov], y[:n_mov], hd[:n_mov], spd[:n_mov] = sim.x, sim.y, sim.heading, sim.v
    for i, m in enumerate(movers):
        dims[i] = (m.length, m.width, m.height)
        otype[i] = m.object_type
    o = n_mov
    for k, p in enumerate(parked):
        x[o + k], y[o + k], hd[o + k] = p["pos"][0], p["pos"][1], p["heading"]
        dims[o + k] = p["dims"]
    o += len(parked)
    if n_ped:
        px, py, ph = follow_paths(ped_paths, ped_s)
        x[o:o + n_ped], y[o:o + n_ped] = px, py
        spd[o:o + n_ped] = np.gradient(ped_s, DT, axis=1)
        still = ~ped_moving
        ph[still] = rng.uniform(-np.pi, np.pi, size=(int(still.sum()), 1)) + \
            np.cumsum(rng.normal(0, 0.02, size=(int(still.sum()), NUM_STEPS)), axis=1)
        hd[o:o + n_ped] = ph
        dims[o:o + n_ped] = np.column_stack((rng.uniform(0.5, 1.1, n_ped), rng.uniform(0.5, 1.0, n_ped),
                                             rng.uniform(1.5, 1.9, n_ped)))
        otype[o:o + n_ped] = PEDESTRIAN
        valid[o:o + n_ped] = ped_s <= ped_end[:, None]
    o += n_ped
    for k in range(n_other):  # cones, bins, debris by the sidewalks
        sw = rmap.sidewalks[int(rng.integers(len(rmap.sidewalks)))]
        pt = sw[int(rng.integers(len(sw)))] + rng.normal(0, 1.0, 2)
        x[o + k], y[o + k], hd[o + k] = pt[0], pt[1], rng.uniform(-np.pi, np.pi)
        dims[o + k] = (rng.uniform(0.4, 1.5), rng.uniform(0.4, 1.2), rng.uniform(0.5, 1.3))
        otype[o + k] = OTHER

    # presence (designed agents stay fully visible) and tracking noise (`.noise`)
    bg = np.ones(n, dtype=bool)
    bg[: 1 + len(plan.designed)] = False
    full = np.full(n, 0.38)
    full[1 + len(plan.designed):n_mov] = 0.8  # traffic: leaving the map already ends tracks
    valid[bg] &= _validity(rng, full[bg])
    on_map = sim.s <= sim.map_len[:, None] + 5.0
    valid[1:n_mov] &= on_map[1:]
    sdc_valid = valid[0]
    n_gaps = _inject_gaps(rng, sdc_valid) if rng.random() < p_gap else 0
    for i in np.flatnonzero(valid.sum(axis=1) < 3):  # every track is seen at least a little
        if i > 0:
            valid[i, :] = False
            c = int(rng.integers(0, NUM_STEPS - 12))
            valid[i, c:c + 12] = True
    x, y, hd, vx, vy = add_tracking_noise(rng, x, y, hd, spd, otype, sdc=0)
    size = dims[:, :, None] + np.where(np.arange(n)[:, None, None] == 0, 0.0,
                                       0.015 * rng.standard_normal((n, 3, 1))
                                       + 0.01 * rng.standard_normal((n, 3, NUM_STEPS)))

    # tracks_to_predict: mostly moving vehicles valid now and over (most of) the future
    fut = valid[:, CURRENT_INDEX + 1:].mean(axis=1)
    disp = fm.hypot(x[:, -1] - x[:, 0], y[:, -1] - y[:, 0])
    ok = valid[:, CURRENT_INDEX] & (fut >= 0.6) & (otype != OTHER)
    ok[0] = False
    mov = ok & (disp > 2.0) & (otype == VEHICLE)
    seen = fut == 1.0  # WOMD predicts mostly tracks seen over the whole future ...
    busy = np.zeros(n, dtype=bool)  # ... and prefers agents that do something: change lanes,
    busy[:n_mov] = [m.path is not None or any(rmap.lanes[r].turn in ("left", "right")  # turn,
                                              for r in m.route) for m in movers]  # leave the curb
    moving = np.concatenate([rng.permutation(np.flatnonzero(mov & seen & busy)),
                             rng.permutation(np.flatnonzero(mov & seen & ~busy)),
                             rng.permutation(np.flatnonzero(mov & ~seen))])
    others = np.flatnonzero(ok & ~mov)
    k = int(min(rng.choice(np.arange(1, 9), p=[.1, .15, .15, .15, .12, .11, .11, .11]),
                len(moving) + len(others) + 1))
    chosen: list[int] = []
    if sdc_valid[CURRENT_INDEX] and rng.random() < 0.25:
        chosen.append(0)
    pool = list(moving) + list(rng.permutation(others))
    while len(chosen) < k and pool:
        take = pool.pop(0 if (rng.random() < 0.85 or len(pool) == 1) else len(pool) - 1)
        chosen.append(int(take))
    if not chosen and sdc_valid[CURRENT_INDEX]:
        chosen.append(0)
    ttp = [(i, int(rng.choice([0, 1, 2], p=[0.05, 0.7, 0.25]))) for i in chosen]
    ooi = [i for i in chosen[:2]] if len(chosen) >= 2 and rng.random() < 0.25 else []
    sdc_conn = next((r for r in plan.mover.route if rmap.lanes[r].kind == "junction"), -1)
    signals = _lane_signals(rng, rmap, gstates, sdc_conn,
                            drop_all=maneuver in ("cruise", "left_turn", "right_turn")
                            and rng.random() < 0.03)
    truth = dict(plan.truth)
    truth.update(sdc_maneuver=maneuver, is_static=maneuver == "static", sdc_num_gaps=n_gaps,
                 sdc_max_gap=longest_gap(sdc_valid),
                 sdc_valid_at_current=bool(sdc_valid[CURRENT_INDEX]),
                 has_traffic_lights=bool(signals) and rmap.control == "signal")
    return Tracks(x, y, hd, vx, vy, size[:, 0], size[:, 1], size[:, 2], valid, otype, 0, ttp, ooi,
                  signals, truth)
