import itertools

import numpy as np
import pytest

from core.errors import OffMapError
from core.geometry import wrap_angle
from core.routing import EdgeKind, GraphConfig, LaneGraph
from core.routing.lane_graph import LANE_CHANGE_KINDS

from .conftest import graph_for


def test_nodes_lie_on_centerlines_at_the_spacing(synthetic_map):
    g = LaneGraph(synthetic_map, GraphConfig(spacing_m=2.0))
    for lane in list(synthetic_map.lanes.values())[:20]:
        nodes = g.lane_nodes(lane.id)
        assert np.isclose(g.s[nodes[0]], 0.0)
        step = np.diff(g.s[nodes])
        if len(step):
            assert np.allclose(step, lane.length_m / len(nodes)) and np.all(np.abs(step - 2.0) < 1.0)
        # a node at arc s is at the centerline's point at s
        seg = np.linalg.norm(np.diff(g.xy[nodes], axis=0), axis=1)
        assert np.all(seg <= step + 1e-9)


def test_stay_and_continuation_edges_cover_the_topology(synthetic_map):
    g = LaneGraph(synthetic_map, GraphConfig(lane_changes=False))
    e = g.edges
    pairs = {(int(a), int(b)) for a, b in zip(e.src, e.dst, strict=True)}
    for lane in synthetic_map.lanes.values():
        nodes = g.lane_nodes(lane.id)
        for u, v in itertools.pairwise(nodes):
            assert (u, v) in pairs
        for sid in lane.successors:
            assert (int(nodes[-1]), int(g.lane_nodes(sid)[0])) in pairs
    assert not np.isin(e.kind, LANE_CHANGE_KINDS).any()
    # every lane's outgoing STAY edges plus one continuation add up to its length (no double counting)
    stay = e.kind == EdgeKind.STAY
    for lane in list(synthetic_map.lanes.values())[:30]:
        nodes = g.lane_nodes(lane.id)
        own = stay & np.isin(e.src, nodes)
        cont = np.flatnonzero(e.src == nodes[-1])
        assert np.isclose(e.length_m[own].sum() + e.length_m[cont[0]], lane.length_m, atol=0.31)


def test_turns_are_labelled_by_geometry(synthetic_map):
    g = LaneGraph(synthetic_map)
    e = g.edges
    for k, sign in ((EdgeKind.TURN_LEFT, 1), (EdgeKind.TURN_RIGHT, -1)):
        idx = np.flatnonzero(e.kind == k)
        assert len(idx) > 0
        for i in idx:
            succ = synthetic_map.lanes[int(g.lane[e.dst[i]])]
            assert sign * wrap_angle(succ.end_heading - succ.start_heading) > np.deg2rad(30)


def test_lane_change_edges_on_synthetic_roads_go_both_ways(synthetic_map):
    g = LaneGraph(synthetic_map)
    e = g.edges
    left = e.kind == EdgeKind.LANE_CHANGE_LEFT
    right = e.kind == EdgeKind.LANE_CHANGE_RIGHT
    assert left.sum() > 0 and right.sum() > 0
    for i in np.flatnonzero(left | right):
        u, v = e.src[i], e.dst[i]
        h = g.heading[u]
        d = g.xy[v] - g.xy[u]
        lat = -d[0] * np.sin(h) + d[1] * np.cos(h)
        assert (lat > 0) == bool(left[i])               # left edges go to the left
        assert 2.5 <= abs(lat) <= 5.0
        assert not synthetic_map.lanes[int(g.lane[u])].is_intersection
        assert not synthetic_map.lanes[int(g.lane[v])].is_intersection
        lon = d[0] * np.cos(h) + d[1] * np.sin(h)
        assert lon > 0                                   # always forward


@pytest.mark.maps
@pytest.mark.parametrize("map_id", ["carla_Town03", "carla_Town04"])
def test_multi_lane_roads_get_lane_changes_both_ways(map_id):
    g = graph_for(map_id)
    sides = {pair: n["side"] for pair, n in g.neighbours.items()}
    assert len(sides) >= 40
    mutual = [(a, b) for (a, b) in sides if (b, a) in sides]
    assert len(mutual) >= 0.9 * len(sides), (len(mutual), len(sides))
    assert all(sides[(a, b)] == -sides[(b, a)] for a, b in mutual)     # A left of B <=> B right of A
    e = g.edges
    lc_lanes = {(int(g.lane[u]), int(g.lane[v])) for u, v in
                zip(e.src[np.isin(e.kind, LANE_CHANGE_KINDS)], e.dst[np.isin(e.kind, LANE_CHANGE_KINDS)], strict=True)}
    assert sum((b, a) in lc_lanes for a, b in lc_lanes) >= 0.9 * len(lc_lanes)


def test_costs_are_pluggable_and_validated(synthetic_map):
    g = LaneGraph(synthetic_map)
    t = g.cost("time")
    d = g.cost("distance")
    assert np.all(t > 0) and np.allclose(d, g.edges.length_m)
    # time >= distance / speed limit; lane changes pay the penalty
    assert np.all(t + 1e-9 >= g.edges.length_m / g.edges.speed_limit_mps)
    lc = np.isin(g.edges.kind, LANE_CHANGE_KINDS)
    assert np.all(t[lc] >= g.config.lane_change_penalty_s)
    assert np.allclose(g.cost(lambda edges, cfg: 2 * edges.length_m), 2 * d)
    with pytest.raises(ValueError):
        g.cost(lambda edges, cfg: -edges.length_m)


def test_match_pose_and_goal(synthetic_map):
    g = LaneGraph(synthetic_map)
    lane = next(l for l in synthetic_map.lanes.values() if not l.is_intersection)
    p = lane.centerline[3]
    node = g.match_pose(p[0], p[1], lane.headings[3])
    assert g.lane[node] == lane.id
    # the same place facing the other way matches no lane running that way
    with pytest.raises(OffMapError, match="against traffic"):
        g.match_pose(p[0], p[1], lane.headings[3] + np.pi)
    with pytest.raises(OffMapError, match="from the nearest lane"):
        g.match_pose(5000.0, 5000.0, 0.0)
    with pytest.raises(OffMapError, match="finite"):
        g.match_pose(float("nan"), 0.0, 0.0)
    goals = g.match_goal(p[0], p[1])
    assert node in goals or any(g.lane[n] == lane.id for n in goals)
    with pytest.raises(OffMapError):
        g.lane_nodes(-12345)


def test_pose_against_traffic_does_not_snap_to_the_next_lane(synthetic_map):
    g = LaneGraph(synthetic_map)
    # the inner westbound lane of the bottom road, facing east: the eastbound lane is 3.5 m away
    lane = next(l for l in synthetic_map.lanes.values()
                if not l.is_intersection and abs(l.start_heading - np.pi) < 0.1 and l.centerline[0][1] < 3)
    p = lane.centerline[len(lane.centerline) // 2]
    with pytest.raises(OffMapError, match="against traffic"):
        g.match_pose(p[0], p[1], 0.0)


def test_unknown_cost_model_is_a_planner_error(synthetic_map):
    from core.errors import PlannerError

    with pytest.raises(PlannerError, match="unknown cost model"):
        LaneGraph(synthetic_map).cost("fuel")
