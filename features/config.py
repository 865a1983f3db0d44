"""Configuration of the per-sample feature extraction (the ``[features]`` table of pipeline.toml).

Units are SI: metres, seconds, m/s, radians.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, fields
from typing import Any

# Names of the map feature kinds usable as polylines, as in pipeline.toml.
MAP_FEATURE_TYPES = ("lane", "road_line", "road_edge", "stop_sign", "crosswalk",
                     "speed_bump", "driveway")
PARKED_RULES = ("causal", "full_track")

# Fixed by the WOMD layout: 10 Hz, 11 history steps (current included), 80 future steps.
STEP_S = 0.1
HISTORY_STEPS = 11
FUTURE_STEPS = 80
FUTURE_HORIZON_S = FUTURE_STEPS * STEP_S


def offset_steps(offset_s: float) -> int:
    """Future step (1..80) of a goal time offset in seconds: round(offset_s / 0.1)."""
    return int(round(offset_s / STEP_S))


@dataclass(frozen=True)
class FeatureConfig:
    """Parameters of :func:`features.extract.extract_sample`.

    Attributes:
        num_agents: A, surrounding agents kept per sample (nearest first).
        agent_box_ahead_m, agent_box_behind_m, agent_box_side_m: the agent selection box in
            the ego frame at the current step (x in [-behind, ahead], |y| <= side).
        num_map_polylines: P, map polylines kept per sample (nearest first).
        points_per_polyline: points each polyline is resampled to (evenly by arc length).
        map_feature_types: feature kinds used as polylines (names of MAP_FEATURE_TYPES).
        map_polyline_max_length_m: a polyline longer than this is split into equal pieces no
            longer than it before resampling, each piece a candidate polyline; 0 = never split
            (a whole lane, up to ~130 m, is then 10 points).
        parked_rule: "causal" (steps 0..current only) or "full_track" (the reference's rule,
            stationary over the whole track: it leaks the future; for comparison only).
        parked_speed_mps: an agent is stationary when its speed stays below this.
        parked_lane_offset_m: causal rule: a stationary vehicle is "on a lane" when a lane
            centerline segment lies within this distance of its centre ...
        parked_misalign_rad: ... and that segment's direction is within this angle of the
            vehicle's heading (0.5236 rad = 30 deg).
        goal_route_offsets_s: route goal times after the current step (s), each in (0, 8].
        goal_endpoint_s: endpoint goal time after the current step (s), in (0, 8].
        samples_per_chunk: samples per Zarr chunk along the sample axis (used by the stage).
    Goal offsets are rounded to the 10 Hz grid (a multiple of 0.1 s is required).
    """

    num_agents: int = 16
    agent_box_ahead_m: float = 80.0
    agent_box_behind_m: float = 15.0
    agent_box_side_m: float = 30.0
    num_map_polylines: int = 64
    points_per_polyline: int = 10
    map_feature_types: tuple[str, ...] = ("lane", "road_edge")
    map_polyline_max_length_m: float = 20.0
    parked_rule: str = "causal"
    parked_speed_mps: float = 0.5
    parked_lane_offset_m: float = 1.5
    parked_misalign_rad: float = 0.5236
    goal_route_offsets_s: tuple[float, ...] = (1.0, 2.0, 3.0, 4.0, 5.0)
    goal_endpoint_s: float = 8.0
    samples_per_chunk: int = 64

    def __post_init__(self) -> None:
        for name in ("num_agents", "num_map_polylines", "points_per_polyline",
                     "samples_per_chunk"):
            _check_int(name, getattr(self, name))
        _at_least("num_agents", self.num_agents, 0)
        _at_least("num_map_polylines", self.num_map_polylines, 0)
        _at_least("points_per_polyline", self.points_per_polyline, 2)
        _at_least("samples_per_chunk", self.samples_per_chunk, 1)
        for name in ("agent_box_ahead_m", "agent_box_behind_m", "agent_box_side_m",
                     "map_polyline_max_length_m", "parked_speed_mps", "parked_lane_offset_m",
                     "parked_misalign_rad", "goal_endpoint_s"):
            object.__setattr__(self, name, _check_float(name, getattr(self, name)))
            _at_least(name, getattr(self, name), 0.0)
        if not self.parked_misalign_rad <= math.pi:
            raise ValueError(f"parked_misalign_rad: must be <= pi, got {self.parked_misalign_rad}")

        types = self.map_feature_types
        if isinstance(types, str) or not isinstance(types, (tuple, list)):
            raise ValueError(f"map_feature_types: must be a sequence of names, got {types!r}")
        types = tuple(types)
        if not types:
            raise ValueError("map_feature_types: must name at least one kind")
        for t in types:
            if t not in MAP_FEATURE_TYPES:
                raise ValueError(f"map_feature_types: unknown kind {t!r} "
                                 f"(choose from {', '.join(MAP_FEATURE_TYPES)})")
        if len(set(types)) != len(types):
            raise ValueError(f"map_feature_types: duplicated kind in {types!r}")
        object.__setattr__(self, "map_feature_types", types)

        if self.parked_rule not in PARKED_RULES:
            raise ValueError(f"parked_rule: must be one of {PARKED_RULES}, "
                             f"got {self.parked_rule!r}")

        offsets = self.goal_route_offsets_s
        if isinstance(offsets, (str, bytes)) or not isinstance(offsets, (tuple, list)):
            raise ValueError("goal_route_offsets_s: must be a sequence of seconds, "
                             f"got {offsets!r}")
        offsets = tuple(_check_float("goal_route_offsets_s", o) for o in offsets)
        if not offsets:
            raise ValueError("goal_route_offsets_s: must hold at least one offset")
        for o in offsets:
            _check_offset("goal_route_offsets_s", o)
        object.__setattr__(self, "goal_route_offsets_s", offsets)
        _check_offset("goal_endpoint_s", self.goal_endpoint_s)

    @classmethod
    def from_mapping(cls, d: Mapping[str, Any]) -> FeatureConfig:
        """Build from a mapping such as the ``[features]`` TOML table (lists become tuples).

        Raises:
            ValueError: an unknown key or a bad value (the message names the key).
        """
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"{unknown[0]}: unknown features parameter")
        kwargs = {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}
        return cls(**kwargs)

    @classmethod
    def from_stored(cls, d: Mapping[str, Any]) -> FeatureConfig:
        """The config a stored artifact was built with (its manifest's ``config``): keys it
        predates take their defaults, keys this version no longer has are ignored (they did
        not change what it holds). Raises ValueError on a bad value."""
        known = {f.name for f in fields(cls)}
        return cls.from_mapping({k: v for k, v in d.items() if k in known})

    def to_dict(self) -> dict[str, Any]:
        """Plain values (tuples as lists), e.g. for a manifest."""
        return {f.name: list(v) if isinstance(v := getattr(self, f.name), tuple) else v
                for f in fields(self)}

    @property
    def goal_route_steps(self) -> tuple[int, ...]:
        """Future step (1..80) of each route goal."""
        return tuple(offset_steps(o) for o in self.goal_route_offsets_s)

    @property
    def goal_endpoint_step(self) -> int:
        return offset_steps(self.goal_endpoint_s)


def _check_int(name: str, v: Any) -> None:
    if isinstance(v, bool) or not isinstance(v, int):
        raise ValueError(f"{name}: must be an integer, got {v!r}")


def _check_float(name: str, v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ValueError(f"{name}: must be a number, got {v!r}")
    v = float(v)
    if not math.isfinite(v):
        raise ValueError(f"{name}: must be finite, got {v!r}")
    return v


def _at_least(name: str, v: float, lo: float) -> None:
    if v < lo:
        raise ValueError(f"{name}: must be >= {lo}, got {v!r}")


def _check_offset(name: str, o: float) -> None:
    if not 0.0 < o <= FUTURE_HORIZON_S + 1e-9:
        raise ValueError(f"{name}: offsets must be in (0, {FUTURE_HORIZON_S}] s, got {o!r}")
    if abs(o / STEP_S - round(o / STEP_S)) > 1e-6:
        raise ValueError(f"{name}: offsets must be multiples of {STEP_S} s, got {o!r}")
