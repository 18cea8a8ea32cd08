"""What a goal means: the lane that contains the goal point, and the place on it.

One definition, used by the CLI (``planner route``), ``POST /route`` and ``POST /plan`` (all through
``Router.routes``):

1. A goal point (x, y) means a lane that **contains** it (the lane's closed outline polygon, as
   ``core.maps.lane_index.LaneIndex`` tests it; checked against Lanelet2's own point-in-lanelet lookup on
   every town in ``tests/test_goals.py``).
2. Several lanes contain it (lanes overlap in junctions; a lane's end touches its successor's start):
   with a goal heading, the lane whose centreline heading at the point is nearest to it wins (a lane more
   than ``max_heading_diff_rad`` off is no candidate); without one, the lane whose **centreline is
   nearest** to the point. Remaining exact ties: the lowest lane id, so the answer is deterministic.
3. Only when **no** lane contains the point does the match radius apply: the lane whose outline is nearest
   to the point, if within ``max_distance_m`` (and, with a heading, agreeing with it); else ``OffMapError``.
4. The target is the lane's waypoint nearest to the point's arc position along the centreline (so a
   route ends at most half a waypoint step from the goal's projection).

A goal lane id means the start of that lane. Whether a goal lies *behind* the start on the start's own
lane (and so needs a route around, never a 0 m one) is the router's business: ``GoalMatch.s_m`` is what it
compares.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from core.errors import OffMapError
from core.geometry import interpolate_polyline, project_to_polyline, wrap_angle
from core.maps.lane_index import LaneIndex

MAX_GOAL_HEADING_DIFF_RAD = float(np.deg2rad(45.0))
HEADING_TIE_RAD = 1e-6


@dataclass(frozen=True)
class GoalMatch:
    """A resolved goal: lane ``lane_id``, arc position ``s_m`` (m from the lane's start) of the goal on its
    centreline, the target waypoint ``node`` of the lane graph, how it was matched (``contains``: inside
    the lane; ``nearest``: within the match radius of it; ``lane_id``: given as a lane) and the point's
    distance from the lane's outline (0 when inside) and from its centreline, in metres."""

    lane_id: int
    s_m: float
    node: int
    how: Literal["contains", "nearest", "lane_id"]
    distance_m: float = 0.0
    centerline_distance_m: float = 0.0

    def to_dict(self) -> dict:
        return {"lane_id": self.lane_id, "s_m": round(self.s_m, 3), "match": self.how,
                "distance_m": round(self.distance_m, 3)}


def _lane_heading_at(lane, s_m: float) -> float:
    _, h = interpolate_polyline(lane.centerline, np.array([s_m]))
    return float(h[0])


def lane_waypoint_at(graph, lane_id: int, s_m: float) -> int:
    """The lane's waypoint nearest to arc position ``s_m`` (waypoints at i L / n, i < n)."""
    nodes = graph.lane_nodes(lane_id)
    step = graph.road_map.lanes[lane_id].length_m / len(nodes)
    i = int(np.clip(round(s_m / step), 0, len(nodes) - 1)) if step > 0 else 0
    return int(nodes[i])


def match_goal_lane(graph, lane_id: int) -> GoalMatch:
    """A goal given as a lane: its start."""
    nodes = graph.lane_nodes(lane_id)           # OffMapError for a lane not in the map
    return GoalMatch(int(lane_id), 0.0, int(nodes[0]), "lane_id")


def match_goal_point(graph, index: LaneIndex, x: float, y: float, heading: float | None = None,
                     max_distance_m: float = 5.0,
                     max_heading_diff_rad: float = MAX_GOAL_HEADING_DIFF_RAD) -> GoalMatch:
    """Resolve a goal point (and optional heading, radians) by the rules of the module docstring."""
    values = (x, y) if heading is None else (x, y, heading)
    if not all(np.isfinite(v) for v in values):
        raise OffMapError(f"goal coordinates must be finite numbers, got {values}")
    lanes = index.road_map.lanes
    point = np.array([[x, y]], dtype=np.float64)
    inside = sorted(index.containing_lanes(point, 0.0)[0])
    if inside:
        how: Literal["contains", "nearest"] = "contains"
        candidates = inside
    else:
        how = "nearest"
        candidates = sorted(index.containing_lanes(point, max_distance_m)[0])
    rows = []
    for lid in candidates:
        lane = lanes[lid]
        s_arr, d_arr = project_to_polyline(point, lane.centerline)
        s_on = float(s_arr[0])
        outline_d = 0.0 if how == "contains" else float(index.outline_distance(lid, point)[0])
        dh = 0.0 if heading is None else abs(float(wrap_angle(_lane_heading_at(lane, s_on) - heading)))
        rows.append((lid, s_on, abs(float(d_arr[0])), outline_d, dh))
    if heading is not None:
        agreeing = [r for r in rows if r[4] <= max_heading_diff_rad]
        if rows and not agreeing:
            where = (f"the lane(s) {', '.join(str(r[0]) for r in rows)} containing it" if how == "contains"
                     else f"the lane(s) within {max_distance_m} m")
            raise OffMapError(f"goal ({x:.1f}, {y:.1f}) with heading {heading:.2f} rad: {where} run(s) in "
                              f"another direction (more than {max_heading_diff_rad:.2f} rad off)")
        rows = agreeing
    if not rows:
        nearest = float(np.min(np.linalg.norm(index.xy - point, axis=1)))
        raise OffMapError(f"goal ({x:.1f}, {y:.1f}) lies in no lane of {index.road_map.map_id} and no lane is "
                          f"within the bound of {max_distance_m} m (the nearest lane centreline sample is "
                          f"{nearest:.1f} m away)")
    def key(r: tuple[int, float, float, float, float]) -> tuple:
        if how == "nearest":                     # the nearest outline, then the nearest centreline, the id
            return (r[3], r[2], r[0])
        # heading first (when given; ties within HEADING_TIE_RAD), then the nearest centreline, then the id
        return (round(r[4] / HEADING_TIE_RAD), r[2], r[0]) if heading is not None else (r[2], r[0])

    lid, s_goal, cl_d, outline_d, _ = min(rows, key=key)
    return GoalMatch(lid, s_goal, lane_waypoint_at(graph, lid, s_goal), how, outline_d, cl_d)
