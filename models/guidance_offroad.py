"""The off-road guidance costs (see models.guidance): the ego's box against the road edges
of the scene's map (the safety metric's rule), and the distance from drivable lane
centrelines (the previous rule; the fallback for a map without road edges)."""

from __future__ import annotations

from collections.abc import Mapping

import torch
from torch import Tensor

from features.extract import LANE_BIKE
from features.schema import MAP_CHANNELS
from models.geometry import (DT, box_corners, edge_signed_distance, point_segment_distance,
                             strided_waypoints)

_MAP_XY = [MAP_CHANNELS.index("x"), MAP_CHANNELS.index("y")]
_MAP_IS_LANE, _MAP_TYPE = MAP_CHANNELS.index("is_lane"), MAP_CHANNELS.index("type_code")
_MAP_IS_EDGE = MAP_CHANNELS.index("is_road_edge")
_BIG = 1e6
_SEG_EPS = 1e-12               # m^2 under the distances' square roots: finite gradients at 0
OFFROAD_RULES = ("road_edge", "lane")
"""GuidanceConfig.offroad_rule: the road-edge rule (lanes where a map has no edge), lanes."""


def map_extent(scene: Mapping[str, Tensor]) -> tuple[Tensor, Tensor, Tensor]:
    """(lo (B, 2), hi (B, 2), radius (B,)) of the scene's stored map: the bounding box of its
    valid points and, where the store kept its maximum of polylines (the nearest ones), the
    farthest kept polyline's distance from the ego (within it every polyline is kept;
    _BIG where the store kept fewer)."""
    xy, valid = scene["map"][..., _MAP_XY], scene["map_valid"]            # (B, P, Q, 2)
    pts = xy.flatten(1, 2)
    ok = valid[:, :, None].expand(-1, -1, xy.shape[2]).flatten(1, 2)[..., None]
    lo, hi = torch.where(ok, pts, _BIG).amin(dim=1), torch.where(ok, pts, -_BIG).amax(dim=1)
    far = torch.where(valid, xy.norm(dim=-1).amin(dim=-1), 0.0).amax(dim=1)
    return lo, hi, torch.where(valid.all(dim=1), far, torch.full_like(far, _BIG))


def _inside(points: Tensor, lo: Tensor, hi: Tensor, radius: Tensor) -> Tensor:
    """(B, ...) points (B, ..., 2) inside the box lo..hi (B, 2) and nearer than radius (B,)."""
    shape = (points.shape[0],) + (1,) * (points.ndim - 2)
    inside = ((points >= lo.reshape(*shape, 2)) & (points <= hi.reshape(*shape, 2))).all(-1)
    return inside & (points.norm(dim=-1) < radius.reshape(shape))


class OffroadCost:
    """Distance beyond half a lane width from every drivable lane centreline.

    Drivable: valid map polylines of the lane kind whose lane type is not a bike lane;
    segments join consecutive points of a polyline. Cost per plan: sum over every `stride`-th
    waypoint (0.8 s by default) of relu(distance to the nearest segment - half lane width)^2
    * (stride dt), over the waypoints the stored map covers: inside the bounding box of the
    scene's map points (grown by the half width), and, where the store kept its maximum of
    polylines (the nearest ones), nearer the ego than the farthest kept one minus the half
    width. A scene without a drivable lane costs 0.

    The nearest segment is searched among the four beside the waypoint's nearest centreline
    point of every other point (found without gradient by `torch.cdist`); with points at most
    2.2 m apart (10 per <= 20 m piece), searched 4.4 m apart, this overestimates the distance
    by at most sqrt(d^2 + 2.2^2) - d, and only where two lanes are about equally near.
    """

    def __init__(self, scene: Mapping[str, Tensor], half_lane_width_m: float = 1.75,
                 stride: int = 8) -> None:
        m = scene["map"]                                                  # (B, P, Q, 17)
        b, p, q = m.shape[:3]
        drivable = scene["map_valid"] & (m[..., 0, _MAP_IS_LANE] > 0.5) \
            & (m[..., 0, _MAP_TYPE].round() != LANE_BIKE)                 # (B, P)
        xy = m[..., _MAP_XY]
        # Segment j of polyline i joins points j and j + 1; the last point of a polyline
        # repeats itself (a zero-length segment), so each point n has segments n - 1 and n.
        nxt = torch.cat([xy[:, :, 1:], xy[:, :, -1:]], dim=2)
        self.a, self.b = xy.flatten(1, 2), nxt.flatten(1, 2)              # (B, P*Q, 2)
        # the search looks at every other point: the segments beside the nearest one
        # (2 on each side) hold the nearest segment along that polyline
        self.q = q
        self.points = torch.where(drivable[..., None, None], xy, _BIG)[:, :, ::2].flatten(1, 2)
        self.has_lane = drivable.any(dim=1)                               # (B,)
        self.half_width = half_lane_width_m
        self.stride = stride
        lo, hi, radius = map_extent(scene)
        self.lo, self.hi = lo - half_lane_width_m, hi + half_lane_width_m
        self.radius = radius - half_lane_width_m

    def covered(self, points: Tensor) -> Tensor:
        """Whether the stored map covers points (B, ..., 2): (B, ...)."""
        return _inside(points, self.lo, self.hi, self.radius)

    def distance(self, plans: Tensor) -> Tensor:
        """Distance (B, K, T) of each waypoint of plans (B, K, T, 2) to the nearest drivable
        centreline segment (see the class docstring); _BIG without a drivable lane."""
        b, k, t = plans.shape[:3]
        flat = plans.reshape(b, k * t, 2)
        with torch.no_grad():
            near = torch.cdist(flat.to(self.points.dtype), self.points).argmin(dim=-1)
            per = (self.q + 1) // 2                                       # searched per polyline
            line, j = near // per, 2 * (near % per)                       # point j of polyline
            offsets = torch.arange(-2, 2, device=plans.device)
            j = (j[..., None] + offsets).clamp(0, self.q - 1)            # segments j-2 .. j+1
            seg = line[..., None] * self.q + j                            # (B, K*T, 4)
        rows = torch.arange(b, device=plans.device)[:, None, None]
        a, e = self.a[rows, seg], self.b[rows, seg]                       # (B, K*T, 2C, 2)
        d = point_segment_distance(flat[:, :, None], a, e, _SEG_EPS).amin(dim=-1)
        d = torch.where(self.has_lane[:, None], d, torch.full_like(d, _BIG))
        return d.reshape(b, k, t)

    def __call__(self, plans: Tensor) -> Tensor:
        plans = plans[:, :, self.stride - 1::self.stride]                 # (B, K, T', 2)
        excess = (self.distance(plans) - self.half_width).clamp(min=0)
        excess = excess * (self.covered(plans) & self.has_lane[:, None, None])
        return excess.square().sum(dim=-1) * (DT * self.stride)


def chained_ends(lines: Tensor, valid: Tensor, tol_m: float = 1e-3
                 ) -> tuple[tuple[Tensor, Tensor], tuple[Tensor, Tensor]]:
    """(before, after) of polyline pieces (B, L, P, 2), valid (B, L), as
    :func:`models.geometry.edge_signed_distance` takes them: the second-to-last point of the
    valid piece whose last point is this one's first (within tol_m), and the second point
    of the one whose first point is this one's last (the first such piece; none: invalid)."""
    gap = torch.cdist(lines[:, :, -1], lines[:, :, 0])                # (B, L from, L to)
    link = (gap <= tol_m) & valid[:, :, None] & valid[:, None, :]
    link &= ~torch.eye(lines.shape[1], dtype=torch.bool, device=lines.device)
    nxt, prv = link.float().argmax(dim=2), link.float().argmax(dim=1)  # first match
    rows = torch.arange(lines.shape[0], device=lines.device)[:, None]
    after = (lines[rows, nxt, 1], link.any(dim=2))
    before = (lines[rows, prv, -2], link.any(dim=1))
    return before, after


class EdgeOffroadCost:
    """The ego's box beyond the road edges of the scene's map (the safety metric's rule).

    Road edges: valid map polylines of the road-edge kind, the road on their left. The box
    (`length_m` x `width_m`, centred on the waypoint, along :func:`step_direction`) is
    judged at every `stride`-th step (0.8 s by default): sum over its corners of
    relu(signed distance + margin)^2 * (stride dt), where the stored map covers the corner:
    the box centre inside the bounding box of the map's points grown by half the box's
    diagonal, and the corner's distance from the ego plus its distance to the edge below
    the farthest stored polyline's, when the store kept its maximum of them. A scene
    without a road edge in its map takes the lane rule (:class:`OffroadCost`) instead."""

    def __init__(self, scene: Mapping[str, Tensor], length_m: float = 4.8,
                 width_m: float = 2.0, margin_m: float = 0.3, half_lane_width_m: float = 1.5,
                 stride: int = 8) -> None:
        m = scene["map"]                                                  # (B, P, Q, 17)
        edge = scene["map_valid"] & (m[..., 0, _MAP_IS_EDGE] > 0.5)       # (B, P)
        has_edge = edge.any(dim=1)                                        # (B,)
        # each scene is judged by one rule: only its own rule's geometry is computed
        self.edged = has_edge.nonzero()[:, 0]
        self.laned = (~has_edge).nonzero()[:, 0]
        sub = {key: value[self.edged] for key, value in scene.items()}
        self.lines = sub["map"][..., _MAP_XY]
        edge = edge[self.edged]
        self.valid = edge[..., None].expand(-1, -1, m.shape[2])
        self.before, self.after = chained_ends(self.lines, edge)
        self.lanes = (OffroadCost({key: value[self.laned] for key, value in scene.items()},
                                  half_lane_width_m, stride) if len(self.laned) else None)
        self.extent = map_extent(sub)
        self.size = torch.tensor([length_m, width_m], dtype=m.dtype, device=m.device)
        self.margin, self.stride = margin_m, stride

    def __call__(self, plans: Tensor) -> Tensor:
        if self.lanes is None:
            return self._edges(plans)
        if not len(self.edged):
            return self.lanes(plans)
        cost = plans.new_zeros(plans.shape[:2])
        cost = cost.index_put((self.edged,), self._edges(plans[self.edged]))
        return cost.index_put((self.laned,), self.lanes(plans[self.laned]))

    def _edges(self, plans: Tensor) -> Tensor:
        """The road-edge cost (E, K) of the scenes with road edges, plans (E, K, T, 2)."""
        points, direction = strided_waypoints(plans, self.stride)        # (E, K, T', 2)
        corners = box_corners(points, direction, self.size)              # (E, K, T', 4, 2)
        sd = edge_signed_distance(corners.flatten(1, 3), self.lines, self.valid, self.before,
                                  self.after, eps=_SEG_EPS).view(corners.shape[:-1])
        with torch.no_grad():
            lo, hi, radius = self.extent
            grow = 0.5 * float(self.size.norm())                          # half the diagonal
            reach = corners.norm(dim=-1) + sd.abs()
            covered = (_inside(points, lo - grow, hi + grow, radius + grow)[..., None]
                       & (reach < radius[:, None, None, None]))          # NaN: False
        excess = torch.where(covered, (sd + self.margin).clamp(min=0), 0.0)
        return excess.square().sum(dim=(-1, -2)) * (DT * self.stride)
