"""Point-in-lane queries: which points lie in which lanes, exactly, within a tolerance.

A KD-tree over dense centerline samples finds the candidate lanes near each point; each candidate is then
tested exactly against the lane's outline polygon (``Lane.polygon``) by the even-odd rule and, when the
point is outside, by its distance to the outline. "Within tolerance t of a set of lanes" therefore means
at Euclidean distance <= t from the union of their polygons. (An earlier sample-strip approximation left
wedge-shaped holes on the outside of curves; tests/test_lane_index.py checks this against shapely.)
The drivable area is the union of all lanes.
"""

from __future__ import annotations

import itertools

import numpy as np
from scipy.spatial import cKDTree

from core.geometry import interpolate_polyline, points_in_polygon, project_to_polyline
from core.maps.types import RoadMap

ON_OUTLINE_M = 1e-6


class LaneIndex:
    def __init__(self, road_map: RoadMap, step_m: float = 0.5):
        xs, lanes, half = [], [], []
        for lane in road_map.lanes.values():
            n = max(2, int(np.ceil(lane.length_m / step_m)) + 1)
            xy, _ = interpolate_polyline(lane.centerline, np.linspace(0.0, lane.length_m, n))
            xs.append(xy)
            lanes.append(np.full(n, lane.id))
            _, dl = project_to_polyline(lane.left_bound, lane.centerline)
            _, dr = project_to_polyline(lane.right_bound, lane.centerline)
            half.append(max(np.abs(dl).max(), np.abs(dr).max()))
        self.road_map = road_map
        self.step_m = step_m
        self.xy = np.concatenate(xs)
        self.lane = np.concatenate(lanes)
        self.max_half_width = float(max(half))
        self.tree = cKDTree(self.xy)
        self._polygons = {lid: lane.polygon for lid, lane in road_map.lanes.items()}

    def _candidates(self, pts: np.ndarray, tolerance_m: float) -> tuple[np.ndarray, np.ndarray]:
        """Unique (lane id, point row) pairs, sorted by lane: every lane that could contain the point."""
        n = len(pts)
        radius = np.hypot(self.max_half_width + tolerance_m, self.step_m) + 0.5
        rows = np.flatnonzero(np.all(np.isfinite(pts), axis=1))
        cand = self.tree.query_ball_point(pts[rows], radius) if len(rows) else []
        counts = np.fromiter((len(c) for c in cand), dtype=np.int64, count=len(cand))
        if counts.sum() == 0:
            return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
        point_of = np.repeat(rows, counts)
        flat = np.fromiter(itertools.chain.from_iterable(cand), dtype=np.int64, count=int(counts.sum()))
        key = np.unique(self.lane[flat].astype(np.int64) * n + point_of)
        return key // n, key % n

    def _inside(self, points: np.ndarray, lane_id: int, tolerance_m: float) -> np.ndarray:
        """Closed-polygon test: points on the outline (where consecutive lanes meet) count as inside."""
        poly = self._polygons[lane_id]
        ok = points_in_polygon(points, poly)
        if not ok.all():
            out = ~ok
            ok[out] = _distance_to_outline(points[out], poly) <= max(tolerance_m, ON_OUTLINE_M)
        return ok

    def lane_flags(self, points: np.ndarray, tolerance_m: float = 0.0,
                   lane_ids: frozenset[int] | set[int] | None = None) -> tuple[np.ndarray, np.ndarray]:
        """For points ``(..., 2)``: (within ``tolerance_m`` of some lane, within ``tolerance_m`` of some lane
        of ``lane_ids``), each ``(...)`` bool; the second is all False when ``lane_ids`` is None.
        Vectorized per candidate lane, not per point; non-finite points are in no lane."""
        points = np.asarray(points, dtype=np.float64)
        if points.shape[-1:] != (2,):
            raise ValueError(f"points must be (..., 2), got {points.shape}")
        lead = points.shape[:-1]
        pts = points.reshape(-1, 2)
        on_road = np.zeros(len(pts), dtype=bool)
        in_set = np.zeros(len(pts), dtype=bool)
        pair_lane, pair_point = self._candidates(pts, tolerance_m)
        if len(pair_lane):
            wanted = frozenset() if lane_ids is None else lane_ids
            starts = np.flatnonzero(np.r_[True, pair_lane[1:] != pair_lane[:-1]])
            groups = [(int(pair_lane[i]), pair_point[i:j])
                      for i, j in zip(starts, np.r_[starts[1:], len(pair_lane)], strict=True)]
            # Wanted lanes first: a point inside one of them is on the road too and needs no other test.
            groups.sort(key=lambda g: g[0] not in wanted)
            for lane_id, p in groups:
                is_wanted = lane_id in wanted
                todo = p[~in_set[p]] if is_wanted else p[~on_road[p]]
                if len(todo) == 0:
                    continue
                ok = todo[self._inside(pts[todo], lane_id, tolerance_m)]
                on_road[ok] = True
                if is_wanted:
                    in_set[ok] = True
        return on_road.reshape(lead), in_set.reshape(lead)

    def containing_lanes(self, points: np.ndarray, tolerance_m: float = 0.0) -> list[set[int]]:
        """For each point ``(N, 2)``, the set of lane ids within ``tolerance_m`` of it."""
        pts = np.atleast_2d(np.asarray(points, dtype=np.float64))
        out: list[set[int]] = [set() for _ in range(len(pts))]
        pair_lane, pair_point = self._candidates(pts, tolerance_m)
        for lane_id in np.unique(pair_lane).tolist():
            p = pair_point[pair_lane == lane_id]
            for row in p[self._inside(pts[p], lane_id, tolerance_m)].tolist():
                out[row].add(lane_id)
        return out

    def outline_distance(self, lane_id: int, points: np.ndarray) -> np.ndarray:
        """``(N,)`` metres from points ``(N, 2)`` to the lane's outline (0 inside it)."""
        pts = np.atleast_2d(np.asarray(points, dtype=np.float64))
        poly = self._polygons[lane_id]
        d = _distance_to_outline(pts, poly)
        return np.where(points_in_polygon(pts, poly), 0.0, d)

    def in_lanes(self, points: np.ndarray, lane_ids: set[int] | frozenset[int], tolerance_m: float = 0.0) -> np.ndarray:
        """Boolean ``(...)``: the point lies within ``tolerance_m`` of some lane of ``lane_ids``."""
        return self.lane_flags(points, tolerance_m, frozenset(lane_ids))[1]

    def on_road(self, points: np.ndarray, tolerance_m: float = 0.0) -> np.ndarray:
        """Boolean ``(...)``: the point lies within ``tolerance_m`` of the drivable area."""
        return self.lane_flags(points, tolerance_m)[0]


def _distance_to_outline(points: np.ndarray, polygon: np.ndarray) -> np.ndarray:
    """(N,) Euclidean distance from points (N, 2) to the closed outline (V, 2)."""
    a = polygon
    ab = np.roll(polygon, -1, axis=0) - a                                 # (V, 2)
    ab2 = np.maximum(np.einsum("vk,vk->v", ab, ab), 1e-18)
    ap = points[:, None, :] - a[None]                                     # (N, V, 2)
    t = np.clip(np.einsum("nvk,vk->nv", ap, ab) / ab2, 0.0, 1.0)
    return np.sqrt(np.min(np.sum((ap - t[..., None] * ab[None]) ** 2, axis=-1), axis=1))
