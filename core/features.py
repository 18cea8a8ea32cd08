"""Model inputs: the five feature groups of the paper, packed into fixed-size, padded, masked arrays.

This module is the only place that decides which agents, roadgraph points, lights and route points enter
the model; training and serving both call it. Everything is expressed in a *scene frame*: the AV's pose at
the packing step (origin at the AV, x along its heading). The model itself moves features into the AV's
current frame at every rollout step, so training and serving cannot disagree on that transformation.

Groups (F = feature width):
* ego (H, 7): AV history, oldest first, current last: [x, y, cos h, sin h, speed, length, width].
* agents (N, H, 7): the N nearest other road users within ``agent_radius_m`` at the packing step, same
  features; with ``agent_corridor_m`` > 0, up to N / 4 of the slots go instead to the road users within that
  distance of the route ahead (as far as the route group reaches, nearest along the route first) that the
  nearest-first rule leaves out, so a car the AV will reach within the horizon is seen from the start (with
  the radius alone, 16 of the 20 collisions the AV caused on 2,000 validation segments were with a car
  not packed at the start, mostly 60-95 m down the route, standing or slow, that the AV then ran into).
* roadgraph (R, 7): [x, y, dx, dy, is_centerline, is_boundary, is_stop_line]; (dx, dy) the unit direction
  of travel (along the boundary for boundaries); coincident bounds of neighbouring lanes once. Which R
  points: with ``roadgraph_corridor_m`` > 0 (the default) half of them are the points nearest the AV
  (points behind it count double distance) and the rest the points nearest the *route ahead* (within the
  corridor, by distance to the route polyline), so the context still covers where the AV will be after
  9 s (a radius alone ran out: 87.5 % of scenes filled 512 points within ~66 m, and by 9 s 30 % of AVs
  had no packed point within 20 m); with 0, the R nearest the AV within the radius (the packing the
  first models were trained with).
* lights (L, 8): [x, y, dx, dy, unknown, red, yellow, green] for the L nearest controlled stop lines.
* route (P, 4): [x, y, dx, dy], P points every ``route_step_m`` along the goal route from the AV onwards.
* signs (G, 4): [x, y, dx, dy] of G stop and yield signs' stop lines, one point per lane, those on the route
  ahead first (``max_signs``; 0, the default of the models trained before them, packs none). Not an
  encoder group: the longitudinal prior's stop-wait-go reads them (``training.lead.sign_scan``), as the
  expert does at those signs.
Every group has a boolean mask of its leading shape: True where real, False where padding.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from core.geometry import interpolate_polyline, polyline_arclength, project_to_polyline
from core.maps.types import RoadMap
from core.scene import CURRENT_STEP, LIGHT_UNKNOWN, Segment

STATE_FEATURES = 7
ROADGRAPH_FEATURES = 7
LIGHT_FEATURES = 8
ROUTE_FEATURES = 4


@dataclass(frozen=True)
class FeatureConfig:
    history: int = 11                  # steps of history including the current one (0.67 s at 15 Hz)
    max_agents: int = 16
    agent_radius_m: float = 60.0
    roadgraph_points: int = 512
    roadgraph_radius_m: float = 80.0
    roadgraph_step_m: float = 3.0
    roadgraph_corridor_m: float = 20.0  # 0: radius only (legacy); > 0: half the points along the route ahead
    corridor_fraction: float = 0.5      # share of the roadgraph points kept for the route corridor
    max_lights: int = 12
    light_radius_m: float = 80.0
    route_points: int = 40
    route_step_m: float = 4.0          # 160 m of route ahead: more than a 9 s horizon at 15 m/s
    max_signs: int = 0                 # stop/yield-sign stop lines within light_radius_m (0: none, legacy)
    agent_corridor_m: float = 0.0      # > 0: up to a quarter of the agent slots for cars this close to the
    #                                    route ahead that the nearest-first rule leaves out (0: legacy)


# What a feature config recorded before a field existed meant: packing made before the route corridor was
# radius-only. Readers of stored configs (run directories, model manifests) fill missing fields from here.
LEGACY_FEATURES = {"roadgraph_corridor_m": 0.0}


def feature_config_from_dict(d: dict) -> FeatureConfig:
    """A stored ``FeatureConfig`` (JSON: lists for tuples, unknown keys ignored, missing ones legacy)."""
    from dataclasses import fields

    known = {f.name for f in fields(FeatureConfig)}
    given: dict[str, Any] = {k: tuple(v) if isinstance(v, list) else v for k, v in d.items() if k in known}
    return FeatureConfig(**{**LEGACY_FEATURES, **given})


@dataclass(frozen=True)
class PackedFeatures:
    """One scene's model inputs (float32 features, bool masks); ``frame`` = (x, y, heading) of the scene
    frame in map coordinates; ``agent_ids`` the ids of the packed agents and ``light_ids`` the stop-line
    ids of the packed lights (-1: padding), so callers can follow them over time."""

    ego: np.ndarray
    ego_mask: np.ndarray
    agents: np.ndarray
    agents_mask: np.ndarray
    agent_ids: np.ndarray
    roadgraph: np.ndarray
    roadgraph_mask: np.ndarray
    lights: np.ndarray
    lights_mask: np.ndarray
    light_ids: np.ndarray
    route: np.ndarray
    route_mask: np.ndarray
    frame: np.ndarray
    signs: np.ndarray
    signs_mask: np.ndarray


def to_frame(xy: np.ndarray, frame: np.ndarray) -> np.ndarray:
    """Map coordinates (..., 2) -> scene frame of ``frame`` = (x0, y0, h0)."""
    c, s = np.cos(frame[2]), np.sin(frame[2])
    d = np.asarray(xy, dtype=np.float64) - frame[:2]
    return np.stack([d[..., 0] * c + d[..., 1] * s, -d[..., 0] * s + d[..., 1] * c], axis=-1)


def from_frame(xy: np.ndarray, frame: np.ndarray) -> np.ndarray:
    """Scene frame (..., 2) -> map coordinates."""
    c, s = np.cos(frame[2]), np.sin(frame[2])
    p = np.asarray(xy, dtype=np.float64)
    return np.stack([frame[0] + p[..., 0] * c - p[..., 1] * s, frame[1] + p[..., 0] * s + p[..., 1] * c], axis=-1)


def _states(x, y, h, v, length, width, frame) -> np.ndarray:
    xy = to_frame(np.stack([x, y], axis=-1), frame)
    dh = h - frame[2]
    return np.stack([xy[..., 0], xy[..., 1], np.cos(dh), np.sin(dh), v, length, width], axis=-1)


class StaticContext:
    """Per-map roadgraph samples (computed once per map): positions, directions and types."""

    def __init__(self, road_map: RoadMap, step_m: float):
        pts, dirs, kinds = [], [], []
        for lane in road_map.lanes.values():
            for kind, line in ((0, lane.centerline), (1, lane.left_bound), (1, lane.right_bound)):
                arc = polyline_arclength(line)
                n = max(2, int(np.ceil(arc[-1] / step_m - 1e-6)) + 1)   # exact multiples: no extra point
                xy, h = interpolate_polyline(line, np.linspace(0.0, arc[-1], n))
                pts.append(xy)
                dirs.append(np.stack([np.cos(h), np.sin(h)], axis=-1))
                kinds.append(np.full(n, kind))
        # Neighbouring lanes' bounds coincide: of boundary points closer than 0.3 m keep the first (by a
        # distance-only rule, so the choice does not depend on the map's orientation).
        xy_all, kind_all = np.concatenate(pts), np.concatenate(kinds)
        bound = np.flatnonzero(kind_all == 1)
        pairs = cKDTree(xy_all[bound]).query_pairs(0.3, output_type="ndarray")
        keep = np.ones(len(xy_all), bool)
        keep[bound[pairs[:, 1]]] = False
        pts, dirs, kinds = [xy_all[keep]], [np.concatenate(dirs)[keep]], [kind_all[keep]]
        for sl in road_map.stop_lines:
            pts.append(np.array([[sl.x, sl.y]]))
            dirs.append(np.array([[np.cos(sl.heading), np.sin(sl.heading)]]))
            kinds.append(np.array([2]))
        self.xy = np.concatenate(pts)
        self.dir = np.concatenate(dirs)
        self.kind = np.concatenate(kinds)
        lights = [s for s in road_map.stop_lines if s.kind == "traffic_light"]
        self.light_ids = np.array([s.id for s in lights], dtype=np.int64)
        self.light_xy = np.array([[s.x, s.y] for s in lights]).reshape(-1, 2)
        self.light_dir = np.array([[np.cos(s.heading), np.sin(s.heading)] for s in lights]).reshape(-1, 2)
        # a sign's stop line once per lane it controls, on that lane's centreline (where the expert stops;
        # the line's own point sits up to 2.3 m off a lane when it spans two)
        sign_xy, sign_h = [np.zeros((0, 2))], [np.zeros(0)]
        for sl in road_map.stop_lines:
            if sl.kind != "traffic_light":
                for lid, ls in zip(sl.lane_ids, sl.lane_s_m, strict=True):
                    xy, h = interpolate_polyline(road_map.lanes[lid].centerline, np.array([ls]))
                    sign_xy.append(xy)
                    sign_h.append(h)
        self.sign_xy = np.concatenate(sign_xy)
        h = np.concatenate(sign_h)
        self.sign_dir = np.stack([np.cos(h), np.sin(h)], axis=-1)


_STATIC: dict[tuple[str, float], StaticContext] = {}


def static_context(road_map: RoadMap, step_m: float) -> StaticContext:
    key = (road_map.map_id, step_m)
    if key not in _STATIC:
        _STATIC[key] = StaticContext(road_map, step_m)
    return _STATIC[key]


def pack(road_map: RoadMap, ego_hist: np.ndarray, others_hist: np.ndarray, others_valid: np.ndarray,
         others_ids: np.ndarray, light_ids: np.ndarray, light_states: np.ndarray, route_polyline: np.ndarray,
         config: FeatureConfig) -> PackedFeatures:
    """Pack one scene from plain arrays (the service's entry).

    ego_hist: (H', 7) map-frame [x, y, heading, speed, length, width, valid] rows, oldest first, current
    last (H' may be shorter than ``config.history``: front-padded). others_hist: (A, H', 6) [x, y, heading,
    speed, length, width] with others_valid (A, H'); others_ids (A,) reported back in ``agent_ids``.
    light_ids (L',) and light_states (L',) LIGHT_* codes at the current step; route_polyline (P', 2).
    """
    H = config.history
    cur = ego_hist[-1]
    frame = np.array([cur[0], cur[1], cur[2]], dtype=np.float64)

    ego = np.zeros((H, STATE_FEATURES), np.float32)
    ego_mask = np.zeros(H, bool)
    eh = ego_hist[-H:]
    k = len(eh)
    ego[H - k:] = _states(eh[:, 0], eh[:, 1], eh[:, 2], eh[:, 3], eh[:, 4], eh[:, 5], frame)
    ego_mask[H - k:] = eh[:, 6] > 0.5
    ego[~ego_mask] = 0.0                  # invalid history rows carry nothing (no NaN into the model)

    agents = np.zeros((config.max_agents, H, STATE_FEATURES), np.float32)
    agents_mask = np.zeros((config.max_agents, H), bool)
    agent_ids = np.full(config.max_agents, -1, np.int64)
    if len(others_hist):
        oh, ov = others_hist[:, -H:], others_valid[:, -H:]
        d = np.where(ov[:, -1], np.hypot(oh[:, -1, 0] - cur[0], oh[:, -1, 1] - cur[1]), np.inf)
        near = np.argsort(d, kind="stable")
        near = near[np.isfinite(d[near]) & (d[near] <= config.agent_radius_m)]
        near = _agent_selection(near, oh[:, -1, :2], ov[:, -1], cur, np.asarray(route_polyline, dtype=np.float64),
                                config)
        k = oh.shape[1]
        for slot, a in enumerate(near):
            agents[slot, H - k:] = _states(oh[a, :, 0], oh[a, :, 1], oh[a, :, 2], oh[a, :, 3], oh[a, :, 4],
                                           oh[a, :, 5], frame)
            agents_mask[slot, H - k:] = ov[a]
            agent_ids[slot] = others_ids[a]
        agents[~agents_mask] = 0.0

    ctx = static_context(road_map, config.roadgraph_step_m)
    roadgraph = np.zeros((config.roadgraph_points, ROADGRAPH_FEATURES), np.float32)
    rg_mask = np.zeros(config.roadgraph_points, bool)
    cand = _roadgraph_selection(ctx, cur, frame, np.asarray(route_polyline, dtype=np.float64), config)
    if len(cand):
        n = len(cand)
        roadgraph[:n, :2] = to_frame(ctx.xy[cand], frame)
        roadgraph[:n, 2:4] = _rotate(ctx.dir[cand], -frame[2])
        roadgraph[np.arange(n), 4 + ctx.kind[cand]] = 1.0
        rg_mask[:n] = True

    lights = np.zeros((config.max_lights, LIGHT_FEATURES), np.float32)
    lights_mask = np.zeros(config.max_lights, bool)
    packed_light_ids = np.full(config.max_lights, -1, np.int64)
    state_of = {int(i): int(s) for i, s in zip(light_ids, light_states, strict=True)}
    if len(ctx.light_ids):
        d = np.hypot(ctx.light_xy[:, 0] - cur[0], ctx.light_xy[:, 1] - cur[1])
        cand = np.flatnonzero(d <= config.light_radius_m)
        cand = cand[_nearest_first(d[cand], to_frame(ctx.light_xy[cand], frame))][: config.max_lights]
        n = len(cand)
        lights[:n, :2] = to_frame(ctx.light_xy[cand], frame)
        lights[:n, 2:4] = _rotate(ctx.light_dir[cand], -frame[2])
        states = np.array([state_of.get(int(i), LIGHT_UNKNOWN) for i in ctx.light_ids[cand]], dtype=np.int64)
        lights[np.arange(n), 4 + states] = 1.0
        lights_mask[:n] = True
        packed_light_ids[:n] = ctx.light_ids[cand]

    route = np.zeros((config.route_points, ROUTE_FEATURES), np.float32)
    route_mask = np.zeros(config.route_points, bool)
    poly = np.asarray(route_polyline, dtype=np.float64)
    if len(poly) >= 2:
        arc = polyline_arclength(poly)
        s0, _ = project_to_polyline(cur[None, :2], poly)
        s = s0[0] + np.arange(config.route_points) * config.route_step_m
        keep = s <= arc[-1]
        xy, h = interpolate_polyline(poly, s[keep])
        n = int(keep.sum())
        route[:n, :2] = to_frame(xy, frame)
        route[:n, 2:4] = _rotate(np.stack([np.cos(h), np.sin(h)], axis=-1), -frame[2])
        route_mask[:n] = True

    signs = np.zeros((config.max_signs, 4), np.float32)
    signs_mask = np.zeros(config.max_signs, bool)
    if config.max_signs and len(ctx.sign_xy):
        cand = _sign_selection(ctx, cur, frame, np.asarray(route_polyline, dtype=np.float64), config)
        signs[:len(cand), :2] = to_frame(ctx.sign_xy[cand], frame)
        signs[:len(cand), 2:4] = _rotate(ctx.sign_dir[cand], -frame[2])
        signs_mask[:len(cand)] = True

    return PackedFeatures(ego, ego_mask, agents, agents_mask, agent_ids, roadgraph, rg_mask, lights, lights_mask,
                          packed_light_ids, route, route_mask, frame, signs, signs_mask)


def pack_segment(segment: Segment, road_map: RoadMap, config: FeatureConfig, step: int = CURRENT_STEP,
                 route_polyline: np.ndarray | None = None) -> PackedFeatures:
    """Pack a dataset segment at ``step`` (training, evaluation)."""
    t = segment.agents
    lo = max(0, step - config.history + 1)
    e = segment.ego_index
    ego_hist = np.stack([t.x[e, lo:step + 1], t.y[e, lo:step + 1], t.heading[e, lo:step + 1],
                         t.speed[e, lo:step + 1], t.length[e, lo:step + 1], t.width[e, lo:step + 1],
                         t.valid[e, lo:step + 1].astype(np.float64)], axis=-1)
    rows = np.flatnonzero(np.arange(t.num_agents) != e)
    others = np.stack([getattr(t, f)[rows, lo:step + 1] for f in ("x", "y", "heading", "speed", "length", "width")],
                      axis=-1)
    route = segment.logged_route.polyline if route_polyline is None else route_polyline
    return pack(road_map, ego_hist.astype(np.float64), others.astype(np.float64), t.valid[rows, lo:step + 1],
                segment.agent_ids[rows], segment.light_ids, segment.light_states[:, step], route, config)


def _roadgraph_selection(ctx: StaticContext, cur: np.ndarray, frame: np.ndarray, route_polyline: np.ndarray,
                         config: FeatureConfig) -> np.ndarray:
    """Indices into ``ctx.xy`` of the packed roadgraph points, in packing order (see the module docstring)."""
    d = np.hypot(ctx.xy[:, 0] - cur[0], ctx.xy[:, 1] - cur[1])
    cand = np.flatnonzero(d <= config.roadgraph_radius_m)
    local = to_frame(ctx.xy[cand], frame)
    # What lies ahead matters more than what is behind: points behind the AV count twice their distance.
    score = np.where(local[:, 0] >= 0, d[cand], 2.0 * d[cand])
    near = cand[_nearest_first(score, local)]
    budget = config.roadgraph_points
    if config.roadgraph_corridor_m <= 0 or len(route_polyline) < 2 or len(near) <= budget:
        return near[:budget]
    # the route ahead of the AV, as far as the route group reaches, sampled every 2 m
    arc = polyline_arclength(route_polyline)
    s0 = float(project_to_polyline(cur[None, :2], route_polyline)[0][0])
    s_end = min(arc[-1], s0 + config.route_points * config.route_step_m)
    ahead, _ = interpolate_polyline(route_polyline, np.arange(s0, s_end + 1e-9, 2.0))
    # only points within reach of the route ahead can be in its corridor (triangle inequality): query those
    reach = float(np.hypot(*(ahead - cur[:2]).T).max()) + config.roadgraph_corridor_m
    within = np.flatnonzero(d <= reach)
    d_route = np.full(len(ctx.xy), np.inf)
    d_route[within], _ = cKDTree(ahead).query(ctx.xy[within], distance_upper_bound=config.roadgraph_corridor_m)
    n_near = budget - round(budget * config.corridor_fraction)
    taken = near[:n_near]
    rest = np.setdiff1d(np.flatnonzero(np.isfinite(d_route)), taken)
    corridor = rest[_nearest_first(d_route[rest], to_frame(ctx.xy[rest], frame))][: budget - n_near]
    fill = near[n_near:]                                       # a short corridor leaves budget: nearest first
    fill = fill[~np.isin(fill, corridor)][: budget - n_near - len(corridor)]
    return np.concatenate([taken, corridor, fill]).astype(np.int64)


def _sign_selection(ctx: StaticContext, cur: np.ndarray, frame: np.ndarray, route_polyline: np.ndarray,
                    config: FeatureConfig) -> np.ndarray:
    """Indices into ``ctx.sign_xy`` of the packed sign lines within ``light_radius_m``: those on the route
    ahead first (within 1.5 m of it, in route order: the ones the AV will meet), then the nearest others
    (Town07 has up to 19 sign lines within 80 m of a lane)."""
    d = np.hypot(ctx.sign_xy[:, 0] - cur[0], ctx.sign_xy[:, 1] - cur[1])
    cand = np.flatnonzero(d <= config.light_radius_m)
    cand = cand[_nearest_first(d[cand], to_frame(ctx.sign_xy[cand], frame))]
    if len(route_polyline) >= 2 and len(cand):
        s_av = float(project_to_polyline(cur[None, :2], route_polyline)[0][0])
        s, off = project_to_polyline(ctx.sign_xy[cand], route_polyline)
        on = (np.abs(off) < 1.5) & (s > s_av - 2.0)
        cand = np.concatenate([cand[on][np.argsort(s[on], kind="stable")], cand[~on]])
    return cand[: config.max_signs]


def _agent_selection(near: np.ndarray, xy: np.ndarray, valid: np.ndarray, cur: np.ndarray,
                     route_polyline: np.ndarray, config: FeatureConfig) -> np.ndarray:
    """The packed agents' rows in slot order: ``near`` (the rows within the radius, nearest first) cut to
    ``max_agents``, or with a corridor, the nearest ``max_agents - k`` of them, then up to k = max_agents // 4
    rows on the route ahead (within ``agent_corridor_m`` of it, from the AV to the route group's reach,
    ordered by arc) not among those, then the next nearest."""
    budget = config.max_agents
    if config.agent_corridor_m <= 0 or len(route_polyline) < 2 or budget < 4:
        return near[:budget]
    arc = polyline_arclength(route_polyline)
    s0 = float(project_to_polyline(cur[None, :2], route_polyline)[0][0])
    rows = np.flatnonzero(valid)
    if not len(rows):
        return near[:budget]
    s, off = project_to_polyline(xy[rows], route_polyline)
    reach = min(arc[-1], s0 + config.route_points * config.route_step_m)
    ahead = (np.abs(off) <= config.agent_corridor_m) & (s > s0) & (s <= reach) & (s < arc[-1] - 1e-6)
    corridor = rows[ahead][np.argsort(s[ahead], kind="stable")]
    first = near[:budget - budget // 4]
    taken = set(first.tolist())
    extra = [r for r in corridor.tolist() if r not in taken][: budget // 4]
    taken.update(extra)
    rest = [r for r in near[len(first):].tolist() if r not in taken]
    return np.array(first.tolist() + extra + rest, dtype=np.int64)[:budget]


def _nearest_first(d: np.ndarray, local_xy: np.ndarray) -> np.ndarray:
    """Order by distance, ties (mirror-symmetric map points) broken by scene-frame position, all rounded
    to a millimetre: the choice must not depend on where the scene sits on the map."""
    r = lambda a: np.round(a, 3)  # noqa: E731
    return np.lexsort((r(local_xy[:, 1]), r(local_xy[:, 0]), r(d)))


def _rotate(v: np.ndarray, angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.stack([v[..., 0] * c - v[..., 1] * s, v[..., 0] * s + v[..., 1] * c], axis=-1)
