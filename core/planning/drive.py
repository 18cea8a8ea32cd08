"""The rule planner driving the AV in closed loop over a segment (``planner eval --policy rule``).

Every ``replan_steps`` (3: 5 Hz) the planner sees what a car would: its own pose and speed, the other
agents' current states (each predicted at constant velocity and heading over the horizon, as PDM-Closed
forecasts) and the lights' current states; the AV then follows the chosen proposal (a kinematically
simulated trajectory) until the next replan. Other agents stay on their log (the paper's Table 1
setting) or, with a ``ReactiveAgents`` world, some of them react to the AV; nothing of their future is shown to
the planner.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from core.geometry import interpolate_polyline, project_to_polyline
from core.maps.types import RoadMap
from core.metrics.lane_query import FastLaneQuery
from core.planning.rule import DEFAULT_CONFIG, Centerline, RuleConfig, RulePlan, centerline, plan, stop_lines_to_obey
from core.routing.router import Route
from core.scene import CURRENT_STEP, DT_S, LIGHT_UNKNOWN, RouteRef, Segment
from core.sim.reactive import ReactiveAgents

REPLAN_STEPS = 3               # 5 Hz
HORIZON_STEPS = 60             # 4 s, PDM-Closed's proposal horizon
WINDOW_BEHIND_M = 10.0
WINDOW_AHEAD_M = 80.0


@dataclass(frozen=True)
class RouteContext:
    """What the planner keeps for one route: the centerline, the road-route lanes, the speed limit (the
    lowest of the route's lanes), the route's traffic-light stop lines (xy (N, 2), light ids (N,))."""

    line: Centerline
    polyline: np.ndarray
    road_lanes: frozenset[int]
    speed_limit_mps: float
    stops_xy: np.ndarray
    stop_light: np.ndarray


def route_context(road_map: RoadMap, road_lanes: frozenset[int], route: RouteRef | Route,
                  cfg: RuleConfig = DEFAULT_CONFIG) -> RouteContext:
    lanes = {int(i) for i in route.lane_ids}
    limit = min(road_map.lanes[i].speed_limit_mps for i in lanes if i in road_map.lanes)
    pts, ids_ = [], []
    for sl in road_map.stop_lines:        # where each light stops traffic on a route lane: on its centerline
        if sl.kind != "traffic_light":
            continue
        for lid, lane_s in zip(sl.lane_ids, sl.lane_s_m, strict=True):
            if lid in lanes and lid in road_map.lanes:
                at, _ = interpolate_polyline(road_map.lanes[lid].centerline, np.array([lane_s]))
                pts.append(at[0])
                ids_.append(sl.id)
    xy = np.array(pts, dtype=np.float64).reshape(-1, 2)
    ids = np.array(ids_, dtype=np.int64)
    poly = np.asarray(route.polyline, dtype=np.float64)
    return RouteContext(centerline(poly, cfg), poly, road_lanes, float(limit), xy, ids)


def constant_velocity(x: np.ndarray, y: np.ndarray, heading: np.ndarray, speed: np.ndarray, length: np.ndarray,
                      width: np.ndarray, horizon: int, dt_s: float = DT_S) -> tuple[np.ndarray, np.ndarray]:
    """Boxes (A, T + 1, 5) and speeds (A, T + 1) of agents (A,) held at their heading and speed; index 0 = now."""
    t = np.arange(horizon + 1) * dt_s
    bx = x[:, None] + (speed * np.cos(heading))[:, None] * t
    by = y[:, None] + (speed * np.sin(heading))[:, None] * t
    shape = bx.shape
    boxes = np.stack([bx, by, np.broadcast_to(length[:, None], shape), np.broadcast_to(width[:, None], shape),
                      np.broadcast_to(heading[:, None], shape)], axis=-1)
    return boxes, np.broadcast_to(speed[:, None], shape).copy()


def plan_step(ctx: RouteContext, pose: np.ndarray, speed_mps: float, length_m: float, width_m: float,
              agent_boxes: np.ndarray, agent_valid: np.ndarray, agent_speed_mps: np.ndarray, agent_ids: np.ndarray,
              light_states: dict[int, int], lanes: FastLaneQuery, horizon: int, cfg: RuleConfig = DEFAULT_CONFIG,
              collision_rule: str = "at_fault") -> RulePlan:
    """One replanning instant, as ``planner eval --policy rule`` and ``POST /plan`` (``options.planner`` rule
    or hybrid) both run it: the route's centerline windowed around the AV, the light stop lines to obey
    (``light_states``: stop-line id -> LIGHT_* code now; missing: unknown), the proposals verified against
    the agents' forecast ``agent_boxes`` (A, T + 1, 5), valid and speeds (A, T + 1), index 0 = now."""
    speed = max(0.0, float(speed_mps))
    (s_av,), _ = project_to_polyline(np.asarray(pose, float)[None, :2], ctx.line.xy)
    line = ctx.line.window(s_av - WINDOW_BEHIND_M, s_av + WINDOW_AHEAD_M + speed * horizon * DT_S)
    state = np.array([light_states.get(int(i), LIGHT_UNKNOWN) for i in ctx.stop_light.tolist()], dtype=np.int64)
    stops = stop_lines_to_obey(line, pose, speed, length_m, ctx.stops_xy, state, cfg)
    return plan(pose, speed, length_m, width_m, line, ctx.polyline, ctx.speed_limit_mps, agent_boxes, agent_valid,
                agent_speed_mps, agent_ids, stops, lanes, ctx.road_lanes, horizon, cfg, collision_rule=collision_rule)


def drive_rule(segment: Segment, route: RouteRef, road_map: RoadMap, road_lanes: frozenset[int],
               lanes: FastLaneQuery, cfg: RuleConfig = DEFAULT_CONFIG, replan_steps: int = REPLAN_STEPS,
               horizon: int = HORIZON_STEPS, collision_rule: str = "at_fault",
               world: ReactiveAgents | None = None) -> Segment:
    """The segment with the AV's future replaced by the rule planner's closed-loop drive; with a ``world``
    (reactive agents) the other agents move in it, reacting to each executed AV step, and the planner
    sees them where they are."""
    ctx = route_context(road_map, road_lanes, route, cfg)
    tr = segment.agents
    e, n_steps = segment.ego_index, tr.num_steps
    x, y, h, v = (np.array(getattr(tr, f), dtype=np.float64) for f in ("x", "y", "heading", "speed"))
    length, width = float(tr.length[e, CURRENT_STEP]), float(tr.width[e, CURRENT_STEP])
    others = np.flatnonzero(np.arange(tr.num_agents) != e)
    t = CURRENT_STEP
    while t < n_steps - 1:
        pose = np.array([x[e, t], y[e, t], h[e, t]])
        rows = others[tr.valid[others, t]]
        boxes, speeds = constant_velocity(x[rows, t], y[rows, t], h[rows, t], np.maximum(v[rows, t], 0.0),
                                          tr.length[rows, t].astype(np.float64), tr.width[rows, t].astype(np.float64),
                                          horizon)
        lights = {int(i): int(segment.light_states[r, t]) for r, i in enumerate(segment.light_ids.tolist())}
        rp = plan_step(ctx, pose, float(v[e, t]), length, width, boxes, np.ones(boxes.shape[:2], bool), speeds,
                       segment.agent_ids[rows], lights, lanes, horizon, cfg, collision_rule)
        k = min(replan_steps, n_steps - 1 - t)
        best = rp.best
        x[e, t + 1:t + 1 + k] = rp.proposals.poses[best, 1:k + 1, 0]
        y[e, t + 1:t + 1 + k] = rp.proposals.poses[best, 1:k + 1, 1]
        h[e, t + 1:t + 1 + k] = rp.proposals.poses[best, 1:k + 1, 2]
        v[e, t + 1:t + 1 + k] = rp.proposals.speed_mps[best, 1:k + 1]
        if world is not None:
            for j in range(t + 1, t + 1 + k):
                world.step(x[e, j], y[e, j], h[e, j], v[e, j])
                now = world.states(j)
                x[others, j], y[others, j] = now.x[others], now.y[others]
                h[others, j], v[others, j] = now.heading[others], now.speed[others]
        t += k
    agents = dataclasses.replace(tr, x=x, y=y, heading=h, speed=v)
    return dataclasses.replace(segment, agents=agents)
