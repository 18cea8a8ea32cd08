"""Simulator and scripted-driver behaviour on the synthetic grid (centre intersection at (120, 120);
eastbound lanes at y = 118.25 (inner) and 114.75 (outer), northbound at x = 121.75 / 125.25)."""

import dataclasses

import numpy as np
import pytest
import shapely
from shapely.geometry import Polygon

from core.geometry import box_corners
from core.maps import load_map
from core.scene import DT_S
from core.sim.driver import DriverParams
from core.sim.lights import LightSchedule
from core.sim.scenario import simulator_for_routes
from core.sim.world import LOG

from .conftest import router_for

CAR = np.array([4.5, 1.9])


def params(n, **over):
    base = dict(speed_factor=1.0, headway_s=1.5, min_gap_m=2.5, accel_mps2=1.5, decel_mps2=2.0,
                lat_accel_mps2=2.5, yellow_decel_mps2=3.0)
    base.update(over)
    return DriverParams(**{k: np.full(n, float(v)) for k, v in base.items()})


def no_lights():
    return LightSchedule(dataclasses.replace(load_map("synthetic_grid"), light_controllers=()))


def make_sim(starts_goals, lights=None, speed_fraction=0.7, **param_over):
    router = router_for("synthetic_grid")
    routes = [router.route(start, goal=goal) for start, goal in starts_goals]
    n = len(routes)
    sim = simulator_for_routes(router, routes, params(n, **param_over), lights or no_lights(),
                               np.tile(CAR, (n, 1)), np.full(n, speed_fraction))
    return sim, routes


def overlaps(traj) -> list[tuple[int, int, int]]:
    boxes = traj.boxes()
    hits = []
    for t in range(traj.num_steps):
        polys = [Polygon(box_corners(boxes[a, t])) for a in range(traj.num_agents)]
        tree = shapely.STRtree(polys)
        for i, j in zip(*tree.query(polys, predicate="intersects"), strict=True):
            if i < j:
                hits.append((t, int(i), int(j)))
    return hits


def test_idm_follower_stops_behind_a_stationary_leader_at_its_minimum_gap():
    sim, _ = make_sim([((15.0, 118.25, 0.0), (230.0, 118.25)), ((75.0, 118.25, 0.0), (230.0, 118.25))])
    steps = int(25 / DT_S)
    # agent 1 is a parked car played back from a log
    sim.state.x[1], sim.state.speed[1] = 75.0, 0.0
    log = sim.trajectories()
    reps = {f: np.repeat(getattr(log, f)[:, :1], steps + 1, axis=1) for f in
            ("x", "y", "heading", "speed", "length", "width", "valid")}
    reps["speed"][1] = 0.0
    sim.logs = type(log)(**reps)
    sim.controller[1] = LOG
    sim.run(steps)
    traj = sim.trajectories()
    assert not overlaps(traj)
    gap = (traj.x[1, -1] - CAR[0] / 2) - (traj.x[0, -1] + CAR[0] / 2)
    assert traj.speed[0, -1] < 0.05
    assert 2.5 - 0.3 <= gap <= 2.5 + 1.0, gap          # IDM's s0 = 2.5 m
    assert traj.speed[0].max() > 8.0                   # it did drive up first


def test_red_light_stop_before_the_line():
    road_map = load_map("synthetic_grid")
    lights = LightSchedule(road_map)       # offset 0: east-west approaches are red for the first 23 s
    sim, _ = make_sim([((30.0, 118.25, 0.0), (230.0, 118.25))], lights=lights, speed_fraction=0.9)
    sim.run(int(20 / DT_S))
    traj = sim.trajectories()
    front = traj.x[0] + CAR[0] / 2
    line_x = 120.0 - (2 * 3.5 + 3.0)       # the approach lane ends (stop line) at the junction box
    assert front.max() <= line_x + 0.05
    assert front[-1] >= line_x - 3.0
    assert traj.speed[0, -1] < 0.05
    # and once it turns green (23 s + the 2 s all-red) it goes
    sim.run(int(12 / DT_S))
    assert sim.trajectories().x[0, -1] > 125.0


def test_lane_change_required_by_the_route_completes():
    # outer eastbound lane, goal north: only the inner lane may turn left, so the route changes lanes
    sim, routes = make_sim([((30.0, 114.75, 0.0), (121.75, 180.0))])
    assert routes[0].num_lane_changes >= 1
    sim.run(int(25 / DT_S))
    traj = sim.trajectories()
    before_junction = traj.x[0] < 105.0
    assert abs(traj.y[0, 0] - 114.75) < 0.1
    assert np.any(np.abs(traj.y[0, before_junction] - 118.25) < 0.2)     # reached the inner lane
    assert abs(traj.x[0, -1] - 121.75) < 0.3 and traj.y[0, -1] > 140      # turned left, northbound
    heading_rate = np.abs(np.diff(np.unwrap(traj.heading[0]))) / DT_S
    assert heading_rate.max() < 1.0                                        # smooth, no kinks


def test_crossing_traffic_yields_instead_of_colliding():
    # lights off: two cars reach the centre junction at the same time on crossing paths
    sim, _ = make_sim([((70.0, 118.25, 0.0), (200.0, 118.25)), ((121.75, 70.0, np.pi / 2), (121.75, 200.0))],
                      speed_fraction=0.8)
    sim.run(int(20 / DT_S))
    traj = sim.trajectories()
    assert not overlaps(traj)
    assert min(traj.speed[0].min(), traj.speed[1].min()) < 3.0            # one of them gave way
    assert traj.x[0, -1] > 140 and traj.y[1, -1] > 140                    # and both got through


def test_simulation_is_deterministic_for_a_seed():
    from core.data.episodes import EpisodeConfig, run_episode

    cfg = EpisodeConfig(num_agents=10, num_steps=160, egos_per_window=2)
    a = run_episode("synthetic_grid", 5, cfg)
    b = run_episode("synthetic_grid", 5, cfg)
    c = run_episode("synthetic_grid", 6, cfg)
    assert [s.segment_id for s in a] == [s.segment_id for s in b]
    for sa, sb in zip(a, b, strict=True):
        assert np.array_equal(sa.agents.x, sb.agents.x) and np.array_equal(sa.light_states, sb.light_states)
    assert not np.array_equal(a[0].agents.x, c[0].agents.x)


@pytest.mark.maps
def test_scripted_traffic_on_a_real_town_does_not_collide():
    from core.sim.scenario import ScenarioConfig, spawn_scenario

    router = router_for("carla_Town03")
    sc = spawn_scenario(router, np.random.default_rng(3), ScenarioConfig(num_agents=24))
    sc.sim.run(300)
    traj = sc.sim.trajectories()
    assert overlaps(traj) == []
    assert traj.speed.mean() > 3.0                                         # traffic flows
