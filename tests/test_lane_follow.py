"""The lane-follow route (``core.routing.lane_follow``): the path of a driver not told the goal, on the real towns."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from core.errors import OffMapError
from core.geometry import polyline_arclength, polyline_headings, wrap_angle
from core.maps import load_map
from core.routing import LaneGraph
from core.routing.lane_follow import LANE_FOLLOW_M, lane_follow_route

pytestmark = pytest.mark.maps

TOWNS = ("carla_Town01", "carla_Town03", "carla_Town10HD")


@pytest.fixture(scope="module", params=TOWNS)
def graph(request) -> LaneGraph:
    return LaneGraph(load_map(request.param))


def _heading_in(lane, s_m: float) -> float:
    """The centerline's own segment direction at arc s (an independent reading of the lane's geometry)."""
    arc = polyline_arclength(lane.centerline)
    k = int(np.clip(np.searchsorted(arc, s_m, side="right") - 1, 0, len(arc) - 2))
    return float(polyline_headings(lane.centerline)[k])


def test_routes_from_random_poses_are_connected_and_long_enough(graph):
    rng = np.random.default_rng(0)
    lanes = graph.road_map.lanes
    for node in rng.choice(graph.num_nodes, 60, replace=False).tolist():
        x, y, h = float(graph.xy[node, 0]), float(graph.xy[node, 1]), float(graph.heading[node])
        route = lane_follow_route(graph, x, y, h)
        route.validate()
        ids = route.lane_ids.tolist()
        assert len(set(ids)) == len(ids)                                        # never loops
        for a, b in itertools.pairwise(ids):
            assert b in lanes[a].successors                                      # the map's own topology
        assert np.hypot(*(route.polyline[0] - [x, y])) < graph.config.spacing_m  # starts at the pose
        steps = np.linalg.norm(np.diff(route.polyline, axis=0), axis=1)
        assert steps.max() < 2.5 * graph.config.spacing_m                          # no jumps between lanes
        if polyline_arclength(route.polyline)[-1] < LANE_FOLLOW_M - 2 * graph.config.spacing_m:
            assert not [s for s in lanes[ids[-1]].successors if s not in ids]    # stopped only at a dead end


def test_at_a_fork_with_a_straight_way_it_goes_straight(graph):
    """Every fork of the map with one successor straight on (< 10 deg) and one turning (> 60 deg): a pose
    on the lane before it follows the straight one."""
    lanes = graph.road_map.lanes
    forks = 0
    for lane in lanes.values():
        if len(lane.successors) < 2 or lane.length_m < 4.0:
            continue
        end = _heading_in(lane, lane.length_m - 1e-6)
        turn = {s: abs(float(wrap_angle(_heading_in(lanes[s], min(lanes[s].length_m, 30.0) - 1e-6) - end)))
                for s in lane.successors}
        straight = [s for s, t in turn.items() if t < np.deg2rad(10)]
        if len(straight) != 1 or not any(t > np.deg2rad(60) for t in turn.values()):
            continue
        node = graph.lane_nodes(lane.id)[-1]
        try:
            route = lane_follow_route(graph, *graph.xy[node].tolist(), float(graph.heading[node]))
        except OffMapError:
            continue
        if route.lane_ids[0] != lane.id:        # the pose matched an overlapping lane: not this fork
            continue
        assert route.lane_ids[1] == straight[0], (lane.id, turn)
        forks += 1
    assert forks >= 3, f"only {forks} forks with a straight way found on {graph.road_map.map_id}"


def test_off_the_map_is_refused(graph):
    _, _, x1, y1 = graph.road_map.extent
    with pytest.raises(OffMapError):
        lane_follow_route(graph, x1 + 500.0, y1 + 500.0, 0.0)
