"""Goal semantics (core.routing.goals, through Router.routes): the lane containing the goal point.

Fast tests on the synthetic grid for every rule; on every CARLA town, the match against Lanelet2's own
point-in-lanelet lookup (``lanelet2.geometry.findWithin2d(laneletLayer, p, 0)`` on the raw .osm, our y
flipped back) and its own centreline distance for the tie rule; and the two cases the issue reported.
"""

from __future__ import annotations

import numpy as np
import pytest

from core.errors import OffMapError
from core.geometry import interpolate_polyline, wrap_angle
from core.maps.fetch import TOWNS, default_cache_dir
from core.routing.goals import match_goal_point
from tests.conftest import router_for


def _pose_on(lane, s_m: float) -> tuple[float, float, float]:
    xy, h = interpolate_polyline(lane.centerline, np.array([s_m]))
    return float(xy[0, 0]), float(xy[0, 1]), float(h[0])


def _left_of(lane, s_m: float, offset_m: float) -> tuple[float, float]:
    x, y, h = _pose_on(lane, s_m)
    return x - offset_m * np.sin(h), y + offset_m * np.cos(h)


def _straight_pair(road_map, graph):
    """A long non-junction lane with a same-direction neighbour on its left (3.5 m away on the grid)."""
    for (a, b), e in sorted(graph.neighbours.items()):
        la, lb = road_map.lanes[a], road_map.lanes[b]
        if e["side"] > 0 and la.length_m > 60:
            return la, lb
    raise AssertionError("no neighbour pair")


# ---------------------------------------------------------------------------------------------- synthetic
def test_a_point_inside_a_lane_means_that_lane_even_nearer_another_waypoint(synthetic_map):
    router = router_for("synthetic_grid")
    a, b = _straight_pair(synthetic_map, router.graph)
    # 1.6 m left of A's centreline: inside A (half width 1.75), 1.9 m from B's centreline
    x, y = _left_of(a, a.length_m / 2, 1.6)
    m = router.match_goal((x, y))
    assert (m.lane_id, m.how, m.distance_m) == (a.id, "contains", 0.0)
    assert m.centerline_distance_m == pytest.approx(1.6, abs=1e-6)
    assert m.s_m == pytest.approx(a.length_m / 2, abs=1e-6)
    # and 1.9 m: inside B now
    x, y = _left_of(a, a.length_m / 2, 1.9)
    assert router.match_goal((x, y)).lane_id == b.id
    # the target waypoint is A's nearest to the goal's arc position
    g = router.graph
    x, y = _left_of(a, a.length_m / 2, 1.6)
    assert abs(g.s[m.node] - a.length_m / 2) <= 0.5 * a.length_m / g.lane_count[a.id] + 1e-9


def test_the_radius_applies_only_outside_every_lane(synthetic_map):
    router = router_for("synthetic_grid")
    g = router.graph
    # the outermost lane of a road: a point 2 m beyond its outer (right) edge lies in no lane
    lane = next(l for l in synthetic_map.lanes.values()
                if not l.is_intersection and l.length_m > 60
                and not any(a == l.id and e["side"] < 0 for (a, _), e in g.neighbours.items())
                and not router.lane_index.containing_lanes(np.array([_left_of(l, l.length_m / 2, -3.75)]))[0])
    x, y = _left_of(lane, lane.length_m / 2, -3.75)
    m = router.match_goal((x, y))
    assert (m.lane_id, m.how) == (lane.id, "nearest") and m.distance_m == pytest.approx(2.0, abs=1e-6)
    with pytest.raises(OffMapError, match=r"no lane is within the bound of 1\.5 m"):
        router.match_goal((x, y), max_match_m=1.5)
    with pytest.raises(OffMapError, match="finite"):
        router.match_goal((float("nan"), 0.0))


def test_a_goal_heading_chooses_between_overlapping_junction_lanes(synthetic_map):
    router = router_for("synthetic_grid")
    index = router.lane_index
    # junction lanes that turn: at 70 % along, each overlaps others running in other directions
    checked = 0
    for lane in sorted((l for l in synthetic_map.lanes.values() if l.is_intersection), key=lambda l: l.id):
        x, y, h = _pose_on(lane, 0.7 * lane.length_m)
        inside = index.containing_lanes(np.array([[x, y]]))[0]
        others = [o for o in inside if o != lane.id]
        if not others:
            continue
        m = router.match_goal((x, y), goal_heading=h)
        assert m.lane_id == lane.id and m.how == "contains"
        # without a heading: the nearest centreline (ours: 0 m), which is the lane itself too
        assert router.match_goal((x, y)).lane_id == lane.id
        checked += 1
        # a heading opposite to every containing lane is refused, not snapped elsewhere
        dh = [abs(float(wrap_angle(_pose_on(synthetic_map.lanes[o], 0.0)[2] - h - np.pi))) for o in inside]
        if min(dh) > np.pi / 2:
            with pytest.raises(OffMapError, match="another direction"):
                router.match_goal((x, y), goal_heading=h + np.pi)
    assert checked >= 20


def test_a_goal_on_the_lane_beside_the_start_is_not_a_0_m_route(synthetic_map):
    router = router_for("synthetic_grid")
    a, b = _straight_pair(synthetic_map, router.graph)
    start = _pose_on(a, a.length_m / 2)
    goal = _left_of(a, a.length_m / 2, 3.5)            # B's centreline, level with the start
    # the old matching took every lane's waypoint within 5 m, the start's own included: 0 m
    legacy = router.routes(start, goal_nodes=router.graph.match_goal(*goal))[0]
    assert legacy.length_m == 0.0
    route = router.route(start, goal=goal)
    assert route.lane_ids[-1] == b.id and route.length_m > 10
    assert route.to_dict()["goal"] == {"lane_id": b.id, "s_m": pytest.approx(a.length_m / 2, abs=0.05),
                                       "match": "contains", "distance_m": 0.0}


def test_a_goal_behind_the_start_on_its_own_lane_is_a_route_around(synthetic_map):
    router = router_for("synthetic_grid")
    a, _ = _straight_pair(synthetic_map, router.graph)
    start = _pose_on(a, a.length_m / 2)
    for behind_m in (0.3, 1.0, 5.0, 20.0):           # 0.3 m: both share the start's waypoint
        route = router.route(start, goal=_pose_on(a, a.length_m / 2 - behind_m)[:2])
        assert route.lane_ids[0] == a.id and route.lane_ids[-1] == a.id and len(route.lane_ids) > 3
        assert route.length_m > 100, route.length_m          # once round a block of the grid
    # the goal lane itself when the start is past its beginning: round as well
    assert router.route(start, goal_lane=a.id).length_m > 100
    # ahead on the same lane: straight along it
    ahead = router.route(start, goal=_pose_on(a, a.length_m / 2 + 10.0)[:2])
    assert ahead.lane_ids == (a.id,) and ahead.length_m == pytest.approx(10.0, abs=2.0)
    # the route is a loop that the alternatives (penalty method) still handle
    routes = router.routes(start, goal=_pose_on(a, a.length_m / 2 - 5.0)[:2], alternatives=3)
    assert all(r.lane_ids[-1] == a.id and r.length_m > 100 for r in routes)


# ---------------------------------------------------------------------------------------------- Lanelet2
LANELET2_POINTS_PER_TOWN = 400
MIN_TIES_PER_TOWN = 20        # 40-183 of 400 points lie in several lanes (junctions, lane ends)


def _lanelet2_layer(town: str):
    import lanelet2

    from core.maps.lanelet_loader import lanelet2_routing_graph

    lmap, _ = lanelet2_routing_graph(default_cache_dir() / town)
    return lanelet2, lmap.laneletLayer


@pytest.mark.maps
@pytest.mark.slow
@pytest.mark.parametrize("town", TOWNS)
def test_goal_lane_agrees_with_lanelet2_point_in_lanelet(town):
    """Random points in and around lanes (uniform along a random lane, lateral offset up to 1.3 half
    widths): wherever Lanelet2 finds lanelets containing the point, ours is one of them, the only one
    when Lanelet2 finds one, and the one with the nearest centreline by Lanelet2's own measure when it
    finds several; where Lanelet2 finds none, we match 'nearest', never 'contains'."""
    lanelet2, layer = _lanelet2_layer(town)
    router = router_for(town)
    road_map, index = router.graph.road_map, router.lane_index
    by_id = {int(ll.id): ll for ll in layer}
    rng = np.random.default_rng(13)
    lanes = sorted(road_map.lanes)
    counts = {"one": 0, "several": 0, "none": 0}
    for _ in range(LANELET2_POINTS_PER_TOWN):
        lane = road_map.lanes[int(rng.choice(lanes))]
        s = float(rng.uniform(0, lane.length_m))
        off = float(rng.uniform(-1.3, 1.3)) * 0.5 * lane.mean_width_m
        x, y = _left_of(lane, s, off)
        p = lanelet2.core.BasicPoint2d(x, -y)                            # the file's left-handed frame
        theirs = {int(ll.id) for _, ll in lanelet2.geometry.findWithin2d(layer, p, 0.0)}
        theirs &= set(road_map.lanes)                                  # minus the dropped zero-length ones
        try:
            m = match_goal_point(router.graph, index, x, y, max_distance_m=5.0)
        except OffMapError:
            assert not theirs, (town, x, y, theirs)
            counts["none"] += 1
            continue
        if not theirs:
            assert m.how == "nearest", (town, x, y, m)
            counts["none"] += 1
            continue
        assert m.how == "contains" and m.lane_id in theirs, (town, x, y, m, theirs)
        if len(theirs) == 1:
            counts["one"] += 1
            continue
        counts["several"] += 1
        d = {lid: lanelet2.geometry.distanceToCenterline2d(by_id[lid], p) for lid in theirs}
        assert d[m.lane_id] <= min(d.values()) + 1e-6, (town, x, y, m, d)
    assert counts["one"] >= LANELET2_POINTS_PER_TOWN // 3 and counts["none"] >= 10, counts
    assert counts["several"] >= MIN_TIES_PER_TOWN, counts


# ---------------------------------------------------------------------------------------------- the issue
@pytest.mark.maps
@pytest.mark.parametrize("town", ["carla_Town10HD", "carla_Town03"])
def test_goal_at_a_lane_centre_routes_to_that_lane(town):
    """The issue's first case: on Town10HD a goal at the centre of a lane was routed to the adjacent lane
    (223 m where the lane itself needs 945 m). Over random (start, goal-lane centre) pairs the route now
    always ends on the goal's lane; where the old any-lane-within-5-m matching ended elsewhere, ours is
    the (longer) honest route, and at least one such pair exists on these towns."""
    router = router_for(town)
    g, road_map = router.graph, router.graph.road_map
    rng = np.random.default_rng(3)
    long_lanes = sorted(lid for lid, l in road_map.lanes.items() if not l.is_intersection and l.length_m > 20)
    differed = 0
    for _ in range(80):
        start_lane, goal_lane = (road_map.lanes[int(i)] for i in rng.choice(long_lanes, 2, replace=False))
        start = _pose_on(start_lane, start_lane.length_m / 2)
        goal = _pose_on(goal_lane, goal_lane.length_m / 2)[:2]
        try:
            route = router.route(start, goal=goal)
        except Exception as exc:      # unreachable pairs (dead ends) are not what this test is about
            assert type(exc).__name__ == "NoRouteError"
            continue
        assert route.lane_ids[-1] == goal_lane.id and route.meta["goal"]["match"] == "contains"
        assert route.length_m > 0
        legacy = router.routes(start, goal_nodes=g.match_goal(*goal))[0]
        if legacy.lane_ids[-1] != goal_lane.id:
            differed += 1
            assert legacy.cost <= route.cost + 1e-9
    assert differed >= 1
