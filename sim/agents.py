"""Reactive agents: each follows its own logged path with an IDM speed (numpy, float64,
vectorised over B rollouts x A agents).

:class:`IDMAgents` starts from the agents' states at the current step (10) and their logged
states at steps 11..90 (scene frame). Choices:

- **Path**: the polyline of the agent's position at step 10 followed by its valid logged
  positions (an invalid step repeats the last valid one). The agent's state is its arc
  position ``s`` on the path and its speed ``v``; its position is the path's point at
  ``s``, its heading the logged headings of the two path vertices around it interpolated
  (so an agent on schedule has its logged pose). At the path's end (the last logged
  point) it stops and holds that point.
- **Desired speed** ``v0``: the agent's logged speed ``preview_steps`` (10: 1 s) after the
  step being simulated (the Savitzky-Golay derivative, 9 steps, quadratic, of its arc length
  by time; over a gap in its log the arc is interpolated, after its log ends extrapolated at
  its last second's speed), so an agent that waited at a light in the log waits and leaves
  when the log left; the 1 s preview offsets IDM's lag behind a changing v0 (a log braking
  from 10 to 4 m/s at 1.5 m/s^2: 5.6 m behind without it, 0.24 m with it). Below
  ``stop_speed_m_s`` (0.2 m/s) the log stands: the free-road term then brakes the agent to a
  stop (``-min(brake_max, v / dt)``) instead of dividing by a vanishing ``v0``.
- **IDM** (nuPlan's ``IDMPolicy``, its parameters)::

      s* = s0 + max(0, v T + v (v - v_lead) / (2 sqrt(a_max b)))
      a  = a_max (1 - (v / v0)^delta - (s* / max(gap, s0))^2)      (no lead: no last term)

  with s0 = min_gap_m 1.0 m, T = headway_s 1.5 s, a_max = max_accel 1.0 m/s^2,
  b = max_decel 2.0 m/s^2, delta = 4; ``a`` clipped to [-brake_max, a_max]. nuPlan clips
  at -b; here the hard clamp ``brake_max`` defaults to the bicycle model's 6 m/s^2 (an
  agent brakes as hard as the ego can when the gap demands it; b still sets the comfortable
  braking of s*). Integration as :func:`sim.dynamics.step`: ``v' = max(v + a dt, 0)``, the
  arc advances ``(v + v') / 2`` dt (the stopping distance where the speed reaches 0).
- **Leader**: the nearest box ahead along the agent's path, among the ego and the other
  agents valid at this step: a box counts when its centre projects on the path ahead of the
  agent's centre (within ``lookahead_m``) at a lateral distance of at most half the two
  widths + ``lateral_margin_m`` (1.0 m: the brief's half lane width, 1.75 m, would catch
  cars in the next lane, 3.5-3.7 m away). gap = arc distance between the centres - half the
  agent's length - the leader's half extent along the path; the leader's speed is its
  speed along the path (0 for oncoming or crossing traffic moving against it).
- **Who moves**: an agent not valid at step 10, or marked ``replay`` (e.g. pedestrians and
  cyclists, which nuPlan replays from the log), is replayed as logged. An agent parked
  (``parked``) or not moving in the log (every valid logged position within
  ``static_distance_m``, 1 m, of its step-10 position) stays where it is. The others are IDM
  agents.
- **Validity**: an agent is valid at a step when it was valid at step 10 and its log is valid
  at that step (it appears and disappears as in the log; log replay and IDM agents then
  have the same agents present at each step).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.signal import savgol_filter

from features.config import STEP_S
from sim.dynamics import wrap_angle

_EPS = 1e-9


@dataclass(frozen=True)
class IDMConfig:
    """nuPlan's IDM parameters and this module's leader search (see the module docstring).

    Attributes:
        headway_s: desired time headway T, s.
        max_accel: a_max, m/s^2.
        max_decel: b, the comfortable deceleration in s*, m/s^2.
        min_gap_m: s0, nuPlan's ``min_gap_to_lead_agent``, m.
        exponent: delta.
        brake_max: the hard clamp of the deceleration, m/s^2.
        stop_speed_m_s: a desired speed below this means stop.
        lateral_margin_m: lateral tolerance of a leader beyond half the two widths, m.
        lookahead_m: how far along its path an agent looks for a leader, m.
        static_distance_m: an agent whose valid logged positions all stay this near its
            step-10 position is static.
        preview_steps: the desired speed is the logged speed this many steps after the step
            being simulated (IDM's free-road term lags a changing v0 by about 1 s).
        dt: seconds per step.
    """

    headway_s: float = 1.5
    max_accel: float = 1.0
    max_decel: float = 2.0
    min_gap_m: float = 1.0
    exponent: float = 4.0
    brake_max: float = 6.0
    stop_speed_m_s: float = 0.2
    lateral_margin_m: float = 1.0
    lookahead_m: float = 80.0
    static_distance_m: float = 1.0
    preview_steps: int = 10
    dt: float = STEP_S


def _ffill(values: np.ndarray, valid: np.ndarray, first: np.ndarray) -> np.ndarray:
    """Invalid entries of values (B, A, T, ...) along T replaced by the last valid one,
    ``first`` (B, A, ...) before any."""
    t = np.arange(valid.shape[-1])
    last = np.maximum.accumulate(np.where(valid, t, -1), axis=-1)
    idx = np.maximum(last, 0).reshape(last.shape + (1,) * (values.ndim - valid.ndim))
    picked = np.take_along_axis(values, idx, axis=2)
    mask = (last < 0).reshape(idx.shape)
    return np.where(mask, first[:, :, None], picked)


def _timed_arc(arc: np.ndarray, present: np.ndarray, dt: float) -> np.ndarray:
    """The arc length (B, A, T) by time for the speed estimate: over a gap in the log
    linearly interpolated between the valid steps around it, after the log's last valid
    step extrapolated at its speed over the last second (a log that leaves the scene is not
    a stop). ``present`` (B, A, T) marks the valid steps (step 10 always)."""
    t = np.arange(arc.shape[-1])
    prev = np.maximum.accumulate(np.where(present, t, 0), axis=-1)
    nxt = np.minimum.accumulate(np.where(present, t, t.size)[..., ::-1], axis=-1)[..., ::-1]
    a_prev = np.take_along_axis(arc, prev, -1)
    a_next = np.take_along_axis(arc, np.minimum(nxt, t.size - 1), -1)
    frac = (t - prev) / np.maximum(nxt - prev, 1)
    inside = a_prev + frac * (a_next - a_prev)
    last = prev[..., -1:]
    back = np.maximum(last - 10, 0)
    v_last = (np.take_along_axis(arc, last, -1) - np.take_along_axis(inside, back, -1)) / (
        np.maximum(last - back, 1) * dt)
    tail = a_prev + v_last * (t - prev) * dt
    return np.where(nxt < t.size, inside, tail)


def idm_accel(v: np.ndarray, v0: np.ndarray, gap: np.ndarray, v_lead: np.ndarray,
              has_lead: np.ndarray, config: IDMConfig = IDMConfig()) -> np.ndarray:
    """IDM acceleration (...) of the module docstring, clipped to [-brake_max, max_accel]."""
    c = config
    stop = v0 < c.stop_speed_m_s
    ratio = v / np.where(stop, 1.0, v0)
    free = np.where(stop, -np.minimum(c.brake_max, v / c.dt) / c.max_accel,
                    1.0 - ratio ** c.exponent)
    s_star = c.min_gap_m + np.maximum(
        0.0, v * c.headway_s + v * (v - v_lead) / (2.0 * np.sqrt(c.max_accel * c.max_decel)))
    inter = np.where(has_lead, (s_star / np.maximum(gap, c.min_gap_m)) ** 2, 0.0)
    return np.clip(c.max_accel * (free - inter), -c.brake_max, c.max_accel)


class IDMAgents:
    """Reactive agents on their logged paths (module docstring). Shapes: B rollouts, A agents,
    80 logged steps (11..90)."""

    def __init__(self, xy0: np.ndarray, heading0: np.ndarray, speed0: np.ndarray,
                 size: np.ndarray, valid0: np.ndarray, log_xy: np.ndarray,
                 log_heading: np.ndarray, log_valid: np.ndarray,
                 config: IDMConfig = IDMConfig(), parked: np.ndarray | None = None,
                 replay: np.ndarray | None = None):
        """
        Args:
            xy0: (B, A, 2), heading0: (B, A), speed0: (B, A) the state at step 10.
            size: (B, A, 2) length, width; valid0: (B, A) bool.
            log_xy: (B, A, 80, 2), log_heading: (B, A, 80), log_valid: (B, A, 80) the
                logged states at steps 11..90.
            config: IDM parameters.
            parked: optional (B, A) bool, agents held in place (e.g. features' is_parked).
            replay: optional (B, A) bool, agents replayed as logged (e.g. pedestrians).
        """
        f = np.float64
        self.config = config
        self.size = np.asarray(size, f)
        self.valid0 = np.asarray(valid0, bool)
        self.log_xy = np.asarray(log_xy, f)
        self.log_heading = np.asarray(log_heading, f)
        self.log_valid = np.asarray(log_valid, bool) & self.valid0[..., None]
        xy0, heading0 = np.asarray(xy0, f), np.asarray(heading0, f)
        self.xy0, self.heading0 = xy0, heading0
        # Path vertices at steps 10..90: (B, A, 81, 2), headings (B, A, 81), arc (B, A, 81).
        self.path = np.concatenate(
            [xy0[:, :, None], _ffill(self.log_xy, self.log_valid, xy0)], axis=2)
        self.path_heading = np.concatenate(
            [heading0[:, :, None], _ffill(self.log_heading, self.log_valid, heading0)], axis=2)
        seg = np.linalg.norm(np.diff(self.path, axis=2), axis=-1)
        self.arc = np.concatenate([np.zeros_like(seg[..., :1]), np.cumsum(seg, -1)], -1)
        present = np.concatenate([np.ones_like(self.log_valid[..., :1]), self.log_valid], -1)
        self.log_speed = np.maximum(savgol_filter(
            _timed_arc(self.arc, present, config.dt), 9, 2, deriv=1, delta=config.dt,
            axis=-1, mode="interp"), 0.0)
        moved = np.linalg.norm(self.log_xy - xy0[:, :, None], axis=-1)
        still = ~np.any(self.log_valid & (moved > config.static_distance_m), axis=-1)
        replayed = ~self.valid0 | (False if replay is None else np.asarray(replay, bool))
        held = still | (False if parked is None else np.asarray(parked, bool))
        self.replayed = replayed
        self.static = held & ~replayed
        self.reactive = ~replayed & ~self.static
        d = np.diff(self.path, axis=2)                                       # (B, A, S, 2)
        self._seg_start = self.path[:, :, :-1]
        self._seg_length = np.linalg.norm(d, axis=-1)
        self._seg_unit = d / np.maximum(self._seg_length, _EPS)[..., None]
        self._seg_heading = np.arctan2(self._seg_unit[..., 1], self._seg_unit[..., 0])
        self.s = np.zeros_like(heading0)
        self.v = np.where(self.reactive, np.maximum(np.asarray(speed0, f), 0.0), 0.0)
        self.k = 0

    def _on_path(self) -> tuple[np.ndarray, np.ndarray]:
        """The reactive agents' pose at their arc positions: xy (B, A, 2), heading (B, A)."""
        seg = np.clip(np.sum(self.arc[..., 1:-1] <= self.s[..., None], axis=-1), 0,
                      self.arc.shape[-1] - 2)[..., None]
        a0 = np.take_along_axis(self.arc, seg, -1)[..., 0]
        a1 = np.take_along_axis(self.arc, seg + 1, -1)[..., 0]
        frac = np.clip((self.s - a0) / np.maximum(a1 - a0, _EPS), 0.0, 1.0)
        p0 = np.take_along_axis(self.path, seg[..., None], 2)[:, :, 0]
        p1 = np.take_along_axis(self.path, seg[..., None] + 1, 2)[:, :, 0]
        h0 = np.take_along_axis(self.path_heading, seg, -1)[..., 0]
        h1 = np.take_along_axis(self.path_heading, seg + 1, -1)[..., 0]
        return p0 + frac[..., None] * (p1 - p0), wrap_angle(h0 + frac * wrap_angle(h1 - h0))

    def states(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The agents at the current step 10 + k: xy (B, A, 2), heading (B, A), valid (B, A)."""
        if self.k == 0:
            return self.xy0.copy(), self.heading0.copy(), self.valid0.copy()
        j = self.k - 1
        xy, heading = self._on_path()
        xy = np.where(self.static[..., None], self.xy0, xy)
        heading = np.where(self.static, self.heading0, heading)
        xy = np.where(self.replayed[..., None], self.log_xy[:, :, j], xy)
        heading = np.where(self.replayed, self.log_heading[:, :, j], heading)
        return xy, heading, self.log_valid[:, :, j].copy()

    def speeds(self) -> np.ndarray:
        """The agents' speeds (B, A) at the current step (replayed: their logged speed)."""
        return np.where(self.replayed, self.log_speed[..., self.k], self.v)

    def leaders(self, ego: np.ndarray, ego_size: np.ndarray) -> tuple[np.ndarray, ...]:
        """Each agent's leader (module docstring): gap (B, A) m, leader speed along the path
        (B, A) m/s, has_lead (B, A) bool (only reactive agents have leaders).

        Only (agent, candidate) pairs whose centres are within the look-ahead (plus both
        half-lengths) are projected on the agent's path: a leader farther cannot count."""
        c = self.config
        xy, heading, valid = self.states()
        b, a = heading.shape
        ego = np.asarray(ego, np.float64)
        cand_xy = np.concatenate([xy, ego[:, None, :2]], axis=1)            # (B, C, 2)
        cand_h = np.concatenate([heading, ego[:, None, 2]], axis=1)
        cand_v = np.concatenate([self.speeds(), ego[:, None, 3]], axis=1)
        cand_size = np.concatenate([self.size, np.asarray(ego_size, np.float64)[:, None]], 1)
        cand_ok = np.concatenate([valid, np.ones((b, 1), bool)], axis=1)
        here = self._on_path()[0]
        reach = (c.lookahead_m + c.lateral_margin_m
                 + 0.5 * (self.size[:, :, None].sum(-1) + cand_size[:, None].sum(-1)))
        near = np.linalg.norm(cand_xy[:, None] - here[:, :, None], axis=-1) <= reach
        not_self = ~np.eye(a, a + 1, dtype=bool)[None]
        pairs = near & cand_ok[:, None, :] & not_self & self.reactive[..., None]
        gap = np.full((b, a, a + 1), np.inf)
        along = np.zeros((b, a, a + 1))
        bi, ai, ci = np.nonzero(pairs)
        if bi.size:
            gap[bi, ai, ci], along[bi, ai, ci] = self._pair_gaps(
                bi, ai, cand_xy[bi, ci], cand_h[bi, ci], cand_v[bi, ci], cand_size[bi, ci])
        lead = np.argmin(gap, axis=-1)[..., None]
        lead_gap = np.take_along_axis(gap, lead, -1)[..., 0]
        lead_v = np.take_along_axis(along, lead, -1)[..., 0]
        has = np.isfinite(lead_gap)
        return np.where(has, lead_gap, 0.0), np.where(has, lead_v, 0.0), has

    def _pair_gaps(self, bi: np.ndarray, ai: np.ndarray, xy: np.ndarray, heading: np.ndarray,
                   speed: np.ndarray, size: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(gap (P,) m, inf where the candidate is not a leader; its speed along the path
        (P,)) of P (agent, candidate) pairs: agent (bi, ai), candidates' xy (P, 2), heading,
        speed (P,), size (P, 2)."""
        c = self.config
        start, unit = self._seg_start[bi, ai], self._seg_unit[bi, ai]       # (P, S, 2)
        length, s = self._seg_length[bi, ai], self.s[bi, ai]                 # (P, S), (P,)
        rel = xy[:, None] - start
        t = np.clip(np.sum(rel * unit, -1), 0.0, length)
        lateral = np.linalg.norm(rel - t[..., None] * unit, axis=-1)
        seg_arc = self.arc[bi, ai, :-1] + t                                  # (P, S)
        ahead = (seg_arc > s[:, None]) & (seg_arc <= s[:, None] + c.lookahead_m)
        lateral = np.where(ahead & (length > _EPS), lateral, np.inf)
        best = np.argmin(lateral, axis=-1)[:, None]
        lat = np.take_along_axis(lateral, best, -1)[:, 0]
        s_c = np.take_along_axis(seg_arc, best, -1)[:, 0]
        dh = heading - np.take_along_axis(self._seg_heading[bi, ai], best, -1)[:, 0]
        ext = 0.5 * (size[:, 0] * np.abs(np.cos(dh)) + size[:, 1] * np.abs(np.sin(dh)))
        gap = s_c - s - 0.5 * self.size[bi, ai, 0] - ext
        tol = 0.5 * (self.size[bi, ai, 1] + size[:, 1]) + c.lateral_margin_m
        return np.where(lat <= tol, gap, np.inf), np.maximum(speed * np.cos(dh), 0.0)

    def advance(self, ego: np.ndarray, ego_size: np.ndarray) -> None:
        """One step (dt) of every agent, reacting to the ego (B, 4) ``[x, y, heading, speed]``
        of size (B, 2) (length, width) at the current step."""
        c = self.config
        if self.k >= self.log_valid.shape[-1]:
            raise IndexError("IDMAgents: the log ends at step 90; no step beyond it")
        gap, v_lead, has = self.leaders(ego, ego_size)
        v0 = self.log_speed[..., min(self.k + 1 + c.preview_steps, self.arc.shape[-1] - 1)]
        accel = idm_accel(self.v, v0, gap, v_lead, has, c)
        v_new = np.maximum(self.v + accel * c.dt, 0.0)
        stops = self.v + accel * c.dt < 0.0
        tau = np.where(stops, self.v / np.where(stops, -accel, 1.0), c.dt)
        s_new = self.s + 0.5 * (self.v + v_new) * tau
        end = self.arc[..., -1]
        at_end = s_new >= end
        self.s = np.where(self.reactive, np.minimum(s_new, end), self.s)
        self.v = np.where(self.reactive & ~at_end, v_new, 0.0)
        self.k += 1
