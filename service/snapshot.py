"""Build a /plan request body from a dataset segment: what a client would send at that moment.

Used by the load-test client (``service.loadtest``), ``bench/plan.py`` and ``examples/plan_request.json``.
numpy + core only (no torch, no FastAPI): the body is a plain JSON-able dict.
"""

from __future__ import annotations

import math

import numpy as np

from core.maps.types import RoadMap
from core.scene import AGENT_CYCLIST, AGENT_PEDESTRIAN, CURRENT_STEP, LIGHT_GREEN, LIGHT_RED, LIGHT_YELLOW, Segment

AGENT_TYPE_NAMES = {AGENT_CYCLIST: "cyclist", AGENT_PEDESTRIAN: "pedestrian"}      # anything else: vehicle
LIGHT_STATE_NAMES = {LIGHT_RED: "red", LIGHT_YELLOW: "yellow", LIGHT_GREEN: "green"}  # anything else: unknown


def _round(values: np.ndarray, digits: int) -> list[float]:
    return [round(float(v), digits) for v in values]


def _track(t, row: int, lo: int, hi: int, digits: int) -> dict:
    """Columnar states of one agent over steps [lo, hi); invalid steps carry 0.0 and valid=False (storage
    may hold anything there, the request must be finite)."""
    valid = np.asarray(t.valid[row, lo:hi], dtype=bool)
    out = {}
    for key, field in (("x", "x"), ("y", "y"), ("heading", "heading"), ("speed_mps", "speed")):
        v = np.where(valid, np.asarray(getattr(t, field)[row, lo:hi], dtype=np.float64), 0.0)
        out[key] = _round(np.nan_to_num(v, nan=0.0, posinf=0.0, neginf=0.0), digits)
    out["valid"] = valid.tolist()
    return out


def plan_request_from_segment(segment: Segment, road_map: RoadMap | None = None, step: int = CURRENT_STEP,
                              history_steps: int = 11, num_samples: int = 32, horizon_s: float = 6.0,
                              seed: int = 0, goal: str = "point", include_futures: bool = False,
                              max_agents: int | None = None, return_candidates: str | int = "all",
                              digits: int = 3, ego_history_steps: int | None = None) -> dict:
    """A valid ``POST /plan`` body for ``segment`` at ``step`` (default: the segment's current step).

    * ego: the AV's size and its last ``ego_history_steps`` states (default ``history_steps``; oldest first,
      current last, 1/15 s apart);
    * agents: every other road user valid at ``step`` (nearest first, at most ``max_agents``), with id,
      type, size and history (``valid`` flags where the log has gaps); with ``include_futures`` also their
      logged future over the horizon (the "known future" a client may send; by default the service
      extrapolates at constant velocity, as it would for a real car);
    * traffic_lights: every light of the segment, its state at ``step``;
    * goal: ``"point"``: the end of the logged route's polyline as (x, y); ``"lane"``: its last lane id;
      ``"route"``: its lanes (the service plans along them instead of choosing its own route);
    * options: num_samples, horizon_s, seed, return_candidates.

    ``road_map`` is optional: when given, the goal point is checked to lie on one of its lanes (the
    logged route ends on a lane by construction, so this only catches a segment/map mix-up).
    Coordinates: our right-handed map frame, metres, radians.
    """
    t = segment.agents
    if not 0 <= step < t.num_steps:
        raise ValueError(f"step {step} outside the segment's {t.num_steps} steps")
    if road_map is not None and road_map.map_id != segment.map_id:
        raise ValueError(f"segment is on {segment.map_id}, the map given is {road_map.map_id}")
    lo = max(0, step - history_steps + 1)
    hi = step + 1
    e = segment.ego_index
    if not t.valid[e, step]:
        raise ValueError(f"the AV is not valid at step {step}")
    ego_lo = lo if ego_history_steps is None else max(0, step - ego_history_steps + 1)
    ego = {"length_m": round(float(t.length[e, step]), digits), "width_m": round(float(t.width[e, step]), digits),
           "history": _track(t, e, ego_lo, hi, digits)}

    horizon = round(horizon_s * 15)
    rows = [r for r in range(t.num_agents) if r != e and t.valid[r, step]]
    dist = [math.hypot(float(t.x[r, step] - t.x[e, step]), float(t.y[r, step] - t.y[e, step])) for r in rows]
    rows = [r for _, r in sorted(zip(dist, rows, strict=True))][:max_agents]
    agents = []
    for r in rows:
        agent = {"id": int(segment.agent_ids[r]), "type": AGENT_TYPE_NAMES.get(int(segment.agent_type[r]), "vehicle"),
                 "length_m": round(float(t.length[r, step]), digits), "width_m": round(float(t.width[r, step]), digits),
                 "history": _track(t, r, lo, hi, digits)}
        if include_futures:
            f_hi = min(t.num_steps, step + 1 + horizon)
            if f_hi > step + 1:
                agent["future"] = _track(t, r, step + 1, f_hi, digits)
        agents.append(agent)

    lights = {str(int(i)): LIGHT_STATE_NAMES.get(int(s), "unknown")
              for i, s in zip(segment.light_ids, segment.light_states[:, step], strict=True)}

    route = segment.logged_route
    if goal == "point":
        gx, gy = (float(v) for v in route.polyline[-1])
        if road_map is not None:
            from core.maps.lane_index import LaneIndex

            if not LaneIndex(road_map).on_road(np.array([[gx, gy]]), 0.5)[0]:
                raise ValueError(f"the logged route of {segment.segment_id} ends off the lanes of {road_map.map_id}")
        goal_body: dict = {"x": round(gx, digits), "y": round(gy, digits)}
    elif goal == "lane":
        goal_body = {"lane_id": int(route.lane_ids[-1])}
    elif goal == "route":
        goal_body = {"route_lane_ids": [int(x) for x in route.lane_ids]}
    else:
        raise ValueError(f"goal must be 'point', 'lane' or 'route', got {goal!r}")

    return {
        "map_id": segment.map_id,
        "ego": ego,
        "agents": agents,
        "traffic_lights": lights,
        "goal": goal_body,
        "options": {"num_samples": int(num_samples), "horizon_s": float(horizon_s), "seed": int(seed),
                    "return_candidates": return_candidates},
        "meta": {"segment_id": segment.segment_id, "step": int(step)},
    }
