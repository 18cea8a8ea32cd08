"""Scenarios: spawn scripted traffic with routes on a map and build a Simulator for it.

Every agent gets a start on a non-junction lane (spawns kept apart; optionally all within a radius of one
random point, for dense local traffic), a destination 250-700 m of route away, the router's lowest-cost
route, and driver parameters drawn per agent.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from core.errors import NoRouteError
from core.routing.router import Route, Router
from core.sim.driver import DriverParams
from core.sim.lights import LightSchedule
from core.sim.paths import AgentPath, path_from_nodes
from core.sim.world import SCRIPTED, AgentState, Simulator

VEHICLE_SIZES = np.array([[4.5, 1.9], [4.2, 1.8], [4.9, 2.0], [5.3, 2.1], [3.9, 1.7]])  # length, width [m]


@dataclass(frozen=True)
class ScenarioConfig:
    num_agents: int = 24
    min_spawn_gap_m: float = 14.0
    min_route_m: float = 250.0
    max_route_m: float = 700.0
    spawn_radius_m: float | None = None   # spawn everyone within this radius of a random point (dense traffic)


@dataclass
class Scenario:
    sim: Simulator
    routes: list[Route]
    goals: np.ndarray            # (A, 2)
    seed: int


def spawn_scenario(router: Router, rng: np.random.Generator, config: ScenarioConfig, seed: int = 0) -> Scenario:
    g = router.graph
    lanes = g.road_map.lanes
    candidates = np.flatnonzero([not lanes[int(l)].is_intersection for l in g.lane])
    if config.spawn_radius_m is not None:
        centre = g.xy[rng.choice(candidates)]
        candidates = candidates[np.linalg.norm(g.xy[candidates] - centre, axis=1) <= config.spawn_radius_m]
    rng.shuffle(candidates)
    chosen: list[int] = []
    routes: list[Route] = []
    goals = []
    for start in candidates:
        if len(chosen) >= config.num_agents:
            break
        if chosen and np.min(np.linalg.norm(g.xy[chosen] - g.xy[start], axis=1)) < config.min_spawn_gap_m:
            continue
        route = _random_route(router, int(start), rng, config)
        if route is None:
            continue
        chosen.append(int(start))
        routes.append(route)
        goals.append(route.polyline[-1])
    n = len(chosen)
    params = DriverParams.sample(n, rng)
    sizes = VEHICLE_SIZES[rng.integers(0, len(VEHICLE_SIZES), n)]
    start_fraction = rng.uniform(0.4, 0.9, n)
    sim = simulator_for_routes(router, routes, params, LightSchedule.random(g.road_map, rng), sizes, start_fraction)
    return Scenario(sim=sim, routes=routes, goals=np.array(goals), seed=seed)


def simulator_for_routes(router: Router, routes: list[Route], params: DriverParams, lights: LightSchedule,
                         sizes: np.ndarray, start_speed_fraction: np.ndarray) -> Simulator:
    """Scripted agents, one per route, starting at each route's first waypoint at a fraction of their
    desired speed. sizes: (A, 2) length, width [m]."""
    g = router.graph
    lanes = g.road_map.lanes
    n = len(routes)
    built = [path_from_nodes(g, r.nodes) for r in routes]
    limit_arrays = [np.array([lanes[int(l)].speed_limit_mps for l in p.lane]) for p in built]
    xy = np.array([p.xy[0] for p in built]).reshape(n, 2)
    heading = np.array([p.heading[0] for p in built])
    speed = np.array([params.speed_factor[k] * limit_arrays[k][0] for k in range(n)]) * start_speed_fraction
    paths: list[AgentPath | None] = list(built)
    limits: list[np.ndarray | None] = list(limit_arrays)
    state = AgentState(x=xy[:, 0].copy(), y=xy[:, 1].copy(), heading=heading, speed=speed,
                       length=sizes[:, 0].astype(float), width=sizes[:, 1].astype(float),
                       valid=np.ones(n, dtype=bool))
    return Simulator(state, np.full(n, SCRIPTED), paths, params, lights, limits)


def _random_route(router: Router, start: int, rng: np.random.Generator, config: ScenarioConfig) -> Route | None:
    g = router.graph
    d = np.linalg.norm(g.xy - g.xy[start], axis=1)
    far = np.flatnonzero((d > config.min_route_m * 0.6) & (d < config.max_route_m))
    for _ in range(4):
        if len(far) == 0:
            return None
        goal = int(rng.choice(far))
        try:
            # the nearest waypoint of every lane near the destination, the cheapest taken: how the
            # datasets were generated (kept so gen-data reproduces them), not the user goal semantics
            route = router.routes((*g.xy[start], g.heading[start]), goal_nodes=g.match_goal(*g.xy[goal]))[0]
        except NoRouteError:
            continue
        if config.min_route_m <= route.length_m <= config.max_route_m * 1.5:
            return route
    return None
