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
from core.planning.rule import DEFAULT_CONFIG, Centerline, RuleConfig, centerline, plan, stop_lines_to_obey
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


def route_context(road_map: RoadMap, road_lanes: frozenset[int], route: RouteRef,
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
    light_row = {int(i): r for r, i in enumerate(segment.light_ids.tolist())}
    t = CURRENT_STEP
    while t < n_steps - 1:
        pose = np.array([x[e, t], y[e, t], h[e, t]])
        speed = max(0.0, float(v[e, t]))
        (s_av,), _ = project_to_polyline(pose[None, :2], ctx.line.xy)
        line = ctx.line.window(s_av - WINDOW_BEHIND_M, s_av + WINDOW_AHEAD_M + speed * horizon * DT_S)
        rows = others[tr.valid[others, t]]
        boxes, speeds = constant_velocity(x[rows, t], y[rows, t], h[rows, t], np.maximum(v[rows, t], 0.0),
                                          tr.length[rows, t].astype(np.float64), tr.width[rows, t].astype(np.float64),
                                          horizon)
        state = np.array([segment.light_states[light_row[i], t] if i in light_row else LIGHT_UNKNOWN
                          for i in ctx.stop_light.tolist()], dtype=np.int64)
        stops = stop_lines_to_obey(line, pose, speed, length, ctx.stops_xy, state, cfg)
        rp = plan(pose, speed, length, width, line, ctx.polyline, ctx.speed_limit_mps, boxes,
                  np.ones(boxes.shape[:2], bool), speeds, segment.agent_ids[rows], stops, lanes, ctx.road_lanes,
                  horizon, cfg, collision_rule=collision_rule)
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
