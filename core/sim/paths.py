"""Agent reference paths: a route's waypoints turned into a smooth, densely resampled polyline, plus the
route's stop lines and curvature speed limits expressed in path arc length."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from core.geometry import polyline_arclength, resample_polyline, wrap_angle
from core.maps.types import RoadMap
from core.routing.lane_graph import LaneGraph

PATH_STEP_M = 1.0
SMOOTH_WINDOW_M = 6.0     # moving average over lane-change diagonals and lane joins


@dataclass(frozen=True)
class AgentPath:
    """xy: (M, 2) at PATH_STEP_M spacing; s: (M,) arc length; heading: (M,); curvature: (M,) 1/m;
    lane: (M,) lane id per point; stops: (K,) arc length of stop lines on the path, stop_light: (K,) the
    light id controlling each (-1: stop or yield sign)."""

    xy: np.ndarray
    s: np.ndarray
    heading: np.ndarray
    curvature: np.ndarray
    lane: np.ndarray
    stops: np.ndarray
    stop_light: np.ndarray
    heading_unwrapped: np.ndarray   # (M,) for interpolation across +-pi

    @property
    def length_m(self) -> float:
        return float(self.s[-1])

    def at(self, s: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
        """Positions (N, 2) and headings (N,) at arc lengths ``s`` (clipped)."""
        s = np.clip(np.atleast_1d(np.asarray(s, dtype=np.float64)), 0.0, self.s[-1])
        x = np.interp(s, self.s, self.xy[:, 0])
        y = np.interp(s, self.s, self.xy[:, 1])
        h = np.interp(s, self.s, self.heading_unwrapped)
        return np.stack([x, y], axis=-1), wrap_angle(h)


def path_from_nodes(graph: LaneGraph, nodes: np.ndarray, end_xy: np.ndarray | None = None) -> AgentPath:
    """Smooth path through waypoint ``nodes`` (a Route's node sequence)."""
    road_map: RoadMap = graph.road_map
    pts = graph.xy[nodes]
    lanes = graph.lane[nodes]
    if end_xy is not None:
        pts = np.vstack([pts, end_xy])
        lanes = np.append(lanes, lanes[-1])
    keep = np.ones(len(pts), dtype=bool)
    keep[1:] = np.linalg.norm(np.diff(pts, axis=0), axis=1) > 1e-6
    pts, lanes = pts[keep], lanes[keep]
    arc = polyline_arclength(pts)
    n = max(2, int(np.ceil(arc[-1] / PATH_STEP_M)) + 1)
    dense = resample_polyline(pts, n)
    s_dense = np.linspace(0.0, arc[-1], n)
    lane_dense = lanes[np.clip(np.searchsorted(arc, s_dense, side="right") - 1, 0, len(lanes) - 1)]
    # Moving average rounds off the lane-change diagonals' kinks. Point-reflected padding keeps both ends
    # where they are and leaves straight stretches exactly straight.
    k = max(1, int(SMOOTH_WINDOW_M / PATH_STEP_M) // 2)
    if n > 2 * k + 1:
        head = 2 * dense[0] - dense[k:0:-1]
        tail = 2 * dense[-1] - dense[-2:-k - 2:-1]
        padded = np.vstack([head, dense, tail])
        kernel = np.ones(2 * k + 1) / (2 * k + 1)
        # In an 8 m radius turn this cuts the corner by under 0.2 m; on a lane change it removes the kink.
        dense = np.stack([np.convolve(padded[:, d], kernel, mode="valid") for d in range(2)], axis=1)
    s = polyline_arclength(dense)
    d = np.gradient(dense, axis=0)
    heading = np.arctan2(d[:, 1], d[:, 0])
    uh = np.unwrap(heading)
    curvature = np.abs(np.gradient(uh)) / np.maximum(np.gradient(s), 1e-6)

    # Stop lines: a stop line on lane L at lane arc ls sits at path arc (arc where the path enters L) + ls.
    stops, stop_light = [], []
    entered: dict[int, float] = {}
    for i, lid in enumerate(lane_dense.tolist()):
        if lid not in entered:
            entered[lid] = float(s[i])
    by_lane: dict[int, list[tuple[float, int]]] = {}
    for sl in road_map.stop_lines:
        for lid, ls in zip(sl.lane_ids, sl.lane_s_m, strict=True):
            by_lane.setdefault(lid, []).append((ls, sl.id if sl.kind == "traffic_light" else -1))
    first_lane = int(lane_dense[0])
    start_offset = float(graph.s[nodes[0]])
    for lid, s0 in entered.items():
        for ls, light in by_lane.get(lid, []):
            at = s0 + ls - (start_offset if lid == first_lane else 0.0)
            if 0.5 < at < s[-1]:
                stops.append(at)
                stop_light.append(light)
    order = np.argsort(stops)
    return AgentPath(
        xy=dense, s=s, heading=heading, curvature=curvature, lane=lane_dense, heading_unwrapped=uh,
        stops=np.asarray(stops, dtype=np.float64)[order], stop_light=np.asarray(stop_light, dtype=np.int64)[order],
    )
