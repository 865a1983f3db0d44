"""One training sample in the ego frame from a decoded WOMD scenario.

Frame: origin at the ego's centre at the current step (``scenario.current_time_index``), x
along its heading there (WOMD headings are unwrapped in the data; they are wrapped first), y
to the left. Positions are translated and rotated, velocities rotated, headings made relative
to the ego's current heading. Units: metres, m/s, radians. The array layout is
:mod:`features.schema` (``sample_arrays(config)``); padding is zeros with its mask False.

- ego_history: steps current-10 .. current (steps before 0 or invalid: zeros, invalid).
- agents: the other tracks valid at the current step with a finite state there, inside the
  box x in [-agent_box_behind_m, agent_box_ahead_m], |y| <= agent_box_side_m (edges
  included), nearest (Euclidean distance of their centre to the ego's) first, ties by track
  order; the first A of them. Only the current state is encoded.
- map: the P nearest polyline pieces of the configured kinds (see features.polylines), each
  resampled to K points; the traffic-signal state is that of the current step.
- future: steps current+1 .. current+80. ``future_valid`` is the truth. ``future`` and
  ``future_heading`` are filled where the truth is missing: gaps between the current step and
  the last valid future step are linearly interpolated (headings on the unwrapped angle), and
  steps after the last valid one hold the last valid value (the current state when no future
  step is valid), so training targets never jump to the origin.
- goals: goal_route[i] / goal_endpoint = future at the configured offsets (1..5 s and 8 s by
  default). A goal is valid when its step is valid or inside an interpolated gap (not after
  the last valid step); an invalid goal is zeros. The goal is an oracle taken from the logged
  future.
- eval_* (scoring only, never model inputs; see features.schema): the selected agents'
  logged futures (valid steps only, no filling), the ego's box size, and the nearest
  drivable lane and road-edge pieces for the off-road metric; the road edges with their
  heights above the ego's ground (centre z minus half height at the current step; a
  non-finite height counts as 0) and their pieces' ends.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from features.config import FUTURE_STEPS, HISTORY_STEPS, FeatureConfig
from features.parked import LaneSegments, parked_flags
from features.polylines import KIND_BY_NAME, MapPolylines
from features.schema import EVAL_ALL_M, EVAL_LANES, EVAL_ROAD_EDGES, MAP_CHANNELS, sample_arrays
from womd_curation.curation import MAX_ABS_COORDINATE
from womd_curation.scenario import ObjectType, Scenario


def _wrap(a: np.ndarray) -> np.ndarray:
    with np.errstate(invalid="ignore"):
        return (a + np.pi) % (2.0 * np.pi) - np.pi


_TYPE_CODE = MAP_CHANNELS.index("type_code") - 4  # in MapPolylines.attributes
LANE_BIKE = 3  # LaneCenter.Type BIKE_LANE: not drivable
EVAL_KINDS = ("lane", "road_edge")  # the kinds of Scene.eval_polylines
RADIUS_MARGIN_M = 0.5
"""eval_map_radius is the first piece left out's distance (to its resampled chords) minus
this: resampling moves a piece's nearest point by less than that."""


def _chord_distance(points: np.ndarray, origin: np.ndarray) -> float:
    """Distance from origin (2,) to the polyline through points (K, 2)."""
    a, b = points[:-1] - origin, points[1:] - origin
    d = b - a
    t = np.clip(-(a * d).sum(-1) / np.maximum((d * d).sum(-1), 1e-12), 0.0, 1.0)
    q = a + t[:, None] * d
    return float(np.sqrt((q * q).sum(-1)).min())


def _eval_pieces(p: MapPolylines, origin: np.ndarray, num: int, config: FeatureConfig,
                 heights: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """(the `num` nearest pieces' points (n, K, 2 or 3 with `heights`) world, their ends
    (n, 2, 3), ends valid (n, 2) (zeros without `heights`), the radius within which every
    piece is among them: EVAL_ALL_M when all are)."""
    k, length = config.points_per_polyline, config.map_polyline_max_length_m
    if heights:
        pts, ends, ends_valid = p.nearest_pieces_3d(origin, num + 1, k, length)
    else:
        pts = p.nearest_points(origin, num + 1, k, length)
        ends, ends_valid = np.zeros((len(pts), 2, 3)), np.zeros((len(pts), 2), bool)
    if len(pts) <= num:
        return pts, ends, ends_valid, EVAL_ALL_M
    radius = max(0.0, _chord_distance(pts[num, :, :2], origin) - RADIUS_MARGIN_M)
    return pts[:num], ends[:num], ends_valid[:num], radius


@dataclass(frozen=True, eq=False)
class Scene:
    """What the samples of one scenario share (build with :func:`prepare_scene`).

    Attributes:
        scenario: the decoded scenario.
        config: the config it was prepared for.
        polylines: the map features of the configured kinds, flattened.
        heading: (T, S) float64 wrapped headings (computed on first use; extract_sample
            wraps only the rows it reads, to the same values).
        lanes: lane segments for the causal parked rule (None for "full_track"; built on
            first use, i.e. only for a scenario with a stationary candidate agent).
    """

    scenario: Scenario
    config: FeatureConfig
    polylines: MapPolylines

    @cached_property
    def heading(self) -> np.ndarray:
        return self.scenario.tracks.wrapped_heading()

    @cached_property
    def eval_polylines(self) -> tuple[MapPolylines, MapPolylines]:
        """(drivable lanes: lane centres that are not bike lanes, road edges) for scoring.

        Taken from the MapPolylines that ``polylines`` comes from where it was built for
        that kind (see MapPolylines.subset), so that the queries share its flattening
        (``prepare_scene(..., eval_arrays=True)`` builds one for both); built otherwise."""
        sc = self.scenario
        p = self.polylines
        root = p.parent[0] if p.parent is not None else p
        missing = tuple(k for k in EVAL_KINDS if k not in root.kinds)
        built = (MapPolylines.build(sc.map_features, sc.signals, sc.current_time_index, missing)
                 if missing else None)
        lanes_from, edges_from = (root if k in root.kinds else built for k in EVAL_KINDS)
        lane = ((lanes_from.kind == KIND_BY_NAME["lane"])
                & (lanes_from.attributes[:, _TYPE_CODE] != LANE_BIKE))
        return (lanes_from.subset(lane),
                edges_from.subset(edges_from.kind == KIND_BY_NAME["road_edge"]))

    @cached_property
    def lanes(self) -> LaneSegments | None:
        return (LaneSegments.from_map(self.scenario.map_features)
                if self.config.parked_rule == "causal" else None)


def prepare_scene(scenario: Scenario, config: FeatureConfig, eval_arrays: bool = False
                  ) -> Scene:
    """Per-scenario work shared by all its egos (map flattening; lane segments on demand).

    `eval_arrays`: the samples will have their evaluation-only arrays, so the map is built
    once for the model's kinds and the scoring's (``polylines`` is then the model's kinds
    of it: the same values).
    """
    kinds = config.map_feature_types
    extra = tuple(k for k in EVAL_KINDS if k not in kinds) if eval_arrays else ()
    polylines = MapPolylines.build(scenario.map_features, scenario.signals,
                                   scenario.current_time_index, kinds + extra)
    if extra:
        polylines = polylines.subset(
            np.isin(polylines.kind, np.asarray([KIND_BY_NAME[k] for k in kinds], np.int8)))
    return Scene(scenario, config, polylines)


def _wrapped(h: np.ndarray) -> np.ndarray:
    """Headings wrapped to [-pi, pi) exactly as ``Tracks.wrapped_heading`` wraps them."""
    with np.errstate(invalid="ignore"):
        return (h.astype(np.float64) + np.pi) % (2.0 * np.pi) - np.pi


def empty_sample(config: FeatureConfig) -> dict[str, np.ndarray]:
    """A sample of zeros / False with the schema's shapes and dtypes."""
    return {s.name: np.zeros(s.shape, s.dtype) for s in sample_arrays(config)}


def _eval_agents(out: dict[str, np.ndarray], t, sel: np.ndarray, cur: int, h0: float,
                 to_ego) -> None:
    """eval_agents_future*: the logged future of the agents in slots 0..len(sel)-1."""
    if not sel.size:
        return
    fsteps = np.arange(cur + 1, cur + 1 + FUTURE_STEPS)
    inside = fsteps < t.num_steps
    fc = np.clip(fsteps, 0, t.num_steps - 1)
    fx, fy = to_ego(t.x[sel][:, fc].astype(np.float64), t.y[sel][:, fc].astype(np.float64))
    fh = _wrap(_wrapped(t.heading[sel][:, fc]) - h0)
    valid = (inside & t.valid[sel][:, fc] & np.isfinite(fx) & np.isfinite(fy)
             & np.isfinite(fh))
    n = sel.size
    out["eval_agents_future"][:n] = np.where(valid[..., None], np.stack([fx, fy], -1), 0.0)
    out["eval_agents_future_heading"][:n] = np.where(valid, fh, 0.0)
    out["eval_agents_future_valid"][:n] = valid


def _select_agents(t, e: int, cur: int, ax_: np.ndarray, ay_: np.ndarray,
                   config: FeatureConfig) -> np.ndarray:
    """Track indices of the agent slots: valid with a finite state at `cur`, inside the
    selection box (ego-frame positions ax_, ay_ (T,)), not the ego, nearest first."""
    state = np.stack([t.heading[:, cur], t.velocity_x[:, cur], t.velocity_y[:, cur],
                      t.length[:, cur], t.width[:, cur]], axis=1)
    ok = (t.valid[:, cur] & np.isfinite(ax_) & np.isfinite(ay_) & np.isfinite(state).all(axis=1)
          & (ax_ >= -config.agent_box_behind_m) & (ax_ <= config.agent_box_ahead_m)
          & (np.abs(ay_) <= config.agent_box_side_m))
    ok[e] = False
    cand = np.flatnonzero(ok)
    dist = np.hypot(ax_[cand], ay_[cand])
    return cand[np.argsort(dist, kind="stable")[:config.num_agents]]


def agent_tracks(scenario: Scenario, ego_track_index: int, config: FeatureConfig
                 ) -> np.ndarray:
    """(n,) track indices of the agents `extract_sample` puts in slots 0..n-1 of its sample
    (the closed-loop simulator moves those tracks)."""
    t, e, cur = scenario.tracks, int(ego_track_index), int(scenario.current_time_index)
    h0 = float(_wrapped(t.heading[e, cur]))
    c0, s0 = np.cos(h0), np.sin(h0)
    dx, dy = t.x[:, cur] - float(t.x[e, cur]), t.y[:, cur] - float(t.y[e, cur])
    return _select_agents(t, e, cur, c0 * dx + s0 * dy, -s0 * dx + c0 * dy, config)


def _eval_arrays(out: dict[str, np.ndarray], scene: Scene, t, e: int, sel: np.ndarray,
                 cur: int, pose: tuple[float, float, float], to_ego,
                 config: FeatureConfig) -> None:
    """The evaluation-only arrays: the agents' logged futures, the ego's size, the drivable
    lanes and road edges near the ego (with heights and the edges' continuations)."""
    x0, y0, h0 = pose
    _eval_agents(out, t, sel, cur, h0, to_ego)
    out["eval_ego_size"][:] = (t.length[e, cur], t.width[e, cur])
    origin = np.array([x0, y0])
    ground = float(t.z[e, cur]) - 0.5 * float(t.height[e, cur])
    ground = ground if np.isfinite(ground) else 0.0
    for (name, num), poly, r in zip((("eval_lanes", EVAL_LANES), ("eval_road_edges",
                                     EVAL_ROAD_EDGES)), scene.eval_polylines, (0, 1)):
        pts, ends, ends_valid, radius = _eval_pieces(poly, origin, num, config, heights=r == 1)
        n = len(pts)
        if n:
            out[name][:n] = np.stack(to_ego(pts[..., 0], pts[..., 1]), axis=-1)
            out[f"{name}_valid"][:n] = True
        if r == 1 and n:
            out["eval_road_edges_z"][:n] = pts[..., 2] - ground
            ex, ey = to_ego(ends[..., 0], ends[..., 1])
            out["eval_road_edges_ends"][:n] = np.where(
                ends_valid[..., None], np.stack([ex, ey, ends[..., 2] - ground], -1), 0.0)
            out["eval_road_edges_ends_valid"][:n] = ends_valid
        out["eval_map_radius"][r] = radius


def extract_sample(scenario: Scenario, ego_track_index: int, config: FeatureConfig,
                   scene: Scene | None = None, eval_arrays: bool = True
                   ) -> dict[str, np.ndarray]:
    """The sample of one ego track: a dict name -> array as in ``sample_arrays(config)``.

    Args:
        scenario: the decoded scenario.
        ego_track_index: index of the ego in ``scenario.tracks``.
        config: the feature parameters.
        scene: ``prepare_scene(scenario, config)``, to share its work between the egos of
            one scenario; built here when None.
        eval_arrays: False leaves the evaluation-only arrays (``eval_*``) zero: a planner
            input needs none of them (the closed-loop simulator builds one per replan).

    Raises:
        ValueError: the index names no track, or the ego is not valid with a finite state at
            the current step (the frame is undefined); curation rejects such egos.
    """
    if scene is None:
        scene = prepare_scene(scenario, config, eval_arrays)
    elif scene.scenario is not scenario or scene.config != config:
        raise ValueError("extract_sample: scene was prepared for another scenario or config")
    t = scenario.tracks
    num_tracks, num_steps = t.num_tracks, t.num_steps
    cur = int(scenario.current_time_index)
    e = int(ego_track_index)
    if not 0 <= e < num_tracks:
        raise ValueError(f"ego track index {e} out of range (0..{num_tracks - 1})")
    if not (0 <= cur < num_steps and t.valid[e, cur]):
        raise ValueError(f"ego track {e} is not valid at the current step {cur}")
    ego_heading = _wrapped(t.heading[e])  # (S,): the ego's row of Scene.heading
    x0, y0, h0 = float(t.x[e, cur]), float(t.y[e, cur]), float(ego_heading[cur])
    if not np.isfinite([x0, y0, h0]).all():
        raise ValueError(f"ego track {e} has a non-finite state at the current step {cur}")
    c0, s0 = np.cos(h0), np.sin(h0)

    def to_ego(x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        dx, dy = x - x0, y - y0
        return c0 * dx + s0 * dy, -s0 * dx + c0 * dy

    def rotate(vx: np.ndarray, vy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return c0 * vx + s0 * vy, -s0 * vx + c0 * vy

    out = empty_sample(config)

    # Ego history, steps cur-10 .. cur.
    steps = np.arange(cur - HISTORY_STEPS + 1, cur + 1)
    inside = (steps >= 0) & (steps < num_steps)
    sc = np.clip(steps, 0, num_steps - 1)
    valid = inside & t.valid[e, sc]
    hx, hy = to_ego(t.x[e, sc], t.y[e, sc])
    dh = ego_heading[sc] - h0
    hvx, hvy = rotate(t.velocity_x[e, sc].astype(np.float64),
                      t.velocity_y[e, sc].astype(np.float64))
    hist = np.stack([hx, hy, np.cos(dh), np.sin(dh), hvx, hvy], axis=1)
    valid &= np.isfinite(hist).all(axis=1)
    out["ego_history"][valid] = hist[valid]
    out["ego_history_valid"][:] = valid

    # Agents.
    ax_, ay_ = to_ego(t.x[:, cur], t.y[:, cur])
    sel = _select_agents(t, e, cur, ax_, ay_, config)
    n = sel.size
    if n:
        avx, avy = rotate(t.velocity_x[sel, cur].astype(np.float64),
                          t.velocity_y[sel, cur].astype(np.float64))
        yaw = _wrapped(t.heading[sel, cur]) - h0
        otype = t.object_type[sel]
        parked = parked_flags(t, sel, cur, config, lanes=lambda: scene.lanes)
        agents = np.stack([ax_[sel], ay_[sel], avx, avy, np.cos(yaw), np.sin(yaw),
                           t.length[sel, cur], t.width[sel, cur],
                           otype == ObjectType.VEHICLE, otype == ObjectType.PEDESTRIAN,
                           parked], axis=1)
        out["agents"][:n] = agents
        out["agents_valid"][:n] = True
    if eval_arrays:
        _eval_arrays(out, scene, t, e, sel, cur, (x0, y0, h0), to_ego, config)
    # Map.
    pts, dirs, attrs = scene.polylines.nearest_pieces(
        np.array([x0, y0]), config.num_map_polylines, config.points_per_polyline,
        config.map_polyline_max_length_m)
    m = pts.shape[0]
    if m:
        mx, my = to_ego(pts[..., 0], pts[..., 1])
        dx, dy = rotate(dirs[..., 0], dirs[..., 1])
        k = config.points_per_polyline
        out["map"][:m] = np.concatenate(
            [np.stack([mx, my, dx, dy], axis=-1),
             np.broadcast_to(attrs[:, None, :], (m, k, attrs.shape[1]))], axis=-1)
        out["map_valid"][:m] = True

    # Future, goals.
    fsteps = np.arange(cur + 1, cur + 1 + FUTURE_STEPS)
    inside = fsteps < num_steps
    fc = np.clip(fsteps, 0, num_steps - 1)
    fx, fy = to_ego(t.x[e, fc], t.y[e, fc])
    fh = ego_heading[fc] - h0
    truth = inside & t.valid[e, fc] & np.isfinite(fx) & np.isfinite(fy) & np.isfinite(fh)
    known = np.concatenate([[0], np.flatnonzero(truth) + 1])  # 0 = the current step
    kx = np.concatenate([[0.0], fx[truth]])
    ky = np.concatenate([[0.0], fy[truth]])
    kh = np.unwrap(np.concatenate([[0.0], _wrap(fh[truth])]))
    q = np.arange(1, FUTURE_STEPS + 1)
    out["future"][:] = np.stack([np.interp(q, known, kx), np.interp(q, known, ky)], axis=1)
    out["future_heading"][:] = _wrap(np.interp(q, known, kh))
    out["future_valid"][:] = truth
    last_known = int(known[-1])  # future step (1..80) of the last valid state, 0 if none

    route_steps = np.asarray(config.goal_route_steps)
    gvalid = route_steps <= last_known
    out["goal_route"][gvalid] = out["future"][route_steps[gvalid] - 1]
    out["goal_route_valid"][:] = gvalid
    if config.goal_endpoint_step <= last_known:
        out["goal_endpoint"][:] = out["future"][config.goal_endpoint_step - 1]
        out["goal_endpoint_valid"][...] = True
    return out

