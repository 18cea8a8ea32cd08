"""The challenge classifier's per-segment feature vector: the scene at t0 only (``CURRENT_STEP``), the
AV's logged route and the map; nothing from the future, nothing from a rollout.

Agents are the valid others at t0, in the AV's frame (x ahead, y left). "Corridor": |y| < 2 m. Constant-
velocity (CV) forecasts move every box at its t0 velocity for ``FORECAST_S`` in 0.5 s steps. Distances are
clipped to ``FAR_M`` and times to ``FAR_S`` where nothing is found. ``FEATURE_NAMES`` lists them in order.
"""

from __future__ import annotations

import functools

import numpy as np

from core.geometry import polyline_arclength, polyline_curvature, project_to_polyline, wrap_angle
from core.maps import load_map
from core.scene import AGENT_CYCLIST, AGENT_PEDESTRIAN, CURRENT_STEP, LIGHT_GREEN, LIGHT_RED, LIGHT_YELLOW, Segment

FAR_M = 100.0
FAR_S = 10.0
CORRIDOR_HALF_M = 2.0
FORECAST_S = (1.0, 3.0, 6.0)
CONFLICT_M = 3.0

FEATURE_NAMES = (
    "av_speed_mps", "av_length_m", "av_width_m", "lane_speed_limit_mps", "speed_over_limit",
    "n_agents_10m", "n_agents_25m", "n_agents_50m", "n_vru_25m", "min_dist_m",
    "lead_gap_m", "lead_speed_mps", "lead_closing_mps", "lead_ttc_s",
    "rear_gap_m", "rear_closing_mps", "rear_ttc_s",
    "n_crossing_30m", "n_oncoming_30m",
    *(f"cv_min_dist_{s:g}s_m" for s in FORECAST_S), *(f"cv_n_conflicts_{s:g}s" for s in FORECAST_S),
    "cv_first_conflict_s",
    "route_turn_20m_rad", "route_turn_50m_rad", "route_max_curv_50m", "route_ahead_m",
    "dist_junction_m", "in_junction", "dist_stop_line_m", "stop_is_light", "stop_is_sign",
    "light_red", "light_yellow", "light_green", "n_alternative_routes",
)


@functools.lru_cache(maxsize=8)
def _map_tables(map_id: str):
    road_map = load_map(map_id)
    by_lane: dict[int, list] = {}
    for sl in road_map.stop_lines:
        for lid, s in zip(sl.lane_ids, sl.lane_s_m, strict=False):
            by_lane.setdefault(int(lid), []).append((float(s), sl))
    return road_map, by_lane


def _agent_features(seg: Segment) -> list[float]:
    t, c, e = seg.agents, CURRENT_STEP, seg.ego_index
    x, y, h, v = (np.asarray(getattr(t, f)[:, c], np.float64) for f in ("x", "y", "heading", "speed"))
    length = np.asarray(t.length[:, c], np.float64)
    others = np.flatnonzero(t.valid[:, c] & (np.arange(t.num_agents) != e))
    ce, se = np.cos(h[e]), np.sin(h[e])
    dx, dy = x[others] - x[e], y[others] - y[e]
    fx, fy = dx * ce + dy * se, -dx * se + dy * ce                       # AV frame
    dist = np.hypot(dx, dy)
    rel_h = np.abs(wrap_angle(h[others] - h[e]))
    v_long = v[others] * np.cos(h[others] - h[e])                       # along the AV's heading
    types = seg.agent_type[others]
    feats = [float((dist < r).sum()) for r in (10.0, 25.0, 50.0)]
    feats.append(float(((dist < 25.0) & np.isin(types, (AGENT_PEDESTRIAN, AGENT_CYCLIST))).sum()))
    feats.append(float(dist.min()) if len(dist) else FAR_M)
    half = 0.5 * (length[others] + length[e])
    for ahead in (True, False):
        sel = (np.abs(fy) < CORRIDOR_HALF_M) & ((fx > 0) if ahead else (fx < 0))
        if sel.any():
            k = np.argmin(np.where(sel, np.abs(fx), np.inf))
            gap = max(float(abs(fx[k]) - half[k]), 0.0)
            closing = float(v[e] - v_long[k]) if ahead else float(v_long[k] - v[e])
            ttc = gap / closing if closing > 1e-3 else FAR_S
            feats += [min(gap, FAR_M)] + ([float(v_long[k])] if ahead else []) + [closing, min(ttc, FAR_S)]
        else:
            feats += [FAR_M] + ([float(v[e])] if ahead else []) + [0.0, FAR_S]
    near = dist < 30.0
    feats.append(float((near & (rel_h > np.pi / 6) & (rel_h < 5 * np.pi / 6)).sum()))
    feats.append(float((near & (rel_h >= 5 * np.pi / 6)).sum()))
    # constant-velocity forecast of every box, 0.5 s steps
    times = np.arange(0.5, max(FORECAST_S) + 1e-9, 0.5)
    ex = x[e] + v[e] * ce * times
    ey = y[e] + v[e] * se * times
    ox = x[others, None] + (v[others] * np.cos(h[others]))[:, None] * times[None]
    oy = y[others, None] + (v[others] * np.sin(h[others]))[:, None] * times[None]
    d = np.hypot(ox - ex[None], oy - ey[None])                          # (N, S)
    mins, counts = [], []
    for horizon in FORECAST_S:
        cols = times <= horizon + 1e-9
        m = d[:, cols].min(axis=1) if len(others) else np.array([])
        mins.append(float(m.min()) if len(m) else FAR_M)
        counts.append(float((m < CONFLICT_M).sum()))
    hit = (d < CONFLICT_M).any(axis=0) if len(others) else np.zeros(len(times), bool)
    first = float(times[np.argmax(hit)]) if hit.any() else FAR_S
    return feats + [min(m, FAR_M) for m in mins] + counts + [first]


def _route_features(seg: Segment) -> tuple[list[float], list[float]]:
    """(speed-limit features, route features)."""
    road_map, stops = _map_tables(seg.map_id)
    c, e = CURRENT_STEP, seg.ego_index
    xy = np.array([[seg.agents.x[e, c], seg.agents.y[e, c]]], np.float64)
    poly = np.asarray(seg.logged_route.polyline, np.float64)
    s0 = float(project_to_polyline(xy, poly)[0][0])
    arc = polyline_arclength(poly)
    ahead_m = float(arc[-1] - s0)
    heads = np.unwrap(np.arctan2(np.diff(poly[:, 1]), np.diff(poly[:, 0])))
    mid = 0.5 * (arc[:-1] + arc[1:])

    def turn(span: float) -> float:
        sel = (mid >= s0) & (mid <= s0 + span)
        return float(abs(heads[sel][-1] - heads[sel][0])) if sel.sum() >= 2 else 0.0

    curv = polyline_curvature(poly)
    sel = (arc >= s0) & (arc <= s0 + 50.0)
    max_curv = float(curv[sel].max()) if sel.any() else 0.0
    # the route's lanes in order: the AV's lane is the nearest one; walk ahead from it
    lanes = [road_map.lanes[int(lid)] for lid in seg.logged_route.lane_ids]
    near = [float(np.min(np.hypot(*(ln.centerline - xy).T))) for ln in lanes]
    k0 = int(np.argmin(near))
    s_on = float(project_to_polyline(xy, lanes[k0].centerline)[0][0])
    in_junction = lanes[k0].is_intersection
    dist_junction = 0.0 if in_junction else FAR_M
    dist_stop, stop_kind, light = FAR_M, "", -1
    run = -s_on
    for k in range(k0, len(lanes)):
        ln = lanes[k]
        if ln.is_intersection and dist_junction == FAR_M:
            dist_junction = max(run, 0.0)
        for s_stop, sl in stops.get(ln.id, ()):
            d = run + s_stop
            if 0.0 <= d < dist_stop:
                dist_stop, stop_kind = d, sl.kind
                hit = np.flatnonzero(seg.light_ids == sl.id)
                light = int(seg.light_states[hit[0], c]) if len(hit) else -1
        run += ln.length_m
        if run > FAR_M:
            break
    limit = float(lanes[k0].speed_limit_mps)
    speed = float(seg.agents.speed[e, c])
    return [limit, speed / limit if limit > 0 else 0.0], [
        turn(20.0), turn(50.0), max_curv, min(ahead_m, FAR_M),
        min(dist_junction, FAR_M), float(in_junction), min(dist_stop, FAR_M),
        float(stop_kind == "traffic_light"), float(stop_kind not in ("", "traffic_light")),
        float(light == LIGHT_RED), float(light == LIGHT_YELLOW), float(light == LIGHT_GREEN),
        float(len(seg.alternative_routes)),
    ]


def segment_features(seg: Segment) -> np.ndarray:
    """``(len(FEATURE_NAMES),)`` float32 for one segment (see the module docstring)."""
    c, e = CURRENT_STEP, seg.ego_index
    t = seg.agents
    ego = [float(t.speed[e, c]), float(t.length[e, c]), float(t.width[e, c])]
    limit_feats, route_feats = _route_features(seg)
    out = np.array(ego + limit_feats + _agent_features(seg) + route_feats, dtype=np.float32)
    if out.shape != (len(FEATURE_NAMES),):
        raise AssertionError(f"{out.shape} features for {len(FEATURE_NAMES)} names")
    return out
