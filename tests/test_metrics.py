"""``core.metrics``: paired with/without fixtures per failure kind on hand-built segments of the synthetic
grid, exact lane tests against shapely, the registry's errors and the pooled intervals by hand.

Synthetic grid facts used here (``core.maps.synthetic``): eastbound lanes 1 (outer, y = -5.25) and
2 (inner, y = -1.75) run x = 10 -> 110, 3.5 m wide, one road section; at the junction at x = 120 lane 2
goes straight on junction lane 59 (to lane 10) or turns left on 60 (to lane 14, northbound at x = 121.75);
lanes 3 / 4 are the westbound lanes of the same road (y = 5.25 / 1.75).
"""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest
import shapely

from core.geometry import interpolate_polyline
from core.maps import load_map
from core.maps.lane_index import LaneIndex
from core.metrics import (
    METRICS,
    DuplicateMetricError,
    UnknownMetricError,
    aggregate,
    boxes_on_surface,
    collision_steps,
    displacement_errors,
    ego_overlaps,
    evaluate_segment,
    get_metric,
    points_on_road_route,
    progress_ratio,
    register,
    route_progress_m,
    segment_checks,
)
from core.metrics.registry import unregister
from core.scene import CURRENT_STEP, DT_S, SEGMENT_STEPS, AgentTrajectories, RouteRef, Segment
from tests.conftest import graph_for

MAP = "synthetic_grid"
ROUTE_LANES = (2, 59, 10)
CAR_L, CAR_W = 4.6, 2.0
T_S = np.arange(SEGMENT_STEPS) * DT_S
EVAL = SEGMENT_STEPS - CURRENT_STEP          # evaluated steps


@pytest.fixture(scope="module")
def road_map():
    return load_map(MAP)


@pytest.fixture(scope="module")
def graph():
    return graph_for(MAP)


@pytest.fixture(scope="module")
def index(road_map):
    return LaneIndex(road_map)


def chain_polyline(road_map, lane_ids) -> np.ndarray:
    lanes = road_map.lanes
    return np.concatenate([lanes[lane_ids[0]].centerline] + [lanes[l].centerline[1:] for l in lane_ids[1:]])


def drive(road_map, lane_ids, s0_m: float, speed_mps: float, lateral_m=0.0):
    """(x, y, heading) (SEGMENT_STEPS,) along a lane chain at constant speed, ``lateral_m`` to the left."""
    xy, h = interpolate_polyline(chain_polyline(road_map, lane_ids), s0_m + speed_mps * T_S)
    lat = np.broadcast_to(np.asarray(lateral_m, dtype=np.float64), h.shape)
    return xy[:, 0] - lat * np.sin(h), xy[:, 1] + lat * np.cos(h), h


def make_segment(road_map, agents: list[tuple], route_lanes=ROUTE_LANES) -> Segment:
    """agents: [(x, y, heading[, valid])] each (SEGMENT_STEPS,); agent 0 is the AV."""
    a = len(agents)
    x, y, h = (np.stack([np.broadcast_to(ag[i], (SEGMENT_STEPS,)) for ag in agents]).astype(np.float64)
               for i in range(3))
    valid = np.stack([ag[3] if len(ag) > 3 else np.ones(SEGMENT_STEPS, dtype=bool) for ag in agents])
    shape = (a, SEGMENT_STEPS)
    traj = AgentTrajectories(x=x, y=y, heading=h, speed=np.zeros(shape), length=np.full(shape, CAR_L),
                             width=np.full(shape, CAR_W), valid=valid)
    route = RouteRef(lane_ids=np.asarray(route_lanes, dtype=np.int64),
                     polyline=chain_polyline(road_map, route_lanes).astype(np.float32))
    seg = Segment(segment_id="test", map_id=road_map.map_id, run_id="test", seed=0, start_step=0, agents=traj,
                  agent_ids=np.arange(a, dtype=np.int64), agent_type=np.zeros(a, dtype=np.int8),
                  fully_observed=valid.all(axis=1), ego_index=0, light_ids=np.zeros(0, dtype=np.int64),
                  light_states=np.zeros((0, SEGMENT_STEPS), dtype=np.int8), logged_route=route)
    seg.validate()
    return seg


def av_on_lane(road_map, speed=8.0, lateral_m=0.0):
    """The AV on lane 2 from x = 20 at 8 m/s: x = 28 at the current step, 100 at the end (inside lane 2)."""
    return drive(road_map, (2,), 10.0, speed, lateral_m)


def oncoming(road_map):
    """A car on the westbound inner lane 4, passing the AV (3.5 m centre to centre: 1.5 m gap)."""
    return drive(road_map, (4,), 10.0, 8.0)


def future(base, changed):
    """``base`` until the current step, ``changed`` from it on (same shapes)."""
    return tuple(np.where(np.arange(SEGMENT_STEPS) >= CURRENT_STEP, c, b) for b, c in zip(base, changed, strict=True))


@pytest.fixture(scope="module")
def logged(road_map):
    return make_segment(road_map, [av_on_lane(road_map), oncoming(road_map)])


def evaluate(rollout, logged, graph, index, **kw):
    return evaluate_segment(rollout, logged, graph, index, **kw)


# ---------------------------------------------------------------------------------------------- success
def test_playback_succeeds_with_full_progress_and_zero_error(logged, graph, index):
    r = evaluate(logged, logged, graph, index)
    assert set(r) == set(METRICS)
    assert r["success"] is True
    assert (r["route_failure"], r["collision"], r["offroad"]) == (False, False, False)
    assert r["route_progress_ratio"] == pytest.approx(1.0)
    assert r["ade"] == 0.0 and r["fde"] == 0.0
    c = segment_checks(logged, logged, graph, index)
    for steps in (c.collision_steps, c.offroad_steps, c.route_failure_steps, c.expert_route_failure_steps):
        assert steps.shape == (EVAL,) and not steps.any()


# ---------------------------------------------------------------------------------------------- collision
@pytest.mark.parametrize("k", [CURRENT_STEP, 60, SEGMENT_STEPS - 1])
def test_collision_at_step_k_and_only_then(road_map, logged, graph, index, k):
    av = av_on_lane(road_map)
    only_k = np.arange(SEGMENT_STEPS) == k
    # A car across the AV's nose at step k only (valid there and nowhere else).
    intruder = (av[0] + 3.0, av[1] + 1.0, np.full(SEGMENT_STEPS, 0.5), only_k)
    seg = make_segment(road_map, [av, oncoming(road_map), intruder])
    c = segment_checks(seg, seg, graph, index)
    assert np.flatnonzero(c.collision_steps).tolist() == [k - CURRENT_STEP]
    assert np.argwhere(c.collision_agents).tolist() == [[1, k - CURRENT_STEP]]     # the intruder's row
    r = evaluate(seg, seg, graph, index)
    assert r["collision"] and not r["success"] and not r["offroad"] and not r["route_failure"]


def test_collision_needs_a_valid_overlapping_agent(road_map, graph, index):
    av = av_on_lane(road_map)
    k = 60
    only_k = np.arange(SEGMENT_STEPS) == k
    # Same box as above but invalid at k (valid everywhere else, where it is far from the AV): no collision.
    x = np.where(only_k, av[0] + 3.0, av[0] + 60.0)
    ghost = (x, np.full(SEGMENT_STEPS, -1.75), np.full(SEGMENT_STEPS, 0.5), ~only_k)
    # A car 5.0 m ahead in the AV's lane: a 0.4 m gap, nose to tail.
    ahead = (av[0] + CAR_L + 0.4, av[1], av[2])
    seg = make_segment(road_map, [av, oncoming(road_map), ghost, ahead])
    assert not evaluate(seg, seg, graph, index)["collision"]
    # ... and 4.5 m ahead it touches: -0.1 m gap.
    seg = make_segment(road_map, [av, (av[0] + CAR_L - 0.1, av[1], av[2])])
    assert evaluate(seg, seg, graph, index)["collision"]


def test_collision_uses_the_rollout_agents(road_map, graph, index):
    # The AV brakes to 4 m/s in the rollout; the car 15 m behind keeps 8 m/s if it plays its log back
    # (it runs into the AV) and not if the simulator slows it down too.
    av = av_on_lane(road_map)
    s_now = 10.0 + 8.0 * T_S[CURRENT_STEP]
    slow = future(av, drive(road_map, (2,), s_now - 4.0 * T_S[CURRENT_STEP], 4.0))
    behind = (av[0] - 15.0, av[1], av[2])
    behind_reactive = future(behind, (slow[0] - 15.0, av[1], av[2]))
    log = make_segment(road_map, [av, behind])
    assert not evaluate(log, log, graph, index)["collision"]
    assert evaluate(make_segment(road_map, [slow, behind]), log, graph, index)["collision"]
    assert not evaluate(make_segment(road_map, [slow, behind_reactive]), log, graph, index)["collision"]


# ---------------------------------------------------------------------------------------------- off-road
def test_offroad_when_shifted_off_the_road_and_not_within_tolerance(road_map, logged, graph, index):
    av = av_on_lane(road_map)
    # Lane 1's right edge is y = -7.0. AV centre at -6.45: right corners at -7.45 (0.45 m out, tolerated).
    near_edge = future(av, av_on_lane(road_map, lateral_m=-4.7))
    roll = make_segment(road_map, [near_edge, oncoming(road_map)])
    r = evaluate(roll, logged, graph, index)
    assert not r["offroad"] and not r["route_failure"] and r["success"]
    # Centre at -6.6: corners 0.6 m out -> off-road from the first shifted step; the centre is within 0.5 m
    # of lane 1 (on the route), so it is no route failure.
    off = future(av, av_on_lane(road_map, lateral_m=-4.85))
    roll = make_segment(road_map, [off, oncoming(road_map)])
    r = evaluate(roll, logged, graph, index)
    assert r["offroad"] and not r["route_failure"] and not r["success"] and not r["collision"]
    c = segment_checks(roll, logged, graph, index)
    assert c.offroad_steps.all()
    # The tolerance is a parameter: at 0.7 m the same box is on the road.
    assert not evaluate(roll, logged, graph, index, offroad_tolerance_m=0.7)["offroad"]


def test_offroad_from_a_later_step(road_map, logged, graph, index):
    k = 100
    lat = np.where(np.arange(SEGMENT_STEPS) >= k, -6.0, 0.0)
    roll = make_segment(road_map, [av_on_lane(road_map, lateral_m=lat), oncoming(road_map)])
    c = segment_checks(roll, logged, graph, index)
    assert np.flatnonzero(c.offroad_steps).tolist() == list(range(k - CURRENT_STEP, EVAL))
    # Shifted 6 m right, the centre is 1.0 m beyond lane 1's edge: off the road-route too.
    assert np.array_equal(c.route_failure_steps, c.offroad_steps)


# ---------------------------------------------------------------------------------------------- route failure
def test_route_failure_onto_the_oncoming_lane_is_not_offroad(road_map, logged, graph, index):
    av = av_on_lane(road_map)
    # Drift left by up to 3.5 m over the future: ends on lane 4 (westbound), a lane of the road but not of
    # the road-route.
    ramp = 3.5 * np.clip((T_S - T_S[CURRENT_STEP]) / 3.0, 0.0, 1.0)
    roll = make_segment(road_map, [av_on_lane(road_map, lateral_m=ramp)])
    log = make_segment(road_map, [av])
    r = evaluate(roll, log, graph, index)
    assert r["route_failure"] and not r["offroad"] and not r["collision"] and not r["success"]
    c = segment_checks(roll, log, graph, index)
    lateral = ramp[CURRENT_STEP:]
    # Off the route exactly once the centre is more than 0.5 m past lane 2's left edge (1.75 m).
    assert np.array_equal(c.route_failure_steps, lateral > 2.25 + 1e-6)
    assert not c.expert_route_failure_steps.any()
    assert math.isnan(r["route_progress_ratio"])          # undefined: the policy left the route


def test_route_failure_on_a_wrong_turn_is_not_offroad(road_map, graph, index):
    # From x = 60, 8 m/s: the junction at x = 110 is reached during the future.
    straight = drive(road_map, ROUTE_LANES, 50.0, 8.0)
    left = drive(road_map, (2, 60, 14), 50.0, 8.0)
    log = make_segment(road_map, [straight])
    r_log = evaluate(log, log, graph, index)
    assert r_log["success"]
    roll = make_segment(road_map, [future(straight, left)])
    r = evaluate(roll, log, graph, index)
    assert r["route_failure"] and not r["offroad"] and not r["collision"]
    # Routed left instead, the same turn is fine.
    roll_left = make_segment(road_map, [future(straight, left)], route_lanes=(2, 60, 14))
    assert evaluate(roll_left, roll_left, graph, index)["success"]


def test_progress_ratio_undefined_when_the_expert_left_the_route(road_map, graph, index):
    # The expert turned left although told to go straight; the policy follows the route: no ratio.
    straight = drive(road_map, ROUTE_LANES, 50.0, 8.0)
    left = drive(road_map, (2, 60, 14), 50.0, 8.0)
    log = make_segment(road_map, [left])
    roll = make_segment(road_map, [future(left, straight)])
    r = evaluate(roll, log, graph, index)
    assert r["success"] and math.isnan(r["route_progress_ratio"])
    assert segment_checks(roll, log, graph, index).expert_route_failure_steps.any()
    assert evaluate(log, log, graph, index)["route_failure"]


def test_lane_change_within_the_road_route_is_no_failure(road_map, logged, graph, index):
    ramp = -3.5 * np.clip((T_S - T_S[CURRENT_STEP]) / 3.0, 0.0, 1.0)      # to lane 1, same road section
    roll = make_segment(road_map, [av_on_lane(road_map, lateral_m=ramp), oncoming(road_map)])
    r = evaluate(roll, logged, graph, index)
    assert r["success"] and r["route_progress_ratio"] == pytest.approx(1.0, abs=1e-6)
    assert r["fde"] == pytest.approx(3.5)


# ---------------------------------------------------------------------------------------------- progress, ADE
def test_progress_ratio_half_as_far(road_map, logged, graph, index):
    av = av_on_lane(road_map)
    s_now = 10.0 + 8.0 * T_S[CURRENT_STEP]
    half = future(av, drive(road_map, (2,), s_now - 4.0 * T_S[CURRENT_STEP], 4.0))
    roll = make_segment(road_map, [half, oncoming(road_map)])
    r = evaluate(roll, logged, graph, index)
    assert r["success"]
    assert r["route_progress_ratio"] == pytest.approx(0.5, abs=1e-4)
    # ADE / FDE against the log: the gap grows linearly to 4 m/s * 9 s = 36 m.
    gap = 4.0 * (T_S[CURRENT_STEP + 1:] - T_S[CURRENT_STEP])
    assert r["fde"] == pytest.approx(36.0, abs=1e-4)
    assert r["ade"] == pytest.approx(gap.mean(), abs=1e-4)


def test_progress_ratio_undefined_when_the_expert_stands_still(road_map, graph, index):
    parked = (np.full(SEGMENT_STEPS, 50.0), np.full(SEGMENT_STEPS, -1.75), np.zeros(SEGMENT_STEPS))
    log = make_segment(road_map, [parked])
    moving = make_segment(road_map, [future(parked, drive(road_map, (2,), 40.0 - 8 * T_S[CURRENT_STEP], 8.0))])
    assert math.isnan(evaluate(moving, log, graph, index)["route_progress_ratio"])
    assert evaluate(log, log, graph, index)["success"]


def test_constant_offset_gives_ade_equal_fde(road_map, logged, graph, index):
    roll = make_segment(road_map, [future(av_on_lane(road_map), av_on_lane(road_map, lateral_m=-1.0)),
                                   oncoming(road_map)])
    r = evaluate(roll, logged, graph, index)
    assert r["ade"] == pytest.approx(1.0) and r["fde"] == pytest.approx(1.0)


def test_pure_progress_and_displacement_functions():
    line = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]])
    assert route_progress_m(np.array([[1.0, 0.5], [10.5, 4.0]]), line) == pytest.approx(13.0)
    assert route_progress_m(np.array([[5.0, 0.0], [2.0, 0.0]]), line) == pytest.approx(-3.0)
    assert progress_ratio(5.0, 10.0) == 0.5
    assert math.isnan(progress_ratio(5.0, 0.5)) and math.isnan(progress_ratio(5.0, float("nan")))
    assert displacement_errors(np.array([[0.0, 0.0], [3.0, 4.0]]), np.zeros((2, 2))) == (2.5, 5.0)
    with pytest.raises(ValueError):
        displacement_errors(np.zeros((3, 2)), np.zeros((2, 2)))
    with pytest.raises(ValueError):
        route_progress_m(np.zeros((1, 2)), line)


# ---------------------------------------------------------------------------------------------- pure checks
def test_ego_overlaps_masks_invalid_rows_holding_garbage():
    ego = np.tile([0.0, 0.0, 4.0, 2.0, 0.0], (3, 1))
    others = np.tile([1.0, 0.0, 4.0, 2.0, 0.0], (2, 3, 1))
    others[1, :, 2] = -5.0                                  # garbage size on an invalid row
    valid = np.array([[True, False, True], [False, False, False]])
    assert ego_overlaps(ego, others, valid).tolist() == [[True, False, True], [False, False, False]]
    assert collision_steps(ego, others, valid).tolist() == [True, False, True]
    with pytest.raises(ValueError):
        ego_overlaps(ego, others[:, :2], valid[:, :2])


def _reference_flags(road_map, points, tol, lane_ids=None):
    polys = [shapely.Polygon(l.polygon) for lid, l in road_map.lanes.items() if lane_ids is None or lid in lane_ids]
    union = shapely.union_all(polys)
    pts = shapely.points(points)
    outside = shapely.distance(union, pts)
    # Signed distance to the surface (negative inside); "clear" points are > 1e-6 from the decision boundary.
    signed = np.where(outside > 0, outside, -shapely.distance(union.boundary, pts))
    return signed <= tol, np.abs(signed - tol) > 1e-6


@pytest.mark.parametrize("tol", [0.0, 0.5])
def test_lane_flags_match_shapely_on_the_synthetic_grid(road_map, graph, index, tol):
    rng = np.random.default_rng(11)
    # Points near lane edges (where errors would be): jittered samples of the lane bounds, incl. the curves.
    bounds = np.concatenate([np.concatenate([l.left_bound, l.right_bound]) for l in road_map.lanes.values()])
    pts = bounds[rng.integers(0, len(bounds), 6000)] + rng.normal(scale=1.0, size=(6000, 2))
    _, road_lanes = graph.road_route(ROUTE_LANES)
    on_road, in_route = index.lane_flags(pts, tol, road_lanes)
    ref_road, clear_road = _reference_flags(road_map, pts, tol)
    ref_route, clear_route = _reference_flags(road_map, pts, tol, road_lanes)
    # Both outcomes are well represented among the points tested.
    assert (~ref_road[clear_road]).sum() > 200 and ref_road[clear_road].sum() > 200 and ref_route.sum() > 100
    assert np.array_equal(on_road[clear_road], ref_road[clear_road])
    assert np.array_equal(in_route[clear_route], ref_route[clear_route])
    assert np.array_equal(points_on_road_route(pts, road_lanes, index, tol)[clear_route], ref_route[clear_route])


@pytest.mark.maps
def test_lane_flags_match_shapely_on_town03_curves():
    """Town03's junction turns are tight (radius ~4 m): the outer side of curves is where a strip-based
    lane test leaves holes. Points inside lane polygons must all count as on the road."""
    road_map = load_map("carla_Town03")
    index = LaneIndex(road_map)
    rng = np.random.default_rng(5)
    inter = [l for l in road_map.lanes.values() if l.is_intersection]
    bounds = np.concatenate([np.concatenate([l.left_bound, l.right_bound]) for l in inter])
    pts = bounds[rng.integers(0, len(bounds), 5000)] + rng.normal(scale=0.5, size=(5000, 2))
    for tol in (0.0, 0.5):
        on_road, _ = index.lane_flags(pts, tol)
        ref, clear = _reference_flags(road_map, pts, tol)
        assert np.array_equal(on_road[clear], ref[clear])


def test_boxes_on_surface_shapes_and_nan(road_map, index):
    boxes = np.array([[[50.0, -1.75, CAR_L, CAR_W, 0.0], [50.0, -20.0, CAR_L, CAR_W, 0.0]]])
    assert boxes_on_surface(boxes, index).tolist() == [[True, False]]
    on, in_set = index.lane_flags(np.array([[np.nan, 0.0], [50.0, -1.75]]), 0.5, frozenset({2}))
    assert on.tolist() == [False, True] and in_set.tolist() == [False, True]


# ---------------------------------------------------------------------------------------------- inputs
def test_mismatched_inputs_raise(road_map, logged, graph, index):
    with pytest.raises(ValueError, match="start_step"):
        evaluate(logged, logged, graph, index, start_step=SEGMENT_STEPS - 1)
    other = make_segment(road_map, [av_on_lane(road_map)])
    with pytest.raises(ValueError, match="differ in shape"):
        evaluate(logged, other, graph, index)
    with pytest.raises(ValueError, match="map"):
        evaluate(logged, logged, SimpleNamespace(road_map=SimpleNamespace(map_id="elsewhere")), index)


# ---------------------------------------------------------------------------------------------- registry
def test_registry_errors():
    with pytest.raises(UnknownMetricError, match=r"unknown metric 'nope'.*collision"):
        get_metric("nope")
    assert isinstance(UnknownMetricError("x", []), KeyError)
    with pytest.raises(DuplicateMetricError, match="collision"):
        register("collision", kind="rate")(lambda c: False)
    with pytest.raises(ValueError, match="kind"):
        register("whatever", kind="median")
    assert {"success", "route_failure", "collision", "offroad", "route_progress_ratio", "ade", "fde"} <= set(METRICS)


def test_evaluate_unknown_metric_raises_before_any_work(logged, graph, index):
    with pytest.raises(UnknownMetricError, match="nope"):
        evaluate(logged, logged, graph, index, metrics=["collision", "nope"])


def test_a_registered_metric_is_evaluated_and_pooled(logged, graph, index):
    @register("test_steps_evaluated", kind="mean", unit="steps")
    def steps_evaluated(c):
        return float(len(c.ego_boxes))

    try:
        r = evaluate(logged, logged, graph, index, metrics=["test_steps_evaluated", "collision"])
        assert r == {"test_steps_evaluated": float(EVAL), "collision": False}
        assert aggregate([r, r])["test_steps_evaluated"]["unit"] == "steps"
    finally:
        unregister("test_steps_evaluated")
    assert "test_steps_evaluated" not in METRICS


# ---------------------------------------------------------------------------------------------- aggregate
def test_aggregate_matches_hand_computation():
    rows = [
        {"collision": True, "route_progress_ratio": 1.0, "ade": 1.0},
        {"collision": False, "route_progress_ratio": 0.9, "ade": 2.0},
        {"collision": False, "route_progress_ratio": 1.1, "ade": 3.0},
        {"collision": True, "route_progress_ratio": float("nan")},
        {"collision": False, "route_progress_ratio": float("nan")},
    ]
    agg = aggregate(rows)
    # rate: p = 2/5; 1.96 * sqrt(0.4 * 0.6 / 5) = 1.96 * 0.2190890 = 0.4294145
    assert agg["collision"]["n"] == 5
    assert agg["collision"]["mean"] == pytest.approx(40.0)
    assert agg["collision"]["ci95"] == pytest.approx(42.94145, abs=1e-4)
    assert agg["collision"]["unit"] == "%"
    # ratio over the 3 defined: mean 1.0; sample std 0.1; 1.96 * 0.1 / sqrt(3) = 0.1131607
    assert agg["route_progress_ratio"]["n"] == 3
    assert agg["route_progress_ratio"]["mean"] == pytest.approx(100.0)
    assert agg["route_progress_ratio"]["ci95"] == pytest.approx(11.31607, abs=1e-4)
    # mean (metres, not scaled): mean 2; std 1; 1.96 / sqrt(3) = 1.131607
    assert agg["ade"] == {"mean": pytest.approx(2.0), "ci95": pytest.approx(1.131607, abs=1e-5), "n": 3, "unit": "m"}


def test_aggregate_edge_cases():
    agg = aggregate([{"success": True}] * 4)
    assert agg["success"]["mean"] == 100.0 and agg["success"]["ci95"] == 0.0
    one = aggregate([{"ade": 2.0}])["ade"]
    assert one["mean"] == 2.0 and one["n"] == 1 and math.isnan(one["ci95"])
    assert aggregate([{"route_progress_ratio": float("nan")}])["route_progress_ratio"]["n"] == 0
    with pytest.raises(ValueError, match="True/False"):
        aggregate([{"collision": 0.5}])
    with pytest.raises(UnknownMetricError):
        aggregate([{"nope": 1.0}])
    assert aggregate([]) == {}
