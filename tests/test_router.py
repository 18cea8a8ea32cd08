import itertools

import networkx as nx
import numpy as np
import pytest

from core.errors import NoRouteError, OffMapError, PlannerError
from core.routing import AlternativeBounds, Router, shared_fraction
from core.routing.search import alt_lower_bound, bidirectional_alt

from .conftest import ALL_MAPS, graph_for, router_for

METHODS = ("dijkstra", "astar", "alt", "bidirectional_alt")


def reference_graph(router: Router) -> nx.DiGraph:
    g = nx.DiGraph()
    g.add_nodes_from(range(router.graph.num_nodes))
    for a, b, w in zip(router._edge_src.tolist(), router._edge_dst.tolist(), router._edge_w.tolist(), strict=True):
        if not g.has_edge(a, b) or g[a][b]["weight"] > w:
            g.add_edge(a, b, weight=w)
    return g


def path_cost(router: Router, path) -> float:
    """Independent of the router's own edge lookup: cheapest parallel edge per step, from networkx."""
    return float(sum(REF_CACHE[id(router)][a][b]["weight"] for a, b in itertools.pairwise(path)))


REF_CACHE: dict[int, nx.DiGraph] = {}


@pytest.mark.slow
@pytest.mark.parametrize("map_id", ALL_MAPS)
def test_route_cost_equals_networkx_dijkstra(map_id):
    router = router_for(map_id)
    ref = REF_CACHE[id(router)] = reference_graph(router)
    rng = np.random.default_rng(42)
    pairs = rng.integers(0, router.graph.num_nodes, size=(200, 2))
    unreachable = 0
    for s, t in pairs.tolist():
        try:
            expected = nx.bidirectional_dijkstra(ref, s, t)[0]
        except nx.NetworkXNoPath:
            expected = np.inf
        for method in METHODS:
            cost, path, _ = router.shortest_path(s, t, method)
            if not np.isfinite(expected):
                assert cost == np.inf and len(path) == 0, (map_id, s, t, method)
                continue
            assert cost == pytest.approx(expected, rel=1e-9, abs=1e-9), (map_id, s, t, method)
            assert path[0] == s and path[-1] == t
            assert path_cost(router, path) == pytest.approx(cost, rel=1e-9, abs=1e-9)
        unreachable += not np.isfinite(expected)
    assert unreachable <= 0.2 * len(pairs)


@pytest.mark.parametrize("map_id", ["synthetic_grid", "carla_Town03"])
def test_alt_bound_is_admissible_and_consistent(map_id):
    router = router_for(map_id)
    ref = reference_graph(router)
    n = router.graph.num_nodes
    rng = np.random.default_rng(7)
    src, dst, w = router._edge_src, router._edge_dst, router._edge_w
    for t in rng.integers(0, n, size=5).tolist():
        exact = nx.single_source_dijkstra_path_length(ref.reverse(copy=False), t)   # d(v, t)
        bound = np.array([alt_lower_bound(router.d_from, router.d_to, v, t) for v in range(n)])
        assert bound[t] == 0.0
        for v in rng.integers(0, n, size=300).tolist():
            assert bound[v] <= exact.get(v, np.inf) + 1e-9          # admissible (inf only if unreachable)
        finite = np.isfinite(bound[src]) & np.isfinite(bound[dst])
        assert np.all(bound[src][finite] <= w[finite] + bound[dst][finite] + 1e-9)  # consistent
        # the bound is informative: on average at least half the true distance
        vs = [v for v in rng.integers(0, n, size=300).tolist() if v in exact and exact[v] > 0]
        assert np.mean([bound[v] / exact[v] for v in vs]) > 0.5


def test_bidirectional_alt_settles_few_nodes():
    router = router_for("carla_Town03")
    rng = np.random.default_rng(3)
    ratios = []
    for s, t in rng.integers(0, router.graph.num_nodes, size=(100, 2)).tolist():
        _, _, n_dij = router.shortest_path(s, t, "dijkstra")
        _, _, n_alt = router.shortest_path(s, t, "bidirectional_alt")
        ratios.append(n_alt / max(n_dij, 1))
    assert np.median(ratios) < 0.35


def test_compiled_and_pure_python_kernels_agree():
    router = router_for("synthetic_grid")
    rng = np.random.default_rng(0)
    for s, t in rng.integers(0, router.graph.num_nodes, size=(10, 2)).tolist():
        compiled = bidirectional_alt(*router.fwd, *router.rev, s, t, router.d_from, router.d_to)
        pure = bidirectional_alt.py_func(*router.fwd, *router.rev, s, t, router.d_from, router.d_to)
        assert compiled[0] == pytest.approx(pure[0]) and np.array_equal(compiled[1], pure[1])


@pytest.mark.parametrize("map_id", ["synthetic_grid", "carla_Town03", "carla_Town10HD"])
def test_alternatives_respect_bounds(map_id):
    router = router_for(map_id)
    g = router.graph
    bounds = AlternativeBounds()
    rng = np.random.default_rng(11)
    with_alternatives = 0
    tried = 0
    # 40 pairs: one target waypoint each (it used to be every lane near a point, which found more)
    while tried < 40:
        s, t = rng.integers(0, g.num_nodes, size=2).tolist()
        if np.linalg.norm(g.xy[s] - g.xy[t]) < 150:
            continue
        tried += 1
        try:
            routes = router.routes((*g.xy[s], g.heading[s]), goal_node=t, alternatives=3, bounds=bounds)
        except NoRouteError:
            continue
        best = routes[0]
        assert len(routes) <= 3
        for i, r in enumerate(routes[1:], start=1):
            assert r.cost <= bounds.max_stretch * best.cost + 1e-9
            assert r.cost >= best.cost - 1e-9
            for prev in routes[:i]:
                assert shared_fraction(g, r, prev) <= bounds.max_shared + 1e-9
            assert r.sections != best.sections
        with_alternatives += len(routes) > 1
    assert with_alternatives >= 5, with_alternatives


def test_route_fields_and_road_route(synthetic_map):
    router = router_for("synthetic_grid")
    g = router.graph
    start_lane = next(l for l in synthetic_map.lanes.values() if not l.is_intersection)
    p, h = start_lane.centerline[1], start_lane.headings[1]
    route = router.route((p[0], p[1], h), goal=(240.0, 240.0 - 1.75 - 3.5 - 3.0))
    assert route.lane_ids[0] == start_lane.id
    assert route.length_m > 200 and route.eta_s > route.length_m / start_lane.speed_limit_mps - 1e-6
    assert set(route.lane_ids) <= route.road_lanes
    # road-route includes the parallel same-direction lane of the start road
    parallel = [b for (a, b) in g.neighbours if a == start_lane.id]
    assert parallel and set(parallel) <= route.road_lanes
    # on-route: route polyline points are on it; points on an opposite lane are not
    assert router.on_route(route, route.polyline).all()
    opposite = [l for l in synthetic_map.lanes.values() if l.id not in route.road_lanes and not l.is_intersection]
    assert not router.on_route(route, np.array([l.centerline[len(l.centerline) // 2] for l in opposite])).any()
    box = np.array([[*route.polyline[5], 4.5, 1.8, g.heading[route.nodes[5]]]])
    assert router.box_on_route(route, box).all()
    assert not router.box_on_route(route, box + np.array([0, 0, 0, 9.0, 0])).all()   # too wide
    d = route.to_dict()
    assert d["length_m"] > 0 and len(d["polyline"]) == len(route.nodes)


def test_bad_input_raises_typed_errors():
    router = router_for("synthetic_grid")
    g = router.graph
    with pytest.raises(OffMapError):
        router.route((9999.0, 9999.0, 0.0), goal=(0.0, 0.0))
    with pytest.raises(OffMapError):
        router.route((*g.xy[0], g.heading[0]), goal=(9999.0, 0.0))
    with pytest.raises(PlannerError):
        router.route((*g.xy[0], g.heading[0]))
    with pytest.raises(PlannerError):
        router.shortest_path(0, 1, method="bogus")


@pytest.mark.maps
def test_unreachable_goal_gives_a_reason():
    # Town06 has lanes that leave the map: find a pair with no path and check the error explains it.
    router = router_for("carla_Town06")
    g = router.graph
    sinks = [lid for lid, l in g.road_map.lanes.items() if not l.successors]
    assert sinks
    sink_node = int(g.lane_nodes(sinks[0])[-1])
    other = next(v for v in range(g.num_nodes) if g.lane[v] != sinks[0] and
                 not np.isfinite(router.shortest_path(sink_node, v)[0]))
    with pytest.raises(NoRouteError, match=r"cannot be reached|no path"):
        router.route((*g.xy[sink_node], g.heading[sink_node]), goal_lane=int(g.lane[other]))


def test_lane_changes_can_be_disabled():
    with_lc = router_for("synthetic_grid")
    without = router_for("synthetic_grid", lane_changes=False)
    assert len(without._edge_src) < len(with_lc._edge_src)
    g = with_lc.graph
    rng = np.random.default_rng(5)
    for s, t in rng.integers(0, g.num_nodes, size=(30, 2)).tolist():
        a = with_lc.shortest_path(s, t)[0]
        b = without.shortest_path(s, t)[0]
        assert a <= b + 1e-9          # more edges can only help
    assert graph_for("synthetic_grid") is with_lc.graph
