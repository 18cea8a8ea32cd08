"""``Router.route_along``: the route a client gives as lanes (its own mission plan) is followed within that
lane sequence's road-route, against networkx's Dijkstra on the graph restricted to those road sections."""

from __future__ import annotations

import networkx as nx
import numpy as np
import pytest

from core.errors import NoRouteError, PlannerError
from core.routing import AlternativeBounds

from .conftest import router_for
from .test_router import reference_graph


def _restricted_cost(router, ref: nx.DiGraph, road: frozenset[int], s: int, t: int) -> float:
    keep = [n for n in range(router.graph.num_nodes) if int(router.graph.lane[n]) in road]
    return float(nx.dijkstra_path_length(ref.subgraph(keep), s, t))


@pytest.mark.parametrize("map_id", ["carla_Town03", "carla_Town10HD"])
def test_routes_along_an_alternative_stay_on_its_roads_at_networkx_cost(map_id):
    router = router_for(map_id)
    g = router.graph
    ref = reference_graph(router)
    rng = np.random.default_rng(5)
    checked = detours = 0
    while checked < 12:
        s, t = rng.integers(0, g.num_nodes, size=2).tolist()
        if np.linalg.norm(g.xy[s] - g.xy[t]) < 150:
            continue
        pose = (*g.xy[s], g.heading[s])
        try:
            routes = router.routes(pose, goal_node=t, alternatives=2, bounds=AlternativeBounds())
        except NoRouteError:
            continue
        checked += 1
        for given in routes:
            # the route's end: the last lane's end (a client's lanes end where its last lane ends)
            goal = int(g.lane_nodes(given.lane_ids[-1])[-1])
            along = router.route_along(pose, given.lane_ids)
            _, road = g.road_route(given.lane_ids)
            assert set(along.lane_ids) <= road and along.road_lanes == road
            assert along.sections == given.sections          # the same roads, in the same order
            start = int(along.nodes[0])          # s, or a waypoint of the route's lanes at the same place
            assert np.linalg.norm(g.xy[start] - g.xy[s]) < 1e-6 and int(along.nodes[-1]) == goal
            assert along.cost == pytest.approx(_restricted_cost(router, ref, road, start, goal), rel=1e-9)
        if len(routes) > 1:
            detours += 1
            # the free search takes the best route; along the alternative's lanes it must not
            assert router.route_along(pose, routes[1].lane_ids).sections != routes[0].sections
    assert detours >= 3, detours


def test_a_start_at_the_end_of_the_first_lane_stays_on_route():
    """Standing at the end of the given route's first lane (at a stop line), nearer the next lane's first
    waypoint than its own last one: the route starts on the next lane, and the AV's lane must still be on
    the route it is verified against (a Town07 stop sign: every candidate failed the route check)."""
    router = router_for("carla_Town03")
    g = router.graph
    rng = np.random.default_rng(3)
    hits = 0
    for _ in range(400):
        s, t = rng.integers(0, g.num_nodes, size=2).tolist()
        try:
            given = router.routes((*g.xy[s], g.heading[s]), goal_node=t, alternatives=1)[0]
        except NoRouteError:
            continue
        if len(given.lane_ids) < 3:
            continue
        # between the first lane's last waypoint and the next lane's first, nearer the next one
        last, first = int(g.lane_nodes(given.lane_ids[0])[-1]), int(g.lane_nodes(given.lane_ids[1])[0])
        if not 0.5 <= np.linalg.norm(g.xy[first] - g.xy[last]) <= 4.0:      # waypoints are ~2 m apart
            continue
        xy = g.xy[last] + 0.6 * (g.xy[first] - g.xy[last])
        try:                              # e.g. the first lane is left by a lane change before its end
            along = router.route_along((*xy, g.heading[last]), given.lane_ids)
        except NoRouteError:
            continue
        if along.lane_ids[0] != given.lane_ids[0]:       # matched into the next lane: the case at stake
            hits += 1
            assert given.lane_ids[0] in along.road_lanes
    assert hits >= 3, hits


def test_bad_lane_sequences_are_refused_with_reasons():
    router = router_for("carla_Town03")
    g = router.graph
    s = g.num_nodes // 3
    pose = (*g.xy[s], g.heading[s])
    with pytest.raises(PlannerError, match="not lanes of carla_Town03"):
        router.route_along(pose, [10**9])
    with pytest.raises(PlannerError, match="at least one lane"):
        router.route_along(pose, [])
    own = int(g.lane[s])
    far = next(lid for lid in g.sections if g.sections[lid] != g.sections[own]
               and np.linalg.norm(g.xy[g.lane_nodes(lid)[0]] - g.xy[s]) > 300)
    with pytest.raises(NoRouteError, match="not on the given route's road sections"):
        router.route_along(pose, [far])
