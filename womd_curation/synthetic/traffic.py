"""Vehicles and cyclists on the road lanes of a synthetic scene (local frame), placed for the
simulation (`.sim`): platoons and queues at lights and stop signs, lane changes, vehicles
leaving and entering parking strips at the curb, cyclists. Each spawner keeps clear of the
lane stretches already reserved (the SDC's maneuver, other spawns)."""

from __future__ import annotations

import numpy as np

from womd_curation.synthetic.geometry import blend, offset
from womd_curation.synthetic.map import LANE_BIKE, LANE_SURFACE, Lane, RoadMap
from womd_curation.synthetic.sdc import CURB_IN, MPH, brake_gap, random_route, vehicle
from womd_curation.synthetic.signals import GO
from womd_curation.synthetic.sim import Mover

CYCLIST = 3


def _free(reserved: dict[int, list[tuple[float, float]]], lane: int, lo: float, hi: float) -> bool:
    return all(hi < a or lo > b for a, b in reserved.get(lane, ()))


def spawn_traffic(rng: np.random.Generator, rmap: RoadMap, n_max: int, group0: np.ndarray,
                  reserved: dict[int, list[tuple[float, float]]], density: float) -> list[Mover]:
    """Vehicles on the road lanes: queues at red lights and stop signs, platoons elsewhere."""
    lanes = rmap.lanes
    road = [ln for ln in lanes if ln.kind == "road" and ln.lane_type == LANE_SURFACE]
    order = rng.permutation(len(road))
    out: list[Mover] = []
    reserved = {k: list(v) for k, v in reserved.items()}  # lane changes add to it
    for k in order:
        lane = road[int(k)]
        if len(out) >= n_max:
            break
        vt_lane = lane.speed_mph * MPH * float(rng.uniform(0.6, 1.0))
        # obstacle / previous rear bumper; on a lane that leaves the map, traffic starts
        # anywhere along it (some of it stays in view for the 9.1 s)
        reach = 30.0 if lane.succ else 0.6 * lane.length
        front = lane.length - float(rng.uniform(0.0, reach))
        queue = False
        if lane.incoming and lane.succ:
            j = lanes[lane.succ[0]]
            queue = j.stop_sign or (j.group >= 0 and group0[j.group] != GO)
        n_queue = int(rng.integers(0, 5)) if queue else 0
        if queue:
            front = lane.length
            if n_queue == 0:  # the first one arriving must be able to stop at the line
                front -= brake_gap(vt_lane, 2.3, 2.5) + float(rng.uniform(10.0, 40.0))
        while front > 6.0 and len(out) < n_max:
            standing = n_queue > 0
            vt = vt_lane * float(rng.uniform(0.92, 1.0))
            m = vehicle(rng, random_route(rng, lanes, lane.idx), 0.0, 0.0 if standing else vt, vt)
            m.s0 = front - m.g0 - m.length / 2 if standing else front - m.length / 2
            if m.s0 - m.length / 2 < 0.5:
                break
            if _free(reserved, lane.idx, m.s0 - m.length / 2 - 4.0, m.s0 + m.length / 2 + 4.0):
                out.append(m)
                if not standing and not lane.succ and rng.random() < LANE_CHANGE_SHARE:
                    _change_lane(rng, lanes, lane, m, reserved, out)
            front = m.s0 - m.length / 2
            if standing:
                n_queue -= 1
                if n_queue == 0:
                    front -= brake_gap(vt, m.b, m.g0) + float(rng.uniform(10.0, 40.0))
            else:
                front -= vt * m.tau + m.g0 + float(rng.exponential(density))
    return out


LANE_CHANGE_SHARE = 0.6  # of the moving vehicles on a lane that leaves the map (with a neighbour)


def _change_lane(rng: np.random.Generator, lanes: list[Lane], lane: Lane, m: Mover,
                 reserved: dict[int, list[tuple[float, float]]], placed: list[Mover]) -> None:
    """Let vehicle m change from `lane` to a neighbour lane during the 9 s, where nothing is
    placed or reserved on the stretch it moves into (which is then reserved)."""
    nb = [b for b in (lane.left, lane.right) if b is not None]
    if not nb:
        return
    b = nb[int(rng.integers(len(nb)))]
    start = m.s0 + m.v0 * float(rng.uniform(0.3, 5.0))
    path, lo, hi = blend(lane.raw, lanes[b].raw, m.s0, start, m.v0 * float(rng.uniform(3.5, 6.0)))
    lo, hi = lo - 40.0, hi + m.v0 * 3.0 + 10.0
    if not _free(reserved, b, lo, hi) or any(
            o.route[0] == b and lo - 10.0 < o.s0 + 9.1 * o.v_target and o.s0 < hi for o in placed):
        return
    m.path = path
    m.leader_ok = False  # off its route's lane: others do not queue behind it
    reserved.setdefault(b, []).append((lo, hi))


def spawn_curb(rng: np.random.Generator, rmap: RoadMap, n_max: int,
               reserved: dict[int, list[tuple[float, float]]]
               ) -> tuple[list[Mover], list[tuple[int, float, float]]]:
    """Vehicles leaving the curb (from a parking strip into the lane beside it) and pulling
    in to park, on lanes that leave the map; and the strip stretches (strip, from, to) they
    use, which parked cars keep clear of. The lane stretch each uses is reserved."""
    out: list[Mover] = []
    clear: list[tuple[int, float, float]] = []
    for k in rng.permutation(len(rmap.parking_lanes)).tolist():
        lane = rmap.lanes[rmap.parking_lanes[k]]
        r = rng.random()
        if len(out) >= n_max or lane.succ or r > CURB_SHARE[0] + CURB_SHARE[1]:
            continue
        strip = rmap.parking[k]
        vt = lane.speed_mph * MPH * float(rng.uniform(0.55, 0.9))
        s0 = float(rng.uniform(12.0, 0.5 * lane.length))
        m = vehicle(rng, [lane.idx], s0, 0.0, vt)
        if m.length > 7.0:
            continue
        if r < CURB_SHARE[0]:  # pulls out: standing at the curb, then into the lane
            m.path, _, end = blend(offset(strip, CURB_IN), lane.raw, s0,
                                   s0 + float(rng.uniform(1.0, 4.0)), float(rng.uniform(12.0, 25.0)))
            lo, hi, stand = s0 - 30.0, s0 + 9.1 * vt + 10.0, (s0 - m.length, end)
        else:  # pulls in: drives in the lane, then into the strip and stops there
            m.v0 = vt
            dur = float(rng.uniform(15.0, 25.0))
            m.path, a, b = blend(lane.raw, strip, s0, s0 + vt * float(rng.uniform(1.5, 4.0)), dur)
            park = b + float(rng.uniform(2.0, 8.0))
            m.s_line, m.stop_sign, m.dwell = park + m.length / 2 + m.g0, True, 1e9
            m.leader_ok = False  # nobody queues behind a parked car
            lo, hi, stand = s0 - 80.0, park + 10.0, (a, park + m.length)
        if not _free(reserved, lane.idx, lo, hi):
            continue
        reserved.setdefault(lane.idx, []).append((lo, hi))
        clear.append((k, stand[0] - 6.0, stand[1] + 6.0))
        out.append(m)
    return out, clear


CURB_SHARE = (0.25, 0.15)  # of the parking strips beside a lane leaving the map: pull-out, pull-in


def spawn_cyclists(rng: np.random.Generator, rmap: RoadMap, n: int,
                   reserved: dict[int, list[tuple[float, float]]], traffic: list[Mover]) -> list[Mover]:
    """Cyclists on bike lanes, else at the right edge of curb-side lanes (clear of the cars
    placed there)."""
    bike = [ln for ln in rmap.lanes if ln.lane_type == LANE_BIKE]
    curb = [ln for ln in rmap.lanes if ln.kind == "road" and ln.lane_type == LANE_SURFACE
            and ln.right is None and ln.idx not in reserved]
    taken: dict[int, list[float]] = {}
    for m in traffic:
        taken.setdefault(m.route[0], []).append(m.s0)
    out = []
    for _ in range(n):
        on_bike = bool(bike) and (rng.random() < 0.8 or not curb)
        if not on_bike and not curb:
            break
        lane = bike[int(rng.integers(len(bike)))] if on_bike else curb[int(rng.integers(len(curb)))]
        s0 = float(rng.uniform(3.0, max(4.0, lane.length - 20.0)))
        if any(abs(s0 - t) < 12.0 for t in taken.get(lane.idx, ())):
            continue
        taken.setdefault(lane.idx, []).append(s0)
        vt = float(rng.uniform(3.0, 7.0))
        route = [lane.idx] + [c for c in lane.succ if rmap.lanes[c].turn == "straight"][:1]
        out.append(Mover(route, s0, vt * float(rng.uniform(0.8, 1.0)), vt, float(rng.uniform(1.6, 1.9)),
                         float(rng.uniform(0.6, 0.95)), float(rng.uniform(1.6, 1.85)), CYCLIST,
                         a_max=0.8, b=2.0, tau=1.0, g0=1.5, a_lat=1.5,
                         lateral=0.0 if on_bike else rmap.lane_width / 2 - 0.55, role="cyclist",
                         leader_ok=not on_bike))
    return out
