"""The PDM-Closed-style rule planner driving in closed loop (``core.planning.drive``) on the synthetic grid
(centre intersection at (120, 120); eastbound lanes at y = 118.25 (inner) and 114.75 (outer), northbound
at x = 121.75 / 125.25): the same scenes as the scripted driver's tests (``tests/test_sim.py``), judged
with shapely boxes and the closed-loop metrics."""

from __future__ import annotations

import functools

import numpy as np
import pytest
from shapely.geometry import LineString, Point, Polygon

from core.geometry import box_corners
from core.maps import load_map
from core.maps.lane_index import LaneIndex
from core.metrics import evaluate_segment
from core.metrics.lane_query import FastLaneQuery
from core.planning.drive import drive_rule
from core.planning.rule import RuleConfig, centerline, plan
from core.scene import CURRENT_STEP, DT_S, LIGHT_GREEN, SEGMENT_STEPS, AgentTrajectories, RouteRef, Segment
from core.sim.lights import LightSchedule

from .conftest import graph_for, router_for

CAR = (4.5, 1.9)
LINE_X = 120.0 - (2 * 3.5 + 3.0)        # the eastbound approach's stop line at the centre junction


@functools.cache
def lanes() -> FastLaneQuery:
    return FastLaneQuery(LaneIndex(load_map("synthetic_grid")))


def scene(start, goal, speed_mps: float, others=(), red_lights: bool = False) -> tuple[Segment, RouteRef, frozenset]:
    """A segment: the AV at ``start`` (x, y, heading) with ``speed_mps`` (its logged future: standing
    still, unused), ``others`` (x, y, heading, speed) moving at constant velocity, lights all green or
    the map's schedule from t = 0 (east-west red for the first 23 s)."""
    route = router_for("synthetic_grid").route(start, goal=goal)
    t = (np.arange(SEGMENT_STEPS) - CURRENT_STEP) * DT_S
    rows = [(*start, speed_mps, 0.0)] + [(x, y, h, v, v) for x, y, h, v in others]
    x = np.array([[r[0] + r[4] * np.cos(r[2]) * t_ for t_ in t] for r in rows])
    y = np.array([[r[1] + r[4] * np.sin(r[2]) * t_ for t_ in t] for r in rows])
    n = len(rows)
    shape = (n, SEGMENT_STEPS)
    agents = AgentTrajectories(x=x, y=y, heading=np.array([[r[2]] * SEGMENT_STEPS for r in rows]),
                               speed=np.array([[r[3]] * SEGMENT_STEPS for r in rows]),
                               length=np.full(shape, CAR[0]), width=np.full(shape, CAR[1]),
                               valid=np.ones(shape, bool))
    schedule = LightSchedule(load_map("synthetic_grid"))
    states = (np.stack([schedule.states(max(0.0, tt)) for tt in t], axis=1) if red_lights
              else np.full((len(schedule.light_ids), SEGMENT_STEPS), LIGHT_GREEN, np.int8))
    ref = RouteRef(np.array(route.lane_ids, np.int64), route.polyline.astype(np.float32))
    seg = Segment("test", "synthetic_grid", "run", 0, 0, agents, np.arange(n, dtype=np.int64), np.zeros(n, np.int8),
                  np.ones(n, bool), 0, schedule.light_ids, states, ref)
    seg.validate()
    return seg, ref, route.road_lanes


def drive(seg: Segment, ref: RouteRef, road_lanes: frozenset) -> AgentTrajectories:
    out = drive_rule(seg, ref, load_map("synthetic_grid"), road_lanes, lanes())
    return out.agents.steps(CURRENT_STEP, SEGMENT_STEPS)


def shapely_overlaps(traj: AgentTrajectories) -> list[tuple[int, int]]:
    boxes = traj.boxes()
    return [(t, a) for t in range(traj.num_steps) for a in range(1, traj.num_agents)
            if Polygon(box_corners(boxes[0, t])).intersects(Polygon(box_corners(boxes[a, t])))]


def test_stops_behind_a_stopped_car():
    seg, ref, road = scene((15.0, 118.25, 0.0), (230.0, 118.25), 10.0, others=[(75.0, 118.25, 0.0, 0.0)])
    traj = drive(seg, ref, road)
    assert not shapely_overlaps(traj)
    gap = (75.0 - CAR[0] / 2) - (traj.x[0, -1] + CAR[0] / 2)
    assert traj.speed[0, -1] < 0.5 and traj.speed[0].max() > 9.0     # drove up; IDM closes the last metre slowly
    assert 1.0 <= gap <= 5.0, gap                      # IDM's s0 = 2 m
    assert np.all(np.abs(traj.y[0] - 118.25) < 0.3)    # stayed in its lane behind it


def test_follows_a_moving_car_without_hitting_it():
    seg, ref, road = scene((15.0, 118.25, 0.0), (230.0, 118.25), 12.0, others=[(40.0, 118.25, 0.0, 6.0)])
    traj = drive(seg, ref, road)
    assert not shapely_overlaps(traj)
    assert traj.x[0, -1] > 15.0 + 6.0 * 9.0 - 30.0     # it kept driving behind the slower car


@pytest.mark.parametrize("red", [True, False])
def test_stops_for_a_red_light_and_goes_on_green(red: bool):
    seg, ref, road = scene((60.0, 118.25, 0.0), (230.0, 118.25), 8.0, red_lights=red)
    traj = drive(seg, ref, road)
    front = traj.x[0] + CAR[0] / 2
    if red:          # the scripted driver's own test: stops before the line, at most 3 m short of it
        assert front.max() <= LINE_X + 0.05
        assert front[-1] >= LINE_X - 3.0
        assert traj.speed[0, -1] < 0.5        # IDM closes the last metre slowly
    else:
        assert traj.x[0, -1] > 125.0


def test_keeps_its_lane_through_a_right_turn():
    # eastbound outer lane, turning right (south) at the centre junction
    seg, ref, road = scene((60.0, 114.75, 0.0), (114.75, 30.0), 8.0)
    traj = drive(seg, ref, road)
    rows = evaluate_segment(drive_rule(seg, ref, load_map("synthetic_grid"), road, lanes()), seg,
                            graph_for("synthetic_grid"), LaneIndex(load_map("synthetic_grid")), route=ref)
    assert not rows["offroad"] and not rows["route_failure"]
    line = LineString(centerline(np.asarray(ref.polyline, float)).xy)
    dev = [line.distance(Point(px, py)) for px, py in zip(traj.x[0], traj.y[0], strict=True)]
    assert max(dev) < 0.6, max(dev)                     # on its lane's centre through the curve
    assert abs(np.cos(traj.heading[0, -1])) < 0.2 and np.sin(traj.heading[0, -1]) < -0.9  # southbound


def test_changes_lanes_when_the_route_needs_it():
    # outer eastbound lane, goal north: only the inner lane may turn left, so the route changes lanes
    seg, ref, road = scene((30.0, 114.75, 0.0), (121.75, 180.0), 10.0)
    route = router_for("synthetic_grid").route((30.0, 114.75, 0.0), goal=(121.75, 180.0))
    assert route.num_lane_changes >= 1
    traj = drive(seg, ref, road)
    before = traj.x[0] < 105.0
    assert np.any(np.abs(traj.y[0, before] - 118.25) < 0.3)    # in the inner lane before the junction
    assert np.sin(traj.heading[0, -1]) > 0.3                     # turning left, north (9 s is not enough
    assert not shapely_overlaps(traj)                            # to finish the turn)
    rows = evaluate_segment(drive_rule(seg, ref, load_map("synthetic_grid"), road, lanes()), seg,
                            graph_for("synthetic_grid"), LaneIndex(load_map("synthetic_grid")), route=ref)
    assert rows["success"]


def test_the_plan_starts_at_the_av_and_the_best_is_valid():
    _, ref, road = scene((15.0, 118.25, 0.0), (230.0, 118.25), 10.0)
    line = centerline(np.asarray(ref.polyline, float))
    pose = np.array([15.0, 118.25, 0.0])
    empty = np.zeros((0, 61, 5))
    rp = plan(pose, 10.0, *CAR, line, np.asarray(ref.polyline, float), 13.9, empty, np.zeros((0, 61), bool),
              np.zeros((0, 61)), np.zeros(0, np.int64), np.zeros(0), lanes(), road, 60)
    cfg = RuleConfig()
    assert rp.proposals.poses.shape == (len(cfg.speed_fractions) * len(cfg.lateral_offsets_m), 61, 3)
    np.testing.assert_allclose(rp.proposals.poses[:, 0], np.tile(pose, (15, 1)))
    assert rp.verification.valid[rp.best]
    assert rp.proposals.offset_m[rp.best] == 0.0 and rp.proposals.fraction[rp.best] == 1.0
