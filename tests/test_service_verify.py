"""The /plan pipeline's pieces without a server: verification against shapely and core's per-step checks,
kinematic bounds, the fallback stop, ranking, and the request -> arrays step (futures)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from shapely.geometry import Point, Polygon
from shapely.ops import unary_union

from core.geometry import box_corners
from core.maps import load_map
from core.maps.lane_index import LaneIndex
from core.metrics.checks import collision_steps, offroad_steps, route_failure_steps
from core.metrics.lane_query import FastLaneQuery
from core.planning import fallback, rank
from core.planning.verify import (
    NO_FAILURE,
    KinematicLimits,
    collisions,
    first_true,
    kinematics,
    lane_checks,
    verify,
)
from core.scene import DT_S
from service.api.schemas import PlanRequest
from service.planning import scene
from tests.test_service import EXAMPLE


def _random_boxes(rng, shape, spread_m=6.0):
    xy = rng.uniform(-spread_m, spread_m, (*shape, 2))
    size = np.stack([rng.uniform(0.5, 5.0, shape), rng.uniform(0.3, 2.5, shape)], axis=-1)
    h = rng.uniform(-np.pi, np.pi, (*shape, 1))
    return np.concatenate([xy, size, h], axis=-1)


def _poly(box):
    return Polygon(box_corners(box))


def test_collisions_match_shapely_on_random_boxes():
    rng = np.random.default_rng(0)
    s, a, t = 6, 5, 7
    ego = _random_boxes(rng, (s, t))
    others = _random_boxes(rng, (a, t))
    valid = rng.uniform(size=(a, t)) > 0.2
    hit = collisions(ego, others, valid)
    ref = np.array([[[valid[j, k] and _poly(ego[i, k]).intersects(_poly(others[j, k])) for k in range(t)]
                     for j in range(a)] for i in range(s)])
    assert hit.shape == (s, a, t)
    assert hit.sum() > 10 and (~hit).sum() > 10          # both outcomes exercised
    np.testing.assert_array_equal(hit, ref)


def test_collisions_equal_core_per_candidate():
    rng = np.random.default_rng(1)
    ego = _random_boxes(rng, (8, 20), 10.0)
    others = _random_boxes(rng, (6, 20), 10.0)
    valid = np.ones((6, 20), bool)
    hit = collisions(ego, others, valid).any(axis=1)
    for i in range(8):
        np.testing.assert_array_equal(hit[i], collision_steps(ego[i], others, valid))


def _index(map_id: str):
    road_map = load_map(map_id)
    index = LaneIndex(road_map)
    return road_map, index, FastLaneQuery(index)


def _points_near_lanes(road_map, rng, n: int) -> np.ndarray:
    lanes = list(road_map.lanes.values())
    picks = rng.integers(len(lanes), size=n)
    pts = []
    for i in picks:
        c = lanes[i].centerline
        pts.append(c[rng.integers(len(c))] + rng.normal(0.0, 2.5, 2))
    return np.array(pts)


def test_fast_lane_query_matches_shapely_synthetic():
    road_map, _, fast = _index("synthetic_grid")
    rng = np.random.default_rng(2)
    pts = _points_near_lanes(road_map, rng, 600)
    lane_ids = frozenset(list(road_map.lanes)[::3])
    on_road, in_set = fast.lane_flags(pts, 0.5, lane_ids)
    union = unary_union([Polygon(l.polygon).buffer(0) for l in road_map.lanes.values()])
    sub = unary_union([Polygon(road_map.lanes[i].polygon).buffer(0) for i in lane_ids])
    ref_road = np.array([union.distance(Point(p)) <= 0.5 for p in pts])
    ref_set = np.array([sub.distance(Point(p)) <= 0.5 for p in pts])
    # shapely repairs self-touching outlines with buffer(0); allow disagreement only within 1 mm of 0.5 m
    near = np.array([abs(union.distance(Point(p)) - 0.5) < 1e-3 for p in pts])
    assert on_road.sum() > 100 and (~on_road).sum() > 20
    assert np.all((on_road == ref_road) | near)
    assert np.all((in_set == ref_set) | np.array([abs(sub.distance(Point(p)) - 0.5) < 1e-3 for p in pts]))


@pytest.mark.maps
def test_fast_lane_query_equals_lane_index_town03():
    road_map, index, fast = _index("carla_Town03")
    rng = np.random.default_rng(3)
    pts = _points_near_lanes(road_map, rng, 4000)
    lane_ids = frozenset(list(road_map.lanes)[::5])
    for tol in (0.0, 0.5, 1.5):
        a = fast.lane_flags(pts, tol, lane_ids)
        b = index.lane_flags(pts, tol, lane_ids)
        np.testing.assert_array_equal(a[0], b[0])
        np.testing.assert_array_equal(a[1], b[1])
    # rows whose on-road flag is not needed may stay unresolved, but the set flag is exact
    need = rng.uniform(size=len(pts)) > 0.5
    a = fast.lane_flags(pts, 0.5, lane_ids, need)
    b = index.lane_flags(pts, 0.5, lane_ids)
    np.testing.assert_array_equal(a[1], b[1])
    np.testing.assert_array_equal(a[0][need], b[0][need])


@pytest.mark.maps
def test_lane_checks_equal_core_checks_per_candidate():
    # Candidates drifting off a Town03 lane: first off-road / off-route steps as core's per-step checks.
    road_map, index, fast = _index("carla_Town03")
    lane = max(road_map.lanes.values(), key=lambda l: l.length_m)
    rng = np.random.default_rng(4)
    s, t = 12, 60
    base = lane.centerline[0]
    d = lane.centerline[min(5, len(lane.centerline) - 1)] - base
    h0 = np.arctan2(d[1], d[0])
    turn = rng.normal(0.0, 0.02, (s, 1)) * np.arange(t)[None]
    heading = h0 + np.cumsum(turn, axis=1) * 0.05
    step = 0.8
    x = base[0] + np.cumsum(step * np.cos(heading), axis=1)
    y = base[1] + np.cumsum(step * np.sin(heading), axis=1)
    boxes = np.stack([x, y, np.full((s, t), 4.5), np.full((s, t), 2.0), heading], axis=-1)
    road = frozenset([lane.id, *lane.successors])
    off, route = lane_checks(boxes, fast, road)
    ref_off = np.array([first_true(offroad_steps(b, index)) for b in boxes])
    ref_route = np.array([first_true(route_failure_steps(b[:, :2], road, index)) for b in boxes])
    np.testing.assert_array_equal(off, ref_off)
    np.testing.assert_array_equal(route, ref_route)
    assert (off != NO_FAILURE).any() and (route != NO_FAILURE).any()


def _straight(v_mps, t=90, accel=0.0, h=0.3):
    tt = np.arange(t + 1) * DT_S
    s = v_mps * tt + 0.5 * accel * tt ** 2
    return np.stack([s * np.cos(h), s * np.sin(h), np.full(t + 1, h)], axis=-1)[None]


def test_kinematics_bounds():
    limits = KinematicLimits()
    ok = kinematics(_straight(10.0), 10.0, limits)
    assert ok["step"][0] == NO_FAILURE and ok["max_accel"][0] < 1e-6 and ok["accel_rms"][0] < 1e-6
    # speed along the heading from pose differences
    np.testing.assert_allclose(ok["speed"][0], 10.0, atol=1e-9)
    # a constant 6 m/s^2 forward is flagged; 3 m/s^2 is not
    assert kinematics(_straight(2.0, accel=6.0), 2.0, limits)["reason"][0] == "acceleration"
    assert kinematics(_straight(2.0, accel=3.0), 2.0, limits)["step"][0] == NO_FAILURE
    # braking at 10 m/s^2 from 20 m/s is flagged, with the smoothed acceleration about right
    hard = kinematics(_straight(20.0, t=20, accel=-10.0), 20.0, limits)
    assert hard["reason"][0] == "deceleration" and 8.0 < hard["max_decel"][0] <= 10.5
    # a 3 m radius circle at 5 m/s: curvature 0.33 1/m and 8.3 m/s^2 lateral
    r, v = 3.0, 5.0
    ang = np.arange(91) * DT_S * v / r
    circle = np.stack([r * np.sin(ang), r * (1 - np.cos(ang)), ang], axis=-1)[None]
    kin = kinematics(circle, v, limits)
    assert kin["step"][0] != NO_FAILURE and kin["reason"][0] in ("lateral acceleration", "curvature")
    assert kin["max_curv"][0] == pytest.approx(1 / r, rel=0.02)
    # reversing
    assert kinematics(_straight(-2.0), -2.0, limits)["reason"][0] == "reversing"
    # per-step jitter of +-0.3 m/s around 10 m/s is noise, not acceleration
    rng = np.random.default_rng(5)
    v_noisy = 10.0 + rng.uniform(-0.3, 0.3, 90)
    s = np.r_[0.0, np.cumsum(v_noisy * DT_S)]
    noisy = np.stack([s, np.zeros(91), np.zeros(91)], axis=-1)[None]
    assert kinematics(noisy, 10.0, limits)["step"][0] == NO_FAILURE


def test_fallback_is_a_comfortable_stop_along_the_route():
    route = np.array([[0.0, 0.0], [50.0, 0.0], [50.0, 50.0]])
    pose = np.array([-1.0, 0.4, 0.05])
    poses = fallback.comfortable_stop(pose, 10.0, route, 90)
    assert poses.shape == (1, 91, 3)
    np.testing.assert_array_equal(poses[0, 0], pose)
    kin = kinematics(poses, 10.0, KinematicLimits())
    assert kin["step"][0] == NO_FAILURE
    v = kin["speed"][0]
    stop_step = int(np.ceil(10.0 / fallback.COMFORT_DECEL_MPS2 / DT_S))
    assert np.all(np.diff(v[1:]) <= 1e-6) and np.all(v[stop_step + 1:] < 1e-6)
    # the braking distance v^2 / 2a, along the route
    travelled = np.linalg.norm(np.diff(poses[0, :, :2], axis=0), axis=1).sum()
    assert travelled == pytest.approx(10.0 ** 2 / (2 * fallback.COMFORT_DECEL_MPS2), rel=0.02)
    assert abs(poses[0, -1, 1]) < 0.05                                   # on the route's line by then
    # a stopped AV stays put
    still = fallback.comfortable_stop(pose, 0.0, route, 30)
    np.testing.assert_array_equal(still[0], np.tile(pose, (31, 1)))


def test_rank_valid_first_then_score():
    valid = np.array([False, True, True, False, True])
    score = np.array([100.0, 1.0, 5.0, 50.0, 5.0])
    assert rank.rank(valid, score).tolist() == [2, 4, 1, 0, 3]
    s = rank.scores(np.array([10.0, 10.0]), np.array([0.0, 1.0]), np.array([0.0, 0.0]), np.array([-1.0, -1.0]))
    assert s[0] - s[1] == pytest.approx(rank.ACCEL_WEIGHT)


def test_constant_velocity_futures_and_given_futures():
    body = json.loads(EXAMPLE.read_text())
    a0 = body["agents"][0]
    a0["history"] = {"x": [10.0], "y": [20.0], "heading": [np.pi / 2], "speed_mps": [3.0]}
    a1 = dict(body["agents"][1], history={"x": [0.0], "y": [0.0], "heading": [0.0], "speed_mps": [1.0]},
              future={"x": [0.1, 0.2], "y": [0.0, 0.0], "heading": [0.0, 0.0], "speed_mps": [1.5, 1.5],
                      "valid": [True, True]})
    body["agents"] = [a0, a1]
    req = PlanRequest.model_validate(body)
    states, valid = scene.agent_futures(req, 5)
    assert valid.all()
    t = np.arange(1, 6) * DT_S
    np.testing.assert_allclose(states[0, :, 0], 10.0, atol=1e-9)
    np.testing.assert_allclose(states[0, :, 1], 20.0 + 3.0 * t)
    # given for two steps, then extrapolated from the last given state at its speed
    np.testing.assert_allclose(states[1, :2, 0], [0.1, 0.2])
    np.testing.assert_allclose(states[1, 2:, 0], 0.2 + 1.5 * np.arange(1, 4) * DT_S)
    boxes = scene.agent_boxes(req, states)
    assert boxes.shape == (2, 5, 5) and boxes[0, 0, 2] == a0["length_m"]


@pytest.mark.maps
def test_verify_reports_the_agent_hit_first():
    road_map, _, fast = _index("carla_Town03")
    lane = max(road_map.lanes.values(), key=lambda l: l.length_m)
    c = lane.centerline
    h = np.arctan2(c[1, 1] - c[0, 1], c[1, 0] - c[0, 0])
    poses = _straight(10.0, t=30, h=h) + np.r_[c[0], 0.0]
    # agent 7 stands 20 m ahead, agent 3 far away; the AV (4.5 m) reaches agent 7 (4.5 m) after ~1.55 s
    ahead = np.r_[c[0] + 20.0 * np.array([np.cos(h), np.sin(h)]), 4.5, 2.0, h]
    far = np.r_[c[0] + 500.0, 4.5, 2.0, 0.0]
    boxes = np.stack([np.tile(far, (30, 1)), np.tile(ahead, (30, 1))])
    ver = verify(poses, 4.5, 2.0, 10.0, boxes, np.ones((2, 30), bool), np.array([3, 7]), fast,
                 frozenset(road_map.lanes), lane.centerline)
    assert ver.collision_agent[0] == 7
    assert ver.collision_step[0] == int(np.ceil((20.0 - 4.5) / 10.0 / DT_S))
    assert ver.progress_m[0] == pytest.approx(30 * DT_S * 10.0, abs=0.5)
