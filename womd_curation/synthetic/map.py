"""Road layouts for the synthetic scenario generator (local metric frame, before world placement).

A layout is a small road network: straight roads, curves, and 3-way / 4-way junctions with
multi-lane roads in both directions (right-hand traffic). Everything here is in a local frame
(metres, origin at the junction centre or the road's middle); `.scene` rotates and
offsets the scene into WOMD-like world coordinates.

The routing graph is `RoadMap.lanes`: one `Lane` per full road lane (an arm's incoming or
outgoing lane, or a straight road's lane) and one per junction connector. When the map is
written, road lanes are split into WOMD-like segments of 10-40 m; connectors stay whole (the
traffic-signal lane states refer to them, as in WOMD where the controlled lanes are the ones
inside the junction and their first point is the stop point).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from womd_curation.synthetic import fmath as fm
from womd_curation.synthetic.geometry import hermite, normals, offset, rect, resample, unit

# RoadLine / RoadEdge / LaneCenter type codes of the WOMD schema.
BROKEN_WHITE, SOLID_WHITE, SOLID_DOUBLE_YELLOW = 1, 2, 7
BROKEN_YELLOW, SOLID_YELLOW, PASSING_DOUBLE_YELLOW = 4, 6, 8
EDGE_BOUNDARY, EDGE_MEDIAN = 1, 2
LANE_FREEWAY, LANE_SURFACE, LANE_BIKE = 1, 2, 3

LAYOUTS = ("straight", "curve", "junction3", "junction4")
ARM_BEND_SD = 0.0008  # 1/m: curvature of a junction arm (real roads are rarely straight)
ARM_BEND_MAX = 0.12  # rad: heading change along an arm at most
WIDE_LANE_SHARE, WIDE_LANE_M = 0.6, (0.4, 1.4)  # curb-side lanes that are wider, by how much
RIGHT_TURN_SCALE = 1.5  # right-turn connectors run wider (a tighter curve cuts the corner curb)


@dataclass
class Lane:
    """One routing lane. `pts` is (n, 2), ~0.5 m apart, in driving direction.

    `raw` (road lanes only) is the lane as an offset of its road's reference line, sampled at
    the reference line's stations, so parallel lanes of one road are point-aligned (used to
    blend a lane-change path).
    """

    idx: int
    pts: np.ndarray
    speed_mph: float
    kind: str  # "road" | "junction"
    turn: str = "none"  # junction lanes: "straight" | "left" | "right"
    succ: list[int] = field(default_factory=list)
    pred: list[int] = field(default_factory=list)
    arm: int = -1  # road lanes: arm index (junctions) or 0 (single road); junction: from-arm
    to_arm: int = -1
    incoming: bool = False  # road lane that ends at the junction
    lane_no: int = 0  # 0 = next to the centre line
    left: int | None = None  # same-direction neighbour lanes (road lanes)
    right: int | None = None
    group: int = -1  # signal group of a junction lane (-1: not signalised)
    stop_sign: bool = False  # junction lane entered from a stop-sign approach
    raw: np.ndarray | None = None
    length: float = 0.0
    lane_type: int = LANE_SURFACE
    extra_width: float = 0.0  # metres wider than the road's lane width (a wide curb lane)


@dataclass
class RoadMap:
    """A layout's geometry and control, local frame.

    Attributes:
        layout: one of LAYOUTS.
        control: "signal" | "all_stop" | "minor_stop" | "none".
        lanes: the routing graph (road lanes and junction connectors).
        road_lines, road_edges: (type code, (n, 2) polyline).
        crosswalks, speed_bumps, driveways: (4, 2) polygons.
        stop_signs: (position (2,), junction lane indices controlled).
        parking: curb-side polylines where parked cars stand, in traffic direction, point-
            aligned with the raw polyline of the lane beside them (`parking_lanes`).
        sidewalks: polylines pedestrians walk along.
        crosswalk_paths: (2, 2) start / end points across a crosswalk (one per crosswalk).
        lane_width: metres.
        lanes_per_direction: (n_out, n_in) of the main road.
        arm_angles: junction arm directions (radians), empty for a single road.
        junction_arm_of_group: arm indices per signal group.
    """

    layout: str
    control: str
    lanes: list[Lane]
    road_lines: list[tuple[int, np.ndarray]]
    road_edges: list[tuple[int, np.ndarray]]
    crosswalks: list[np.ndarray]
    speed_bumps: list[np.ndarray]
    driveways: list[np.ndarray]
    stop_signs: list[tuple[np.ndarray, list[int]]]
    parking: list[np.ndarray]
    sidewalks: list[np.ndarray]
    crosswalk_paths: list[np.ndarray]
    lane_width: float
    lanes_per_direction: tuple[int, int]
    arm_angles: list[float]
    num_groups: int = 0
    crosswalk_arms: list[int] = field(default_factory=list)  # arm of each crosswalk (-1: mid-block)
    curve_radius: float = np.inf  # the tightest road curve (single-road layouts)
    parking_lanes: list[int] = field(default_factory=list)  # curb-side lane beside each strip



# ---------------------------------------------------------------- one road


@dataclass
class _Road:
    out_lanes: list[int]  # lane indices, lane_no order, driving along the reference line
    in_lanes: list[int]  # driving against it
    half_out: float  # road half-width on the out side (lanes + median + parking)
    half_in: float


class _Builder:
    """Accumulates lanes and map elements of one layout."""

    def __init__(self, rng: np.random.Generator, width: float, speed_mph: float) -> None:
        self.rng = rng
        self.w = width
        self.speed = speed_mph
        self.lanes: list[Lane] = []
        self.lines: list[tuple[int, np.ndarray]] = []
        self.edges: list[tuple[int, np.ndarray]] = []
        self.crosswalks: list[np.ndarray] = []
        self.bumps: list[np.ndarray] = []
        self.driveways: list[np.ndarray] = []
        self.parking: list[np.ndarray] = []
        self.parking_lanes: list[int] = []
        self.sidewalks: list[np.ndarray] = []
        self.cw_paths: list[np.ndarray] = []
        self.stop_signs: list[tuple[np.ndarray, list[int]]] = []

    def lane(self, pts: np.ndarray, uniform: bool = False, **kw) -> int:
        """A new lane along pts (resampled to equal ~0.5 m steps unless already `uniform`)."""
        lane = Lane(idx=len(self.lanes), pts=pts if uniform else resample(pts),
                    speed_mph=kw.pop("speed", self.speed), **kw)
        d = lane.pts[1] - lane.pts[0]
        lane.length = fm.hypot(float(d[0]), float(d[1])) * (len(lane.pts) - 1)  # equal steps
        self.lanes.append(lane)
        return lane.idx

    def road(self, ref: np.ndarray, n_out: int, n_in: int, arm: int, *, median: float,
             park_out: bool, park_in: bool, incoming_ends_here: bool,
             center_type: int, driveways: int, bike: tuple[bool, bool] = (False, False),
             straight: bool = False, wide: tuple[float, float] = (0.0, 0.0)) -> _Road:
        """Lanes, lines, edges, parking and sidewalks along reference line `ref` (n, 2), ~0.5 m
        steps (`straight`: a straight line, so offsets keep equal steps); the curb-side lane
        of each side `wide` (out, in) metres wider than the others."""
        w, rng = self.w, self.rng
        nrm = normals(ref)
        outs, ins = [], []
        for j in range(n_out):
            x = wide[0] if j == n_out - 1 else 0.0
            raw = offset(ref, -(median + (j + 0.5) * w + x / 2), nrm)
            outs.append(self.lane(raw, uniform=straight, kind="road", arm=arm, lane_no=j, raw=raw,
                                  extra_width=x))
        for i in range(n_in):
            x = wide[1] if i == n_in - 1 else 0.0
            raw = offset(ref, median + (i + 0.5) * w + x / 2, nrm)[::-1]
            ins.append(self.lane(raw, uniform=straight, kind="road", arm=arm, lane_no=i, raw=raw,
                                 incoming=incoming_ends_here, extra_width=x))
        for group in (outs, ins):  # neighbours: lane_no grows to the right of travel
            for a, b in zip(group[:-1], group[1:]):
                self.lanes[a].right, self.lanes[b].left = b, a
        # lines: centre, lane dividers, edge lines beside parking strips
        if median > 0:
            self.edges.append((EDGE_MEDIAN, offset(ref, median, nrm)))
            self.edges.append((EDGE_MEDIAN, offset(ref, -median, nrm)[::-1]))
        elif n_out and n_in:
            self.lines.append((center_type, ref.copy()))
        for j in range(1, n_out):
            self.lines.append((BROKEN_WHITE, offset(ref, -(median + j * w), nrm)))
        for i in range(1, n_in):
            self.lines.append((BROKEN_WHITE, offset(ref, median + i * w, nrm)[::-1]))
        park_w = float(rng.uniform(2.2, 2.7))
        bike_w = 1.6
        sides = []
        for side, has_park, has_bike, n_l, x in ((-1, park_out, bike[0], n_out, wide[0]),
                                                 (1, park_in, bike[1], n_in, wide[1])):
            lane_edge = median + n_l * w + x
            if has_bike and n_l:  # a bike lane beside the curb-side lane, behind a solid line
                self.lines.append((SOLID_WHITE, offset(ref, side * lane_edge, nrm)))
                bk = offset(ref, side * (lane_edge + bike_w / 2), nrm)
                self.lane(bk if side < 0 else bk[::-1], uniform=straight, kind="road", arm=arm,
                          lane_no=n_l, lane_type=LANE_BIKE, speed=self.speed)
                lane_edge += bike_w
            if has_park:
                self.lines.append((SOLID_WHITE, offset(ref, side * lane_edge, nrm)))
                strip = offset(ref, side * (lane_edge + park_w / 2), nrm)
                self.parking.append(strip if side < 0 else strip[::-1])
                self.parking_lanes.append((outs if side < 0 else ins)[-1])
            curb = lane_edge + (park_w if has_park else 0.0)
            sides.append(curb)
            edge = offset(ref, side * curb, nrm)
            self.edges.append((EDGE_BOUNDARY, edge if side < 0 else edge[::-1]))
            self.sidewalks.append(offset(ref, side * (curb + rng.uniform(1.2, 2.8)), nrm))
            for _ in range(driveways):  # driveways: polygons across the curb
                k = int(rng.integers(10, max(11, len(ref) - 10)))
                c, t = ref[k], ref[min(k + 1, len(ref) - 1)] - ref[max(k - 1, 0)]
                t = t / fm.hypot(*t.tolist())
                half = rng.uniform(2.0, 4.0)
                base = c + side * nrm[k] * curb
                self.driveways.append(np.array([
                    base - t * half, base + t * half,
                    base + t * half + side * nrm[k] * 4.0, base - t * half + side * nrm[k] * 4.0]))
        half_out, half_in = sides
        return _Road(outs, ins, half_out, half_in)

    def connect(self, a: int, b: int) -> None:
        if b not in self.lanes[a].succ:
            self.lanes[a].succ.append(b)
            self.lanes[b].pred.append(a)


# ---------------------------------------------------------------- layouts


def _cross_section(rng: np.random.Generator, small: bool) -> tuple[int, int, float]:
    if small:
        n_out = int(rng.choice([1, 2], p=[0.7, 0.3]))
        n_in = int(rng.choice([1, 2], p=[0.7, 0.3]))
    else:
        n_out = int(rng.choice([1, 2, 3], p=[0.25, 0.5, 0.25]))
        n_in = int(np.clip(n_out + rng.choice([-1, 0, 0, 1]), 1, 3))
    median = float(rng.uniform(0.8, 2.0)) if (n_out + n_in >= 4 and rng.random() < 0.2) else 0.0
    return n_out, n_in, median


def _bike(rng: np.random.Generator, small: bool) -> tuple[bool, bool]:
    has = not small and rng.random() < 0.3
    return has, has


def _wide(rng: np.random.Generator) -> tuple[float, float]:
    """Extra widths (m) of the two curb-side lanes: wide outside lanes are common on urban
    streets (drivers there keep away from the parked cars, off the lane's centre)."""
    return tuple(float(rng.uniform(*WIDE_LANE_M)) if rng.random() < WIDE_LANE_SHARE else 0.0
                 for _ in range(2))


def _centre_type(rng: np.random.Generator) -> int:
    return int(rng.choice([SOLID_DOUBLE_YELLOW, PASSING_DOUBLE_YELLOW, BROKEN_YELLOW, SOLID_YELLOW],
                          p=[0.7, 0.1, 0.1, 0.1]))


def single_road(rng: np.random.Generator, layout: str, length: float, small: bool) -> RoadMap:
    """A straight road or a curve (straight - arc - straight), both directions."""
    w = float(rng.uniform(3.3, 3.9))
    speed = float(rng.choice([25.0, 30.0, 35.0, 40.0, 45.0]))
    b = _Builder(rng, w, speed)
    n_out, n_in, median = _cross_section(rng, small)
    radius = np.inf
    if layout == "straight":
        ref = np.column_stack((np.linspace(-length / 2, length / 2, int(length / 0.5) + 1),
                               np.zeros(int(length / 0.5) + 1)))
    else:
        radius = float(rng.uniform(45.0, 200.0))
        sweep = float(rng.uniform(0.5, 1.7)) * (1 if rng.random() < 0.5 else -1)
        arc_len = min(abs(sweep) * radius, 0.7 * length)
        sweep = np.sign(sweep) * arc_len / radius
        l1 = float(rng.uniform(0.2, 0.8)) * (length - arc_len)
        l2 = length - arc_len - l1
        s1 = np.linspace(-l1, 0.0, max(2, int(l1 / 0.5)))
        th = np.linspace(0.0, sweep, max(3, int(arc_len / 0.5)))[1:]
        cx, cy = 0.0, np.sign(sweep) * radius
        arc = np.column_stack((cx + radius * fm.sin(np.abs(th)),
                               cy - np.sign(sweep) * radius * fm.cos(th)))
        end, d = arc[-1], unit(float(sweep))
        s2 = end + np.linspace(0.5, l2, max(2, int(l2 / 0.5)))[:, None] * d
        ref = np.vstack((np.column_stack((s1, np.zeros_like(s1))), arc, s2))
        ref = resample(ref, 0.5)
    road = b.road(ref, n_out, n_in, 0, median=median, park_out=rng.random() < 0.7,
                  park_in=rng.random() < 0.7, incoming_ends_here=False,
                  center_type=_centre_type(rng), driveways=0 if small else int(rng.integers(1, 5)),
                  bike=_bike(rng, small), straight=layout == "straight", wide=_wide(rng))
    if rng.random() < (0.25 if layout == "straight" else 0.1):  # speed bump across the road
        k = int(rng.integers(len(ref) // 4, 3 * len(ref) // 4))
        nrm = normals(ref)[k]
        t = np.array([nrm[1], -nrm[0]])
        b.bumps.append(rect(ref[k] - t * 0.6, ref[k] + t * 0.6, nrm, road.half_in, road.half_out))
    if rng.random() < 0.3:  # a mid-block crosswalk, uncontrolled
        k = int(rng.integers(len(ref) // 5, 4 * len(ref) // 5))
        nrm = normals(ref)[k]
        t = np.array([nrm[1], -nrm[0]])
        b.crosswalks.append(rect(ref[k] - t * 1.8, ref[k] + t * 1.8, nrm,
                                  road.half_in + 0.5, road.half_out + 0.5))
        b.cw_paths.append(np.array([ref[k] - nrm * (road.half_out + 1.5),
                                    ref[k] + nrm * (road.half_in + 1.5)]))
    return RoadMap(layout, "none", b.lanes, b.lines, b.edges, b.crosswalks, b.bumps, b.driveways,
                   [], b.parking, b.sidewalks, b.cw_paths, w, (n_out, n_in), [], 0,
                   [-1] * len(b.crosswalks), radius, b.parking_lanes)


def _turn_of(dir_in: np.ndarray, dir_out: np.ndarray) -> str | None:
    ang = fm.arctan2(float(dir_in[0] * dir_out[1] - dir_in[1] * dir_out[0]),
                     float(dir_in[0] * dir_out[0] + dir_in[1] * dir_out[1]))
    if abs(ang) < np.deg2rad(35):
        return "straight"
    if np.deg2rad(35) <= ang <= np.deg2rad(150):
        return "left"
    if -np.deg2rad(150) <= ang <= -np.deg2rad(35):
        return "right"
    return None


def junction(rng: np.random.Generator, layout: str, arm_length: float, small: bool) -> RoadMap:
    """A 3-way (T) or 4-way junction of two roads; arms bend gently, multi-lane both ways."""
    w = float(rng.uniform(3.3, 3.9))
    speed = float(rng.choice([25.0, 30.0, 35.0, 40.0]))
    b = _Builder(rng, w, speed)
    arms_present = [0, 1, 2, 3] if layout == "junction4" else [0, 1, 2]
    jitter = rng.uniform(-0.22, 0.22, size=4)  # arms meet at 70-110 deg
    angles = {a: a * np.pi / 2 + jitter[a] for a in arms_present}
    angles[0] = 0.0 + jitter[0]
    angles[2] = np.pi + jitter[0]  # the main road is straight through the junction
    sec_a = _cross_section(rng, small)  # main road: arms 0 (out = east) / 2
    sec_b = _cross_section(rng, small)  # cross road: arms 1 / 3
    park = {a: (rng.random() < 0.6, rng.random() < 0.6) for a in arms_present}
    # lanes: arm a's outgoing lanes carry the direction leaving through a.
    spec = {0: (sec_a[0], sec_a[1], sec_a[2]), 2: (sec_a[1], sec_a[0], sec_a[2]),
            1: (sec_b[0], sec_b[1], sec_b[2]), 3: (sec_b[1], sec_b[0], sec_b[2])}
    wide = {a: _wide(rng) for a in arms_present}
    half = {a: sec[2] + max(sec[0], sec[1]) * w + 4.3 + max(wide.get(a, (0.0,)))
            for a, sec in spec.items()}
    has_cw = rng.random() < 0.8
    cw_w = float(rng.uniform(3.0, 4.0)) if has_cw else 0.0
    corner = float(rng.uniform(3.0, 6.0))
    r_stop = {}
    for a in arms_present:  # stop line clears the crossing road (plus corner and crosswalk)
        cross = [half[c] for c in arms_present if c % 2 != a % 2]
        r_stop[a] = max(cross) + corner + cw_w + 1.0
    control = ("signal" if rng.random() < 0.65 else "all_stop") if layout == "junction4" else \
        str(rng.choice(["signal", "minor_stop", "all_stop"], p=[0.4, 0.45, 0.15]))
    roads: dict[int, _Road] = {}
    for a in arms_present:
        u = unit(angles[a])
        n = max(2, int(arm_length / 0.5) + 1)
        d = np.linspace(0.0, arm_length, n)
        # real roads bend gently: lateral kappa d^2 / 2 away from the junction, at most
        # ARM_BEND_MAX rad at the arm's end
        kappa = float(np.clip(rng.normal(0.0, ARM_BEND_SD), -ARM_BEND_MAX / arm_length,
                              ARM_BEND_MAX / arm_length))
        ref = resample((r_stop[a] + d)[:, None] * u + (0.5 * kappa * (d * d))[:, None]
                       * np.array([-u[1], u[0]]), 0.5)
        n_out, n_in, med = spec[a]
        roads[a] = b.road(ref, n_out, n_in, a, median=med, park_out=park[a][0],
                          park_in=park[a][1], incoming_ends_here=True,
                          center_type=_centre_type(rng) if control != "none" else SOLID_DOUBLE_YELLOW,
                          driveways=0 if small else int(rng.integers(0, 3)),
                          bike=_bike(rng, small) if a in (0, 2) else (False, False),
                          straight=kappa == 0.0, wide=wide[a])
    # connectors
    groups = {a: (0 if a in (0, 2) else 1) for a in arms_present}
    for a in arms_present:
        dir_in = -unit(angles[a])
        ins = roads[a].in_lanes
        for c in arms_present:
            if c == a:
                continue
            turn = _turn_of(dir_in, unit(angles[c]))
            outs = roads[c].out_lanes
            if turn is None or not ins or not outs:
                continue
            if turn == "straight":
                pairs = [(i, i) for i in range(min(len(ins), len(outs)))]
            elif turn == "left":
                pairs = [(0, 0)]
            else:
                pairs = [(len(ins) - 1, len(outs) - 1)]
            for i, j in pairs:
                la, lc = b.lanes[ins[i]], b.lanes[outs[j]]
                p0, p1 = la.pts[-1], lc.pts[0]
                scale = {"straight": 1.0, "left": 1.15}.get(turn, RIGHT_TURN_SCALE)
                pts = hermite(p0, dir_in, p1, unit(angles[c]), scale)
                sign = control == "all_stop" or (control == "minor_stop" and a == 1)
                k = b.lane(pts, kind="junction", turn=turn, arm=a, to_arm=c,
                           group=groups[a] if control == "signal" else -1, stop_sign=sign,
                           lane_no=i)
                b.connect(ins[i], k)
                b.connect(k, outs[j])
    # crosswalks, corner curbs, stop signs
    order = sorted(arms_present, key=lambda a: angles[a])
    for a in arms_present:
        u = unit(angles[a])
        nrm = np.array([-u[1], u[0]])
        r0 = r_stop[a] - cw_w - 1.0
        if has_cw:
            c0, c1 = u * (r_stop[a] - cw_w - 0.5), u * (r_stop[a] - 0.5)
            b.crosswalks.append(rect(c0, c1, nrm, roads[a].half_in + 0.3, roads[a].half_out + 0.3))
            mid = u * (r_stop[a] - cw_w / 2 - 0.5)
            b.cw_paths.append(np.array([mid - nrm * (roads[a].half_out + 1.5),
                                        mid + nrm * (roads[a].half_in + 1.5)]))
        for side, hw in ((-1, roads[a].half_out), (1, roads[a].half_in)):  # curb to the stop line
            curb = resample(np.array([u * r0 + side * nrm * hw, u * r_stop[a] + side * nrm * hw]))
            b.edges.append((EDGE_BOUNDARY, curb if side < 0 else curb[::-1]))  # road on its left
        sign_lanes = [k for k in (lane.idx for lane in b.lanes)
                      if b.lanes[k].kind == "junction" and b.lanes[k].arm == a and b.lanes[k].stop_sign]
        if sign_lanes:
            pos = u * (r_stop[a] + 0.8) + nrm * (roads[a].half_in + 0.6)
            b.stop_signs.append((pos, sign_lanes))
    for a, c in zip(order, order[1:] + order[:1]):  # corner from arm a's left curb to c's right
        ua, uc = unit(angles[a]), unit(angles[c])
        na, nc = np.array([-ua[1], ua[0]]), np.array([-uc[1], uc[0]])
        p0 = ua * (r_stop[a] - cw_w - 1.0) + na * roads[a].half_in
        p1 = uc * (r_stop[c] - cw_w - 1.0) - nc * roads[c].half_out
        b.edges.append((EDGE_BOUNDARY, resample(hermite(p0, -ua, p1, uc, 0.9))))
    sec_main = sec_a
    return RoadMap(layout, control, b.lanes, b.lines, b.edges, b.crosswalks, b.bumps, b.driveways,
                   b.stop_signs, b.parking, b.sidewalks, b.cw_paths, w, (sec_main[0], sec_main[1]),
                   [float(angles[a]) for a in arms_present], 2 if control == "signal" else 0,
                   list(arms_present) if has_cw else [], parking_lanes=b.parking_lanes)


# WOMD-size maps (the "real" preset): road length and junction arm length ranges (m), sized
# so that maps hold 10k-40k points in 200-650 features, as real WOMD scenarios do.
REAL_ROAD_M = (700.0, 950.0)
REAL_ARM_M = (235.0, 370.0)
# The "small" preset: long enough that traffic at urban speeds (real WOMD moving vehicles:
# 53 m median, 106 m p90 in 8 s) can stay on the map for the 9.1 s.
SMALL_ROAD_M = (180.0, 240.0)
SMALL_ARM_M = (60.0, 85.0)


def make_map(rng: np.random.Generator, layout: str, small: bool) -> RoadMap:
    """A layout sized for the preset: `small` keeps arms short and lanes few."""
    if layout in ("straight", "curve"):
        length = float(rng.uniform(*SMALL_ROAD_M) if small else rng.uniform(*REAL_ROAD_M))
        return single_road(rng, layout, length, small)
    arm = float(rng.uniform(*SMALL_ARM_M) if small else rng.uniform(*REAL_ARM_M))
    return junction(rng, layout, arm, small)


def split_lengths(rng: np.random.Generator, n_points: int, lo: int = 16, hi: int = 61) -> list[int]:
    """Break points (point indices) splitting a polyline of `n_points` into segments of
    `lo`..`hi` points (WOMD lanes: median ~30 points, ~15 m)."""
    cuts, k = [0], 0
    while True:
        k += int(rng.integers(lo, hi))
        if k >= n_points - 12:
            break
        cuts.append(k)
    cuts.append(n_points - 1)
    return cuts
