"""The route of a driver without a destination: its own lane ahead and, where the lane forks, the successor that
turns least. What the map alone gives a policy that is not told where to go.

Why: the paper's variants without "+ Route" see no route. Ours drive on a prior that follows a path (the
lane-keeping, longitudinal and yield priors all measure along it), so a policy with no route still needs one;
this is the path that carries no information about the goal (from the pose, not the logged route's first
lane: where lanes overlap in a junction that lane would already say which way the AV is going). Judged against
the logged route, it measures what the route conditioning buys (the paper's route-failure factor).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from core.geometry import interpolate_polyline, wrap_angle
from core.routing.lane_graph import LaneGraph, lane_graph_for_map
from core.scene import CURRENT_STEP, RouteRef, Segment

LANE_FOLLOW_M = 250.0          # more than the route group reaches (160 m) and a 9 s horizon at the limit
TURN_PREVIEW_M = 30.0          # a successor's turn: its heading this far in (a junction connector's end)


def _net_turn(graph: LaneGraph, frm: int, to: int) -> float:
    lanes = graph.road_map.lanes
    lane = lanes[to]
    _, h = interpolate_polyline(lane.centerline, np.array([min(lane.length_m, TURN_PREVIEW_M)]))
    return abs(float(wrap_angle(h[0] - lanes[frm].end_heading)))


def lane_follow_route(graph: LaneGraph, x: float, y: float, heading: float,
                      length_m: float = LANE_FOLLOW_M) -> RouteRef:
    """From the waypoint matched to the pose (``LaneGraph.match_pose``, OffMapError off the map) along its lane;
    at a fork the successor whose heading ``TURN_PREVIEW_M`` in is nearest this lane's end (straight on; ties by
    lane id); until ``length_m`` from the pose, a dead end, or a lane already taken (a loop)."""
    node = graph.match_pose(x, y, heading)
    lane = int(graph.lane[node])
    nodes = list(range(node, graph.lane_first[lane] + graph.lane_count[lane]))
    lanes = [lane]
    length = float(graph.road_map.lanes[lane].length_m - graph.s[node])
    while length < length_m:
        succ = [s for s in graph.road_map.lanes[lane].successors if s in graph.lane_first and s not in lanes]
        if not succ:
            break
        lane = min(succ, key=lambda s: (_net_turn(graph, lanes[-1], s), s))
        lanes.append(lane)
        nodes.extend(graph.lane_nodes(lane).tolist())
        length += graph.road_map.lanes[lane].length_m
    if len(nodes) < 2:                  # a pose on the last waypoint of a dead end: its lane's last two
        nodes = [max(nodes[0] - 1, graph.lane_first[lanes[0]]), nodes[0]]
    return RouteRef(np.asarray(lanes, dtype=np.int64), graph.xy[np.asarray(nodes)].astype(np.float32))


def without_goal(segment: Segment) -> Segment:
    """The segment as a policy not told the goal sees it: its route is the lane-follow route from the AV's pose
    at the current step (training and evaluation both condition through this; the goal stays the judge)."""
    t, e = segment.agents, segment.ego_index
    route = lane_follow_route(lane_graph_for_map(segment.map_id), float(t.x[e, CURRENT_STEP]),
                              float(t.y[e, CURRENT_STEP]), float(t.heading[e, CURRENT_STEP]))
    return dataclasses.replace(segment, logged_route=route)
