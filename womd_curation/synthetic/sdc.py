"""The SDC's maneuver in a synthetic scenario (local frame): which maneuver, where on the
layout it starts and how it drives, the signal timing it needs, the vehicles placed for it
(queues it waits or stops behind), and the stretches of lane kept clear of other traffic so
that the maneuver happens as labelled.

Maneuvers (`MANEUVERS`): cruise, accelerate, brake_to_stop, left_turn, right_turn,
lane_change, wait_at_red, static. On a junction the SDC approaches on an incoming lane and
goes straight, left or right; a turn comes from the innermost (left) / outermost (right)
lane, as lanes are marked in reality.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from womd_curation.synthetic import fmath as fm
from womd_curation.synthetic.geometry import blend, offset
from womd_curation.synthetic.map import LANE_SURFACE, Lane, RoadMap
from womd_curation.synthetic.sim import Mover

MANEUVERS = ("cruise", "accelerate", "brake_to_stop", "left_turn", "right_turn", "lane_change",
             "wait_at_red", "static")
MPH = 0.44704  # m/s
CURB_START = 0.4  # share of "accelerate" SDCs on a single road that leave a parking strip
CURB_IN = 0.3  # m from the strip's centre towards the road where a car leaving it starts


class FastRng:
    """A numpy Generator whose scalar draws come from pre-drawn blocks.

    numpy's per-call overhead (~1-2 us) dominates the thousands of scalar draws of a scene;
    scalar uniform / integers / normal / exponential / random / choice calls here cost a list
    lookup (a call without `size` is a scalar draw). Calls with a size go to the generator
    itself. Deterministic for a seed.
    """

    BLOCK = 2048

    def __init__(self, rng: np.random.Generator) -> None:
        self.gen = rng
        self._u: list[float] = []
        self._z: list[float] = []

    def __getattr__(self, name: str):
        return getattr(self.gen, name)

    def _next_u(self) -> float:
        if not self._u:
            self._u = self.gen.random(self.BLOCK).tolist()
        return self._u.pop()

    def random(self, size=None):
        return self._next_u() if size is None else self.gen.random(size)

    def uniform(self, low=0.0, high=1.0, size=None):
        if size is None:
            return low + (high - low) * self._next_u()
        return self.gen.uniform(low, high, size)

    def integers(self, low, high=None, size=None):
        if size is None:
            lo, hi = (0, low) if high is None else (low, high)
            return int(lo + min(int(self._next_u() * (hi - lo)), hi - lo - 1))
        return self.gen.integers(low, high, size)

    def normal(self, loc=0.0, scale=1.0, size=None):
        if size is None:
            if not self._z:
                self._z = self.gen.standard_normal(self.BLOCK).tolist()
            return loc + scale * self._z.pop()
        return self.gen.normal(loc, scale, size)

    def exponential(self, scale=1.0, size=None):
        if size is None:
            return -scale * fm.log1p(-self._next_u())
        return self.gen.exponential(scale, size)

    def choice(self, a, size=None, p=None):
        if size is None and isinstance(a, (list, tuple)):
            u = self._next_u()
            if p is None:
                return a[min(int(u * len(a)), len(a) - 1)]
            acc = 0.0
            for item, w in zip(a, p):
                acc += w
                if u < acc:
                    return item
            return a[-1]
        return self.gen.choice(a, size=size, p=p)


# ---------------------------------------------------------------- sizes


def vehicle_dims(rng: np.random.Generator) -> tuple[float, float, float]:
    if rng.random() < 0.07:  # trucks and buses
        return float(rng.uniform(7.0, 12.5)), float(rng.uniform(2.4, 2.65)), float(rng.uniform(2.8, 3.7))
    return (min(max(rng.normal(4.7, 0.35), 3.7), 5.9), min(max(rng.normal(2.0, 0.1), 1.7), 2.35),
            min(max(rng.normal(1.62, 0.18), 1.3), 2.3))


def vehicle(rng: np.random.Generator, route: list[int], s0: float, v0: float, vt: float,
            **kw) -> Mover:
    """Another vehicle with a random size and driver (acceleration, braking, headway...)."""
    ln, wd, ht = vehicle_dims(rng)
    return Mover(route, s0, v0, vt, ln, wd, ht, a_max=float(rng.uniform(1.2, 2.2)),
                 b=float(rng.uniform(1.8, 2.8)), tau=float(rng.uniform(0.8, 1.4)),
                 g0=float(rng.uniform(1.5, 3.0)), a_lat=float(rng.uniform(1.6, 2.6)),
                 dwell=float(rng.uniform(0.8, 2.5)), start_delay=float(rng.uniform(0.5, 1.4)), **kw)


def brake_gap(v: float, b: float, g0: float) -> float:
    """Gap to a standing obstacle (stop line or vehicle) at which the simulation's safe speed
    falls below v, so that braking starts (see `.sim.simulate`)."""
    return g0 + 0.6 * v + v * v / (2 * b)


def _clear_behind(v_sdc: float, v_lane: float) -> float:
    """Metres kept free behind the SDC so that traffic at lane speed can slow down to it."""
    return 10.0 + max(0.0, v_lane * v_lane - v_sdc * v_sdc) / (2 * 2.0) + v_lane


def random_route(rng: np.random.Generator, lanes: list[Lane], start: int, n_max: int = 4,
                 p_straight: float = 0.55) -> list[int]:
    """Lanes from `start` on; at a junction straight on with probability `p_straight` (where
    the lane goes straight on), else a random turn (real traffic mostly goes straight)."""
    route = [start]
    while len(route) < n_max and lanes[route[-1]].succ:
        succ = lanes[route[-1]].succ
        ahead = [c for c in succ if lanes[c].turn == "straight"]
        turns = [c for c in succ if lanes[c].turn != "straight"]
        if ahead and (not turns or rng.random() < p_straight):
            route.append(int(ahead[rng.integers(len(ahead))]))
        else:
            route.append(int(turns[rng.integers(len(turns))]))
    return route


# ---------------------------------------------------------------- the SDC


@dataclass
class SdcPlan:
    """The SDC (mover), vehicles placed for its maneuver, the signal timing it needs on its
    group (see `.sim.signal_plan`), its way through the junction, lane stretches kept
    free of other traffic, and truth fields."""

    mover: Mover
    designed: list[Mover]
    need: str  # signal need on the SDC's group (see signal_plan)
    need_t: float
    group: int
    route_turn: str
    reserved: dict[int, list[tuple[float, float]]]  # lane -> blocked (s_from, s_to)
    truth: dict
    parked_slot: tuple[int, float, float] | None = None  # parking strip stretch the SDC takes


def choose_maneuver(rng: np.random.Generator, rmap: RoadMap, p_static: float) -> str:
    """The SDC's maneuver: static with probability p_static, else one the layout allows
    (cruising most often: real driving is mostly steady)."""
    if rng.random() < p_static:
        return "static"
    if rmap.layout in ("straight", "curve"):
        multi = max(rmap.lanes_per_direction) >= 2
        names = ["cruise", "accelerate", "brake_to_stop", "lane_change"]
        p = np.array([0.45, 0.15, 0.12, 0.3 if multi else 0.0])
    elif rmap.control == "signal":
        names = ["cruise", "accelerate", "brake_to_stop", "left_turn", "right_turn", "wait_at_red"]
        p = np.array([0.28, 0.08, 0.1, 0.15, 0.13, 0.16])
    elif rmap.control == "minor_stop":
        names = ["cruise", "accelerate", "brake_to_stop", "left_turn", "right_turn"]
        p = np.array([0.3, 0.12, 0.12, 0.24, 0.22])
    else:  # all-way stop: nobody cruises through
        names = ["accelerate", "brake_to_stop", "left_turn", "right_turn"]
        p = np.array([0.25, 0.15, 0.33, 0.27])
    return str(rng.choice(names, p=p / p.sum()))


def _sdc_mover(rng: np.random.Generator, route: list[int], s0: float, v0: float, vt: float,
               **kw) -> Mover:
    return Mover(route, s0, v0, vt, float(rng.uniform(4.5, 5.3)), float(rng.uniform(1.95, 2.35)),
                 float(rng.uniform(1.7, 2.35)), a_max=kw.pop("a_max", float(rng.uniform(1.2, 2.0))),
                 b=float(rng.uniform(1.8, 2.6)), tau=float(rng.uniform(0.9, 1.3)),
                 g0=kw.pop("g0", float(rng.uniform(1.5, 3.0))), a_lat=float(rng.uniform(1.6, 2.3)),
                 start_delay=float(rng.uniform(0.5, 1.2)), designed=True, role="sdc", **kw)


def _queue(rng: np.random.Generator, lanes: list[Lane], lane: int, q: int, vt: float, stay: bool,
           front: float | None = None, tail: float | None = None) -> tuple[list[Mover], float, float]:
    """q standing vehicles on `lane`, each at its own standstill gap to the one ahead: behind
    an obstacle (stop line) at `front`, or (with `tail`) the last one's rear bumper at `tail`
    and the others ahead. `stay`: they never leave. Returns them, the queue's rear and front
    bumper positions."""
    out = []
    pos = 0.0 if front is None else front
    for _ in range(q):
        m = vehicle(rng, random_route(rng, lanes, lane), 0.0, 0.0, 0.0 if stay else vt,
                    designed=True)
        if stay:
            m.dwell = 1e9
        m.s0 = pos - m.g0 - m.length / 2
        out.append(m)
        pos = m.s0 - m.length / 2
    rear = pos
    head = out[0].s0 + out[0].length / 2 if out else pos
    if tail is not None:
        for m in out:
            m.s0 += tail - rear
        head, rear = head + tail - rear, tail
    return out, rear, head


def plan_sdc(rng: np.random.Generator, rmap: RoadMap, maneuver: str) -> SdcPlan:
    """Where and how the SDC drives `maneuver` on `rmap`."""
    if rmap.layout in ("straight", "curve"):
        return _plan_road(rng, rmap, maneuver)
    return _plan_junction(rng, rmap, maneuver)


def _parked_sdc(rng: np.random.Generator, rmap: RoadMap) -> tuple[Mover, tuple[int, float, float]]:
    """The SDC parked at the curb; and the (strip, from, to) stretch other cars keep clear of."""
    k = int(rng.integers(len(rmap.parking)))
    strip = rmap.parking[k]
    s0 = float(rng.uniform(15.0, max(16.0, 0.8 * len(strip) * 0.5)))
    m = _sdc_mover(rng, [], s0, 0.0, 0.0, path=strip)
    return m, (k, s0 - m.length / 2 - 6.0, s0 + m.length / 2 + 6.0)


def _plan_road(rng: np.random.Generator, rmap: RoadMap, maneuver: str) -> SdcPlan:
    lanes = rmap.lanes
    limit = lanes[0].speed_mph * MPH
    limit = min(limit, 0.9 * float(np.sqrt(1.8 * rmap.curve_radius)) - 3.0)  # curves: slower
    if maneuver == "lane_change":
        cands = [(ln.idx, ln.left) for ln in lanes if ln.left is not None] + \
                [(ln.idx, ln.right) for ln in lanes if ln.right is not None]
        a, b = cands[int(rng.integers(len(cands)))]
    else:
        cars = [ln.idx for ln in lanes if ln.lane_type == LANE_SURFACE]
        a, b = cars[int(rng.integers(len(cars)))], None
    lane = lanes[a]
    s0 = float(rng.uniform(5.0, 0.3 * lane.length))
    truth = {"sdc_route": "none", "static_kind": "", "queue_ahead": 0}
    designed: list[Mover] = []
    reserved: dict[int, list[tuple[float, float]]] = {a: []}  # SDC's own lane: set at the end
    slot = None
    if maneuver == "static" and rmap.parking and rng.random() < 0.4:
        m, slot = _parked_sdc(rng, rmap)
        truth["static_kind"] = "parked"
        reserved = {}
    elif maneuver in ("static", "brake_to_stop"):
        q = int(rng.integers(1, 4))
        if maneuver == "static":
            m = _sdc_mover(rng, [a], s0, 0.0, 0.0)
            tail = s0 + m.length / 2 + m.g0
            truth["static_kind"] = "queue"
        else:
            v0 = float(rng.uniform(7.0, min(14.0, limit + 2.0)))
            m = _sdc_mover(rng, [a], s0, v0, v0 * float(rng.uniform(1.0, 1.05)))
            m.b = max(m.b, 2.2)
            t_b = float(rng.uniform(1.0, max(1.0, min(3.0, 6.5 - 1.3 * v0 / m.b))))  # stopped by ~8 s
            tail = s0 + m.length / 2 + v0 * t_b + brake_gap(v0, m.b, m.g0)
        designed, _, head = _queue(rng, lanes, a, q, 0.0, True, tail=tail)
        excess = head - (lane.length - 2.0)
        if excess > 0:  # keep the queue on the lane: move the scene back (braking starts earlier)
            for d in designed:
                d.s0 -= excess
            m.s0 = max(2.0, m.s0 - excess)
        truth["queue_ahead"] = q
    elif maneuver == "lane_change":
        v0 = float(rng.uniform(8.0, min(16.0, limit + 3.0)))
        m = _sdc_mover(rng, [a], s0, v0, v0 * float(rng.uniform(0.98, 1.05)))
        start = s0 + v0 * float(rng.uniform(1.5, 4.5))
        dur = v0 * float(rng.uniform(3.5, 6.0))
        m.path = blend(lane.raw, lanes[b].raw, s0, start, dur)[0]
        truth["lane_change_to"] = "left" if b == lane.left else "right"
        reserved[b] = [(s0 - 40.0, lanes[b].length)]
    elif maneuver == "accelerate" and rmap.parking_lanes and rng.random() < CURB_START:
        k = int(rng.integers(len(rmap.parking_lanes)))  # leaving the curb
        a = rmap.parking_lanes[k]
        lane, reserved = lanes[a], {a: []}
        s0 = float(rng.uniform(10.0, 0.3 * lane.length))
        m = _sdc_mover(rng, [a], s0, 0.0, float(rng.uniform(9.0, min(15.0, limit + 3.0))),
                       a_max=float(rng.uniform(1.3, 2.3)))
        m.path, _, out = blend(offset(rmap.parking[k], CURB_IN), lane.raw, s0,
                               s0 + float(rng.uniform(0.5, 3.0)), float(rng.uniform(12.0, 25.0)))
        slot = (k, s0 - m.length / 2 - 6.0, out + 6.0)  # the strip is clear where it pulls out
    elif maneuver == "accelerate":
        m = _sdc_mover(rng, [a], s0, float(rng.uniform(0.3, 5.0)),
                       float(rng.uniform(11.0, min(17.0, limit + 4.0))), a_max=float(rng.uniform(1.3, 2.3)))
    else:  # cruise
        v0 = float(rng.uniform(8.0, min(18.0, limit + 3.0)))
        m = _sdc_mover(rng, [a], s0, v0, v0 * float(rng.uniform(0.97, 1.06)))
    if reserved:
        reserved[a] = [(m.s0 - m.length / 2 - _clear_behind(m.v0, 1.05 * lane.speed_mph * MPH),
                        lane.length)]
    return SdcPlan(m, designed, "any", 0.0, -1, "none", reserved, truth, slot)


def _plan_junction(rng: np.random.Generator, rmap: RoadMap, maneuver: str) -> SdcPlan:
    lanes = rmap.lanes
    turn = {"left_turn": "left", "right_turn": "right", "cruise": "straight",
            "accelerate": "straight"}.get(maneuver)
    if turn is None:
        turn = str(rng.choice(["straight", "left", "right"], p=[0.5, 0.25, 0.25]))
    cands = [(ln.idx, c) for ln in lanes if ln.kind == "road" and ln.incoming
             for c in ln.succ if lanes[c].turn == turn]
    if maneuver == "cruise" and rmap.control == "minor_stop":
        cands = [(a, c) for a, c in cands if not lanes[c].stop_sign] or cands
    a, c = cands[int(rng.integers(len(cands)))]
    conn = lanes[c]
    route = [a, c] + random_route(rng, lanes, conn.succ[0], 2)
    lane = lanes[a]
    s_line = lane.length
    limit = lane.speed_mph * MPH
    sign = conn.stop_sign
    truth = {"sdc_route": turn, "static_kind": "", "queue_ahead": 0}
    designed: list[Mover] = []
    need, need_t = "any", 0.0
    slot = None
    reserved = {a: [(0.0, s_line)]}
    for k in route[2:]:
        reserved[k] = [(0.0, 110.0)]
    opp = [ln.to_arm for ln in lanes if ln.kind == "junction" and ln.arm == lane.arm
           and ln.turn == "straight"]
    merging = {p for ln in lanes if ln.kind == "junction" and ln.idx != c and route[2] in ln.succ
               for p in ln.pred}
    for ln in lanes:  # no conflicts: oncoming traffic of a permissive left turn, traffic that
        # merges into the SDC's exit lane and the other approaches of a stop-controlled
        # junction are kept back from the junction
        if ln.kind == "road" and ln.incoming and ln.arm != lane.arm and (
                (turn == "left" and opp and ln.arm == opp[0]) or ln.idx in merging
                or rmap.control in ("all_stop", "minor_stop")):
            reserved[ln.idx] = [(ln.length - 150.0, ln.length)]
    if maneuver in ("static", "wait_at_red") or (maneuver == "accelerate" and sign):
        if maneuver == "static" and rmap.parking and rng.random() < 0.35:
            m, slot = _parked_sdc(rng, rmap)
            truth["static_kind"] = "parked"
            truth["sdc_route"] = "none"
            reserved = {}
        else:
            q = int(rng.choice([0, 1, 2], p=[0.6, 0.3, 0.1])) if maneuver == "static" else \
                int(rng.choice([0, 1], p=[0.7, 0.3])) if maneuver == "wait_at_red" else 0
            stay = maneuver == "static"
            designed, rear, _ = _queue(rng, lanes, a, q, float(rng.uniform(9.0, 13.0)),
                                       stay and rmap.control != "signal", front=s_line)
            vt = 0.0 if stay else float(rng.uniform(9.0, min(14.0, limit + 2.0)))
            m = _sdc_mover(rng, route, 0.0, 0.0, vt)
            m.s0 = rear - m.g0 - m.length / 2
            if stay:
                m.dwell = 1e9
                truth["static_kind"] = "queue"
            truth["queue_ahead"] = q
            if rmap.control == "signal":
                need = "red_all" if stay else "red_until"
                need_t = float(rng.uniform(1.8, 4.5 - 1.5 * q))  # the SDC leaves well before 9 s
                for d in designed:  # a queue in front pulls away briskly
                    d.start_delay = float(rng.uniform(0.3, 0.6))
    elif maneuver == "brake_to_stop":
        v0 = float(rng.uniform(7.0, min(13.0, limit + 2.0)))
        m = _sdc_mover(rng, route, 0.0, v0, v0 * float(rng.uniform(1.0, 1.05)))
        m.b = max(m.b, 2.2)
        if rmap.control == "signal" and not sign:
            a_b = float(rng.uniform(1.8, 2.8))
            t_y = float(rng.uniform(1.3, max(1.3, min(3.5, 6.5 - 1.3 * v0 / a_b))))  # stopped by ~8 s
            d_y = v0 * v0 / (2 * a_b) + m.g0
            m.s0 = s_line - m.length / 2 - d_y - v0 * t_y
            if m.s0 < 2.0:  # short approach: the light changes sooner, or the SDC is slower
                t_y = max(0.3, t_y + (m.s0 - 2.0) / v0)
                room = s_line - m.length / 2 - 2.0 - v0 * t_y - m.g0
                if room < v0 * v0 / (2 * a_b):
                    v0 = 0.95 * float(np.sqrt(2 * a_b * max(room, 1.0)))
                    m.v0, m.v_target = v0, v0
                    d_y = v0 * v0 / (2 * a_b) + m.g0
                m.s0 = max(2.0, s_line - m.length / 2 - d_y - v0 * t_y)
            m.force_yellow_stop = True
            need, need_t = "yellow_at", t_y
        else:  # a stop sign or a queue at the line; the SDC waits there to the end
            t_b = float(rng.uniform(1.0, max(1.0, min(2.5, 6.5 - 1.3 * v0 / m.b))))
            q = 0 if sign else 1  # at the sign itself, or behind one vehicle waiting there
            designed, rear, _ = _queue(rng, lanes, a, q, 0.0, True, front=s_line)
            room = rear - 2.0 - m.length / 2  # from the lane start to the stop
            if v0 * t_b + brake_gap(v0, m.b, m.g0) > room:  # short approach: slower
                t_b = 0.0
                v0 = min(v0, 0.9 * float(np.sqrt(2 * m.b * max(room - m.g0 - 0.6 * v0, 1.0))))
                m.v0, m.v_target = v0, v0
            m.s0 = max(2.0, rear - v0 * t_b - brake_gap(v0, m.b, m.g0) - m.length / 2)
            m.dwell = 1e9
            truth["queue_ahead"] = q
    else:  # cruise / accelerate / turns, through a green light or after a stop sign
        if maneuver == "accelerate":
            v0, vt = float(rng.uniform(0.5, 4.0)), float(rng.uniform(10.0, min(15.0, limit + 3.0)))
        elif maneuver == "cruise":
            v0 = float(rng.uniform(8.0, min(15.0, limit + 2.0)))
            vt = v0 * float(rng.uniform(0.98, 1.05))
        else:
            v0 = float(rng.uniform(4.5, 11.0))
            vt = float(rng.uniform(8.0, min(14.0, limit + 2.0)))
        if sign:  # a turn at a stop sign: standing at the line, about to go (a stop and a
            v0 = 0.0  # turn take longer than the 8 s future; brake_to_stop covers the approach)
        m = _sdc_mover(rng, route, 0.0, v0, vt)
        if sign:
            m.dwell = float(rng.uniform(0.2, 1.0))
            m.g0 = float(rng.uniform(1.0, 2.0))
            m.start_delay = float(rng.uniform(0.3, 0.7))
            m.a_max = max(m.a_max, 1.5)
            d = m.g0
        else:
            d = float(rng.uniform(3.0 + v0, 30.0 + v0))
        m.s0 = max(1.0, s_line - m.length / 2 - d)
        if rmap.control == "signal":
            t_pass = (s_line - m.s0) / max(0.5 * (v0 + vt), 2.0) + 1.5
            need, need_t = "go_until", min(t_pass, 9.0)
    if reserved:  # followers may queue behind the SDC (at a distance they can stop in when
        # it stands), nothing is placed ahead of it
        reserved[a] = [(m.s0 - m.length / 2 - _clear_behind(m.v0, 1.05 * lane.speed_mph * MPH), s_line)]
    return SdcPlan(m, designed, need, need_t, conn.group if rmap.control == "signal" else -1,
                   truth["sdc_route"], reserved, truth, slot)
