"""A small synthetic town for fast tests and examples: a grid of signalised four-way intersections
joined by two-way roads with several lanes per direction, right-hand traffic.

Each approach's outer lane may turn right, its inner lane may turn left, every lane may go straight
(a lane with no legal exit at the grid's corners gets every turn that exists there), so the network
is strongly connected. Lanes are built without links and linked by ``core.maps.topology`` exactly like
the CARLA towns.
"""

from __future__ import annotations

import numpy as np

from core.maps.topology import assign_stop_lines, link_lanes
from core.maps.types import Lane, LightPhase, RoadMap, StopLine, TrafficLightController

_DIRS = {"E": (1.0, 0.0), "N": (0.0, 1.0), "W": (-1.0, 0.0), "S": (0.0, -1.0)}


def offset_polyline(center: np.ndarray, offset_m: float) -> np.ndarray:
    """Shift a polyline sideways by ``offset_m`` (positive = left of its direction)."""
    d = np.gradient(center, axis=0)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    normal = np.stack([-d[:, 1], d[:, 0]], axis=1)
    return center + offset_m * normal


def _lane(lane_id: int, center: np.ndarray, width: float, inter: bool, speed: float) -> Lane:
    return Lane(
        id=lane_id,
        centerline=center,
        left_bound=offset_polyline(center, width / 2),
        right_bound=offset_polyline(center, -width / 2),
        is_intersection=inter,
        speed_limit_mps=speed,
    )


def _bezier(p0, h0, p1, h1, n=16) -> np.ndarray:
    """Cubic Bezier from p0 (heading h0) to p1 (heading h1) with tangent handles a third of the chord."""
    k = np.linalg.norm(p1 - p0) / 3.0
    c0 = p0 + k * np.array([np.cos(h0), np.sin(h0)])
    c1 = p1 - k * np.array([np.cos(h1), np.sin(h1)])
    t = np.linspace(0, 1, n)[:, None]
    return (1 - t) ** 3 * p0 + 3 * (1 - t) ** 2 * t * c0 + 3 * (1 - t) * t**2 * c1 + t**3 * p1


def synthetic_grid_map(
    rows: int = 3,
    cols: int = 3,
    block_m: float = 120.0,
    lanes_per_direction: int = 2,
    lane_width_m: float = 3.5,
    speed_limit_mps: float = 50 / 3.6,
    map_id: str = "synthetic_grid",
) -> RoadMap:
    nl, w = lanes_per_direction, lane_width_m
    half_box = nl * w + 3.0                       # intersection half size: the crossing road plus a margin
    centers = {(r, c): np.array([c * block_m, r * block_m]) for r in range(rows) for c in range(cols)}
    lanes: list[Lane] = []
    next_id = iter(range(1, 10**6))
    # approach[(node, arm)] = lane ids entering node from arm, outer (k=0) to inner; exit likewise.
    approach: dict[tuple, list[int]] = {}
    exits: dict[tuple, list[int]] = {}
    ends: dict[int, tuple[np.ndarray, float]] = {}
    starts: dict[int, tuple[np.ndarray, float]] = {}

    def lateral(k: int) -> float:             # offset to the right of the road axis for lane k
        return (nl - k - 0.5) * w

    for r, c in centers:
        for arm, (dr, dc) in (("E", (0, 1)), ("N", (1, 0))):
            q = (r + dr, c + dc)
            if q not in centers:
                continue
            for a, b, arm_a, arm_b in (((r, c), q, arm, _opp(arm)), (q, (r, c), _opp(arm), arm)):
                pa, pb = centers[a], centers[b]
                u = (pb - pa) / np.linalg.norm(pb - pa)
                right = np.array([u[1], -u[0]])
                heading = float(np.arctan2(u[1], u[0]))
                for k in range(nl):
                    s0 = pa + u * half_box + right * lateral(k)
                    s1 = pb - u * half_box + right * lateral(k)
                    center = np.linspace(s0, s1, 12)
                    lid = next(next_id)
                    lanes.append(_lane(lid, center, w, False, speed_limit_mps))
                    exits.setdefault((a, arm_a), []).append(lid)
                    approach.setdefault((b, arm_b), []).append(lid)
                    starts[lid], ends[lid] = (s0, heading), (s1, heading)

    stop_lines: list[StopLine] = []
    controllers: list[TrafficLightController] = []
    for node in centers:
        ns_lights: list[int] = []
        ew_lights: list[int] = []
        for arm_in in "ENWS":
            if (node, arm_in) not in approach:
                continue
            travel = _opp(arm_in)                   # entering from the east arm means heading west
            options = {"straight": travel, "left": _left_of(travel), "right": _right_of(travel)}
            for k, lid in enumerate(approach[(node, arm_in)]):
                allowed = ["straight"] + (["right"] if k == 0 else []) + (["left"] if k == nl - 1 else [])
                legal = [m for m in allowed if (node, options[m]) in exits]
                fallback = not legal              # keep lane k -> lane k so every exit lane is fed
                if fallback:
                    legal = [m for m in ("straight", "left", "right") if (node, options[m]) in exits]
                p_end, h_end = ends[lid]
                for m in legal:
                    outs = exits[(node, options[m])]
                    if m == "straight" or fallback:
                        target = outs[k]
                    else:
                        target = outs[0] if m == "right" else outs[-1]
                    p_start, h_start = starts[target]
                    if m == "straight":
                        center = np.linspace(p_end, p_start, 8)
                    else:
                        center = _bezier(p_end, h_end, p_start, h_start)
                    lanes.append(_lane(next(next_id), center, w, True, speed_limit_mps))
                light_id = 10_000 + lid
                stop_lines.append(StopLine(light_id, "traffic_light", float(p_end[0]), float(p_end[1]),
                                           h_end, 0.5, w))
                (ns_lights if arm_in in "NS" else ew_lights).append(light_id)
        if ns_lights and ew_lights:
            controllers.append(_two_phase_controller(ns_lights, ew_lights))
    linked = link_lanes(lanes)
    road_map = RoadMap(map_id=map_id, lanes=linked, stop_lines=assign_stop_lines(stop_lines, linked),
                       light_controllers=tuple(controllers), source="synthetic",
                       meta={"rows": rows, "cols": cols, "block_m": block_m, "lanes_per_direction": nl})
    road_map.validate()
    return road_map


def _two_phase_controller(a: list[int], b: list[int]) -> TrafficLightController:
    def phase(d, green=(), yellow=()):
        return LightPhase(d, {i: "green" if i in green else "yellow" if i in yellow else "red" for i in a + b})

    return TrafficLightController(
        (phase(2.0), phase(15.0, green=a), phase(4.0, yellow=a), phase(2.0), phase(15.0, green=b),
         phase(4.0, yellow=b))
    )


def _opp(arm: str) -> str:
    return {"E": "W", "W": "E", "N": "S", "S": "N"}[arm]


def _left_of(travel: str) -> str:
    return {"E": "N", "N": "W", "W": "S", "S": "E"}[travel]


def _right_of(travel: str) -> str:
    return {"E": "S", "S": "W", "W": "N", "N": "E"}[travel]
