"""Point-in-lane queries over dense centerline samples (a KD-tree): which lanes contain a point.

A point is inside a lane when some sample of that lane's centerline has it within half a sample step
longitudinally (not past the lane's ends) and within the local half width (+ ``tolerance_m``)
laterally. Agreement with the exact lane polygons is tested against shapely (tests/test_lane_index.py).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from core.geometry import interpolate_polyline, project_to_polyline
from core.maps.types import RoadMap


class LaneIndex:
    def __init__(self, road_map: RoadMap, step_m: float = 0.5):
        xs, hs, lanes, ss, half_l, half_r, lon_lo, lon_hi = [], [], [], [], [], [], [], []
        for lane in road_map.lanes.values():
            n = max(2, int(np.ceil(lane.length_m / step_m)) + 1)
            s = np.linspace(0.0, lane.length_m, n)
            xy, h = interpolate_polyline(lane.centerline, s)
            # Local half widths from the bounds, interpolated at each sample's arc length.
            sl, dl = project_to_polyline(lane.left_bound, lane.centerline)
            sr, dr = project_to_polyline(lane.right_bound, lane.centerline)
            ol, orr = np.argsort(sl), np.argsort(sr)
            xs.append(xy)
            hs.append(h)
            ss.append(s)
            lanes.append(np.full(n, lane.id))
            half_l.append(np.interp(s, sl[ol], np.abs(dl[ol])))
            half_r.append(np.interp(s, sr[orr], np.abs(dr[orr])))
            # Each sample covers half a step either way, but never beyond the lane's ends.
            step = s[1] - s[0]
            lo, hi = np.full(n, -step / 2), np.full(n, step / 2)
            lo[0], hi[-1] = 0.0, 0.0
            lon_lo.append(lo)
            lon_hi.append(hi)
        self.road_map = road_map
        self.step_m = step_m
        self.xy = np.concatenate(xs)
        self.heading = np.concatenate(hs)
        self.s = np.concatenate(ss)
        self.lane = np.concatenate(lanes)
        self.half_left = np.concatenate(half_l)
        self.half_right = np.concatenate(half_r)
        self.lon_lo = np.concatenate(lon_lo)
        self.lon_hi = np.concatenate(lon_hi)
        self.max_half_width = float(max(self.half_left.max(), self.half_right.max()))
        self.tree = cKDTree(self.xy)

    def containing_lanes(self, points: np.ndarray, tolerance_m: float = 0.0) -> list[set[int]]:
        """For each point ``(N, 2)``, the set of lane ids whose area contains it."""
        points = np.atleast_2d(np.asarray(points, dtype=np.float64))
        radius = np.hypot(self.max_half_width + tolerance_m, self.step_m)
        out: list[set[int]] = []
        for p, cand in zip(points, self.tree.query_ball_point(points, radius), strict=True):
            found: set[int] = set()
            if cand:
                c = np.asarray(cand)
                d = p - self.xy[c]
                cos, sin = np.cos(self.heading[c]), np.sin(self.heading[c])
                lon = d[:, 0] * cos + d[:, 1] * sin
                lat = -d[:, 0] * sin + d[:, 1] * cos
                half = np.where(lat >= 0, self.half_left[c], self.half_right[c]) + tolerance_m
                ok = (lon >= self.lon_lo[c] - 1e-9) & (lon <= self.lon_hi[c] + 1e-9) & (np.abs(lat) <= half)
                found = set(self.lane[c[ok]].tolist())
            out.append(found)
        return out

    def in_lanes(self, points: np.ndarray, lane_ids: set[int] | frozenset[int], tolerance_m: float = 0.0) -> np.ndarray:
        """Boolean ``(N,)``: the point lies inside at least one lane of ``lane_ids``."""
        return np.array([bool(s & lane_ids) for s in self.containing_lanes(points, tolerance_m)], dtype=bool)

    def on_road(self, points: np.ndarray, tolerance_m: float = 0.0) -> np.ndarray:
        """Boolean ``(N,)``: the point lies inside some lane (the drivable area is the union of lanes)."""
        return np.array([bool(s) for s in self.containing_lanes(points, tolerance_m)], dtype=bool)
