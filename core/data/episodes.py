"""Expert demonstrations: run a scripted-traffic episode on a map and cut it into 10 s segments.

Every scripted agent drives the router's lowest-cost route to its own destination, so each one is an
expert; a segment takes one of them as the AV ("expert = scripted driver on CARLA towns"). Other road
users are valid only while within ``observe_radius_m`` of the AV (a sensor range), so "fully observed"
means in range for the whole 10 s. The AV's
logged route is the rest of its route from the segment's current step; the alternatives are every other
route the router gives from there to the same goal (for the Route Generalization test set).
"""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import asdict, dataclass

import numpy as np

from core.errors import PlannerError
from core.geometry import project_to_polyline
from core.routing import AlternativeBounds, LaneGraph, Route, Router
from core.routing.lane_graph import lane_graph_for_map
from core.scene import CURRENT_STEP, SEGMENT_STEPS, AgentTrajectories, RouteRef, Segment
from core.sim.scenario import Scenario, ScenarioConfig, spawn_scenario


@dataclass(frozen=True)
class EpisodeConfig:
    num_agents: int = 24
    num_steps: int = 300                  # 20 s
    window_stride: int = 75               # a new segment every 5 s
    egos_per_window: int = 8              # AVs drawn per window (others stay traffic)
    alternatives: int = 3                 # routes asked of the router per segment (best included)
    alternative_rounds: int = 6           # penalty-method rounds (the router's default is 12)
    observe_radius_m: float | None = 100.0  # others are observed (valid) only this close to the AV
    spawn_radius_m: float | None = 120.0   # traffic spawned around one point: dense enough to interact


@functools.lru_cache(maxsize=8)
def router_for_map(map_id: str) -> Router:
    """One lane graph + router per map per process (landmark preprocessing is the slow part)."""
    return Router(lane_graph_for_map(map_id), cost="time")


def _spawn(map_id: str, seed: int, config: EpisodeConfig) -> tuple[Scenario, np.random.Generator]:
    """The episode's traffic before its first step (routes, driver parameters, lights) and the generator
    in the state the rest of the episode draws from."""
    rng = np.random.default_rng(seed)
    scenario = spawn_scenario(router_for_map(map_id), rng, ScenarioConfig(num_agents=config.num_agents,
                                                                          spawn_radius_m=config.spawn_radius_m),
                              seed=seed)
    return scenario, rng


@functools.lru_cache(maxsize=64)
def _episode_scenario(map_id: str, seed: int, config: EpisodeConfig) -> Scenario:
    return _spawn(map_id, seed, config)[0]


def episode_scenario(segment: Segment) -> Scenario:
    """The scripted traffic a segment was cut from, re-spawned from its map, seed and episode config
    (deterministic): every agent's own route and driver parameters, indexed by ``segment.agent_ids``.
    Read it, do not step it (it is cached; a test set's segments share few episodes)."""
    if "episode" not in segment.meta:
        raise PlannerError(f"segment {segment.segment_id} records no episode config: its traffic cannot be "
                           "re-spawned (a dataset from planner gen-data has one)")
    return _episode_scenario(segment.map_id, int(segment.seed), EpisodeConfig(**segment.meta["episode"]))


def run_episode(map_id: str, seed: int, config: EpisodeConfig) -> list[Segment]:
    scenario, rng = _spawn(map_id, seed, config)
    router = router_for_map(map_id)
    sim = scenario.sim
    sim.run(config.num_steps)
    traj = sim.trajectories()
    lights = sim.light_states()
    run_id = f"{map_id}-s{seed}"
    segments = []
    for t0 in range(0, traj.num_steps - SEGMENT_STEPS + 1, config.window_stride):
        window = traj.steps(t0, t0 + SEGMENT_STEPS)
        fully = window.valid.all(axis=1)
        egos = rng.permutation(np.flatnonzero(fully))[: config.egos_per_window]
        for ego in sorted(egos.tolist()):
            seg = _segment(router, scenario.routes[ego], window, lights[:, t0:t0 + SEGMENT_STEPS], ego,
                           sim.lights.light_ids, run_id, seed, t0, fully, config)
            if seg is not None:
                segments.append(seg)
    return segments


def _segment(router: Router, route: Route, window: AgentTrajectories, light_states, ego: int, light_ids,
             run_id: str, seed: int, t0: int, fully, config: EpisodeConfig) -> Segment | None:
    x, y, h = (float(getattr(window, f)[ego, CURRENT_STEP]) for f in ("x", "y", "heading"))
    logged = remaining_route(router.graph, route, np.array([x, y]))
    if logged is None:
        return None
    alternatives: list[RouteRef] = []
    try:
        found = router.routes((x, y, h), goal_node=int(route.nodes[-1]), alternatives=config.alternatives,
                              bounds=AlternativeBounds(max_iterations=config.alternative_rounds))
    except PlannerError:
        found = []
    logged_sections, _ = router.graph.road_route(logged.lane_ids)
    for r in found:
        if r.sections != logged_sections:
            alternatives.append(RouteRef(np.asarray(r.lane_ids, dtype=np.int64), r.polyline.astype(np.float32)))
    # What the AV perceives: others are valid only within the observation radius at each step; agents
    # never observed in the segment are left out.
    observed = window.valid.copy()
    if config.observe_radius_m is not None:
        d = np.hypot(window.x - window.x[ego], window.y - window.y[ego])
        observed &= d <= config.observe_radius_m
    observed[ego] = window.valid[ego]
    rows = np.flatnonzero(observed.any(axis=1))
    agents = dataclasses.replace(window, valid=observed).rows(rows).as_float32()
    return Segment(
        segment_id=f"{run_id}-t{t0:04d}-a{ego:02d}",
        map_id=router.graph.road_map.map_id,
        run_id=run_id,
        seed=seed,
        start_step=t0,
        agents=agents,
        agent_ids=rows.astype(np.int64),
        agent_type=np.zeros(len(rows), dtype=np.int8),
        fully_observed=np.asarray(agents.valid.all(axis=1)),
        ego_index=int(np.searchsorted(rows, ego)),
        light_ids=np.asarray(light_ids, dtype=np.int64),
        light_states=light_states.astype(np.int8),
        logged_route=logged,
        alternative_routes=tuple(alternatives),
        meta={"episode": asdict(config)},
    )


def remaining_route(graph: LaneGraph, route: Route, xy: np.ndarray) -> RouteRef | None:
    """The part of ``route`` ahead of position ``xy`` (from the waypoint just behind it)."""
    s, d = project_to_polyline(xy[None], route.polyline)
    if abs(d[0]) > 6.0:
        return None
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(route.polyline, axis=0), axis=1))])
    first = max(0, int(np.searchsorted(arc, s[0], side="right")) - 1)
    nodes = route.nodes[first:]
    if len(nodes) < 2:
        return None
    lanes: list[int] = []
    for lid in graph.lane[nodes].tolist():
        if not lanes or lanes[-1] != lid:
            lanes.append(lid)
    return RouteRef(np.asarray(lanes, dtype=np.int64), graph.xy[nodes].astype(np.float32))
