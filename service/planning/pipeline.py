"""The /plan pipeline: route -> pack -> roll the policy out -> verify -> rank -> (fallback) -> response.

``options.planner``: ``learned`` samples the policy; ``rule`` runs the PDM-Closed-style rule planner
(``core.planning.drive.plan_step``); ``hybrid`` does both and ranks the samples and the proposals together
(``core.planning.rank.hybrid_scores``). Every candidate says its ``source``.

Each stage is timed (``timing_ms``). Errors a client can cause are ``core.errors.PlannerError``s
(``OffMapError``: the AV or the goal is not on the map or the AV faces against traffic; ``NoRouteError``:
the goal cannot be reached, with the reason; ``PlanRequestError``: anything else about the request), which
the HTTP layer answers with 422.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from core.errors import PlannerError
from core.features import PackedFeatures, from_frame, pack
from core.maps.lane_index import LaneIndex
from core.maps.types import RoadMap
from core.metrics.lane_query import FastLaneQuery
from core.planning import fallback as fallback_mod
from core.planning import rank as rank_mod
from core.planning.drive import plan_step, route_context
from core.planning.rule import RulePlan
from core.planning.sign_memory import cleared_lines
from core.planning.verify import NO_FAILURE, Verification, concat, has_length, verify
from core.routing import LaneGraph, Route, Router
from core.scene import DT_S
from export.runtime import RolloutRequest
from service.api.schemas import Goal, GoalLane, GoalRoute, PlanRequest
from service.planning.scene import SceneArrays, agent_boxes, agent_futures, light_one_hot, model_futures, scene_arrays

DIGITS = 3                       # mm, mrad in responses


class PlanRequestError(PlannerError):
    code = "invalid_request"


@dataclass
class MapBundle:
    """Everything the service keeps per map, built once at start-up."""

    road_map: RoadMap
    graph: LaneGraph
    router: Router
    lanes: FastLaneQuery

    @classmethod
    def build(cls, road_map: RoadMap) -> MapBundle:
        graph = LaneGraph(road_map)
        index = LaneIndex(road_map)             # one index per map: the router's road-route tests and ours
        router = Router(graph, lane_index=index)
        bundle = cls(road_map, graph, router, FastLaneQuery(index))
        bundle.warm_up()
        return bundle

    def warm_up(self) -> None:
        """Compile the router's numba kernels and build the verification's exact lane grid now, not in the
        first request."""
        self.lanes.exact_grid()
        node = int(self.graph.num_nodes // 2)
        pose = (float(self.graph.xy[node, 0]), float(self.graph.xy[node, 1]), float(self.graph.heading[node]))
        try:
            self.router.routes(pose, goal_node=min(node + 1, self.graph.num_nodes - 1), alternatives=2)
        except PlannerError:
            pass


@dataclass
class Timer:
    ms: dict[str, float] = field(default_factory=dict)

    @contextmanager
    def stage(self, name: str) -> Iterator[None]:
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.ms[name] = self.ms.get(name, 0.0) + 1e3 * (time.perf_counter() - t0)


def routes_for(router: Router, pose: tuple[float, float, float], goal: Goal, alternatives: int) -> list[Route]:
    """The best route and up to ``alternatives - 1`` alternatives from the pose to the goal; a given route
    (``GoalRoute``) is the one route, never an alternative to others."""
    if isinstance(goal, GoalRoute):
        return [router.route_along(pose, goal.route_lane_ids)]
    if isinstance(goal, GoalLane):
        return router.routes(pose, goal_lane=int(goal.lane_id), alternatives=alternatives)
    return router.routes(pose, goal=(float(goal.x), float(goal.y)), alternatives=alternatives,
                         goal_heading=None if goal.heading is None else float(goal.heading))


def route_dict(route: Route) -> dict:
    return route.to_dict()


def _check_dict(step: int, dt_s: float) -> dict:
    return {"ok": step == NO_FAILURE, "first_failure_s": None if step == NO_FAILURE else round(step * dt_s, 4)}


@dataclass(frozen=True)
class Pool:
    """Candidates of one request in one set: poses (N, T + 1, 3), their verification, log-prob sums (N,)
    (NaN: none), score (N,), source and index within it per candidate; ``order``: best first."""

    poses: np.ndarray
    ver: Verification
    log_prob_sum: np.ndarray
    score: np.ndarray
    source: list[str]
    index: list[int | None]
    order: np.ndarray


def _candidate_dicts(pool: Pool, keep: np.ndarray, t_s: list[float], rank_offset: int) -> list[dict]:
    out = []
    ver, poses = pool.ver, pool.poses
    xs, ys = np.round(poses[..., 0], DIGITS), np.round(poses[..., 1], DIGITS)
    hs, vs = np.round(poses[..., 2], DIGITS + 1), np.round(ver.speed_mps, DIGITS)
    valid = ver.valid
    for r, i in enumerate(keep.tolist()):
        lp = float(pool.log_prob_sum[i])
        out.append({
            "rank": rank_offset + r,
            "sample_index": pool.index[i],
            "source": pool.source[i],
            "fallback": pool.source[i] == "fallback",
            "trajectory": {"t_s": t_s, "x": xs[i].tolist(), "y": ys[i].tolist(), "heading": hs[i].tolist(),
                           "speed_mps": vs[i].tolist()},
            "log_prob": None if np.isnan(lp) else round(lp, 4),
            "checks": {
                "collision": {**_check_dict(int(ver.at_fault_step[i]), DT_S),
                              "agent_id": None if ver.at_fault_agent[i] < 0 else int(ver.at_fault_agent[i]),
                              "any_first_failure_s": _check_dict(int(ver.collision_step[i]), DT_S)["first_failure_s"],
                              "any_agent_id": None if ver.collision_agent[i] < 0 else int(ver.collision_agent[i])},
                "offroad": _check_dict(int(ver.offroad_step[i]), DT_S),
                "route": _check_dict(int(ver.route_step[i]), DT_S),
                "kinematics": {**_check_dict(int(ver.kinematics_step[i]), DT_S), "reason": ver.kinematics_reason[i],
                               "max_accel_mps2": round(float(ver.max_accel_mps2[i]), 3),
                               "max_decel_mps2": round(float(ver.max_decel_mps2[i]), 3),
                               "max_lateral_accel_mps2": round(float(ver.max_lateral_accel_mps2[i]), 3),
                               "max_curvature_1pm": round(float(ver.max_curvature_1pm[i]), 4)},
                "progress_m": round(float(ver.progress_m[i]), 3),
                "accel_rms_mps2": round(float(ver.accel_rms_mps2[i]), 3),
                "jerk_rms_mps3": round(float(ver.jerk_rms_mps3[i]), 3),
            },
            "valid": bool(valid[i]),
            "score": round(float(pool.score[i]), 4),
        })
    return out


def rule_plan(scene: SceneArrays, route: Route, bundle: MapBundle, fut_states: np.ndarray, fut_valid: np.ndarray,
              boxes: np.ndarray, length_m: float, width_m: float, horizon: int) -> RulePlan | None:
    """The rule planner's proposals for a request (``core.planning.drive.plan_step``, as in ``planner eval
    --policy rule``), against the same agent futures as the samples: the current states prepended. None
    when the route has no length to follow (the AV is at its goal): no proposals."""
    if not has_length(np.asarray(route.polyline, dtype=np.float64)):
        return None
    ctx = route_context(bundle.road_map, route.road_lanes, route)
    now = scene.others_hist[:, -1]                                           # (A, 6) [x, y, h, v, l, w]
    now_boxes = np.stack([now[:, 0], now[:, 1], now[:, 4], now[:, 5], now[:, 2]], axis=-1)[:, None]
    all_boxes = np.concatenate([now_boxes, boxes], axis=1)                   # (A, T + 1, 5)
    valid = np.concatenate([scene.others_valid[:, -1:], fut_valid], axis=1)
    speeds = np.concatenate([now[:, None, 3], fut_states[..., 3]], axis=1)
    lights = {int(i): int(c) for i, c in zip(scene.light_ids.tolist(), scene.light_states.tolist(), strict=True)}
    cur = scene.ego_hist[-1]
    return plan_step(ctx, cur[:3], float(cur[3]), length_m, width_m, all_boxes, valid, speeds, scene.others_ids,
                     lights, bundle.lanes, horizon)


def without_cleared_signs(packed: PackedFeatures, ego_hist: np.ndarray, route_polyline: np.ndarray) -> PackedFeatures:
    """``packed`` with the sign lines the AV's history shows it has stopped at and cleared left out
    (``core.planning.sign_memory``: the memory a stateless request cannot carry)."""
    if not packed.signs_mask.any():
        return packed
    idx = np.flatnonzero(packed.signs_mask)
    xy = from_frame(packed.signs[idx, :2].astype(np.float64), packed.frame)
    c, s = np.cos(packed.frame[2]), np.sin(packed.frame[2])
    d = packed.signs[idx, 2:4].astype(np.float64)
    dirs = np.stack([c * d[:, 0] - s * d[:, 1], s * d[:, 0] + c * d[:, 1]], -1)
    done = cleared_lines(ego_hist, xy, dirs, np.asarray(route_polyline, np.float64))
    if not done.any():
        return packed
    mask = packed.signs_mask.copy()
    mask[idx[done]] = False
    signs = packed.signs.copy()
    signs[idx[done]] = 0.0              # padding rows carry nothing, as packed
    return replace(packed, signs=signs, signs_mask=mask)


def _check_current_states(req: PlanRequest) -> None:
    """The current (last) state of every history must be valid: it is where the AV and each agent are."""
    tracks = [("ego.history", req.ego.history)] + [(f"agents.{i}.history", a.history) for i, a in enumerate(req.agents)]
    for where, track in tracks:
        if track.valid is not None and not track.valid[-1]:
            raise PlanRequestError(f"{where}.valid: the last (current) state of a history must be valid")


def plan(req: PlanRequest, bundle: MapBundle, runtime: Any,
         rollout: Callable[[Any, RolloutRequest], Any] | None = None) -> dict:
    """Answer one /plan request (the body of ``PlanResponse``). ``rollout(runtime, request)``: how the policy's
    rollout runs (``service.batching.Batcher.rollout``: in a batch with other requests'); None:
    ``runtime.rollout`` alone."""
    timer = Timer()
    t_start = time.perf_counter()
    opts = req.options
    horizon = opts.horizon_steps
    learned, rule = opts.planner in ("learned", "hybrid"), opts.planner in ("rule", "hybrid")
    if horizon > runtime.max_horizon_steps:
        raise PlanRequestError(f"horizon {opts.horizon_s} s = {horizon} steps exceeds the model's "
                               f"{runtime.max_horizon_steps} steps")
    if opts.num_samples > runtime.max_samples:
        raise PlanRequestError(f"num_samples {opts.num_samples} exceeds the model's {runtime.max_samples}")

    _check_current_states(req)
    with timer.stage("scene"):
        scene = scene_arrays(req)
        cur = scene.ego_hist[-1]
        pose = (float(cur[0]), float(cur[1]), float(cur[2]))
    with timer.stage("route"):
        routes = routes_for(bundle.router, pose, req.goal, opts.alternatives)
        if opts.route_index >= len(routes):
            raise PlanRequestError(f"route_index {opts.route_index} asked for, but only {len(routes)} route(s) "
                                   f"found to the goal")
        route = routes[opts.route_index]
    with timer.stage("futures"):
        fut_states, fut_valid = agent_futures(req, horizon)
        boxes = agent_boxes(req, fut_states)
    length_m, width_m, speed0 = float(req.ego.length_m), float(req.ego.width_m), float(cur[3])
    parts: list[tuple[str, np.ndarray, Verification, np.ndarray]] = []      # source, poses, verification, log p
    result = None
    if learned:
        with timer.stage("pack"):
            packed = pack(bundle.road_map, scene.ego_hist, scene.others_hist, scene.others_valid, scene.others_ids,
                          scene.light_ids, scene.light_states, route.polyline, runtime.feature_config)
            packed = without_cleared_signs(packed, scene.ego_hist, route.polyline)
            m_fut, m_mask = model_futures(packed, scene, fut_states, fut_valid)
            lights = light_one_hot(packed, scene, horizon)
        with timer.stage("rollout"):
            rr = RolloutRequest(packed, m_fut, m_mask, lights, opts.num_samples, horizon, seed=opts.seed)
            result = (runtime.rollout(packed, m_fut, m_mask, lights, opts.num_samples, horizon, seed=opts.seed)
                      if rollout is None else rollout(runtime, rr))
        with timer.stage("transform"):
            scene_poses = np.asarray(result.poses, dtype=np.float64)                 # (S, T + 1, 3)
            poses = np.concatenate([from_frame(scene_poses[..., :2], packed.frame),
                                    (scene_poses[..., 2:3] + packed.frame[2])], axis=-1)
            poses[:, 0] = cur[:3]                                                     # exactly the given pose
            log_probs = np.asarray(result.log_probs, dtype=np.float64)                # (S, T)
        with timer.stage("verify"):
            ver = verify(poses, length_m, width_m, speed0, boxes, fut_valid, scene.others_ids, bundle.lanes,
                         route.road_lanes, route.polyline, agent_speed_mps=fut_states[..., 3])
        parts.append(("learned", poses, ver, log_probs))
    rp = None
    if rule:
        with timer.stage("rule"):
            rp = rule_plan(scene, route, bundle, fut_states, fut_valid, boxes, length_m, width_m, horizon)
        if rp is not None:
            parts.append(("rule", rp.proposals.poses, rp.verification, np.full((len(rp.score), horizon), np.nan)))
    with timer.stage("rank"):
        pool = _rank(opts.planner, parts, rp, horizon)
        num_valid = int(pool.ver.valid.sum())
    fallback_cand: list[dict] = []
    t_s = np.round(np.arange(horizon + 1) * DT_S, 4).tolist()
    if num_valid == 0:
        with timer.stage("fallback"):
            fb_poses = fallback_mod.comfortable_stop(cur[:3], speed0, route.polyline, horizon)
            fb_ver = verify(fb_poses, length_m, width_m, speed0, boxes, fut_valid, scene.others_ids, bundle.lanes,
                            route.road_lanes, route.polyline, agent_speed_mps=fut_states[..., 3])
            fb_score = rank_mod.scores(fb_ver.progress_m, fb_ver.accel_rms_mps2, fb_ver.jerk_rms_mps3, None)
            fb = Pool(fb_poses, fb_ver, np.full(1, np.nan), fb_score, ["fallback"], [None], np.zeros(1, np.int64))
            fallback_cand = _candidate_dicts(fb, fb.order, t_s, 0)
    with timer.stage("serialize"):
        which, order = opts.return_candidates, pool.order
        if which == "all":
            keep = order
        elif which == "valid":
            keep = order[pool.ver.valid[order]]
        elif which == "selected":
            keep = order[:0] if fallback_cand else order[:1]
        else:
            keep = order[:int(which)]
        candidates = fallback_cand + _candidate_dicts(pool, keep, t_s, 1 if fallback_cand else 0)
        selected = 0 if candidates else None            # the fallback, when there is one, is selected: first
    timing = dict(timer.ms)
    for k, v in getattr(result, "timing_ms", {}).items():
        timing[f"rollout.{k}"] = float(v)
    timing["total"] = 1e3 * (time.perf_counter() - t_start)
    return {
        "model": {"name": runtime.name, "version": runtime.version, "sha256": runtime.sha256},
        "map_id": bundle.road_map.map_id,
        "route": route_dict(route),
        "alternatives": [route_dict(r) for i, r in enumerate(routes) if i != opts.route_index],
        "candidates": candidates,
        "selected_index": selected,
        "fallback": bool(fallback_cand),
        "planner": opts.planner,
        "num_samples": int(opts.num_samples) if learned else 0,
        "num_proposals": 0 if rp is None else len(rp.score),
        "num_valid": num_valid,
        "timing_ms": {k: round(v, 3) for k, v in timing.items()},
        "meta": req.meta,
    }


def _rank(planner: str, parts: list[tuple[str, np.ndarray, Verification, np.ndarray]], rp: RulePlan | None,
          horizon: int) -> Pool:
    """learned: the service's score (progress, comfort, likelihood); rule: the rule planner's own PDM-style
    score and order (as in ``planner eval --policy rule``); hybrid: every candidate on one score
    (``core.planning.rank.hybrid_scores``), valid first."""
    if not parts:                   # the rule planner alone, with no route to follow: only the fallback
        empty = np.zeros(0)
        return Pool(np.zeros((0, horizon + 1, 3)), Verification.empty(horizon), empty, empty, [], [],
                    np.zeros(0, np.int64))
    source = [name for name, poses, _, _ in parts for _ in range(len(poses))]
    index: list[int | None] = [i for _, poses, _, _ in parts for i in range(len(poses))]
    poses = np.concatenate([p for _, p, _, _ in parts])
    ver = concat(*(v for _, _, v, _ in parts))
    log_probs = [lp for _, _, _, lp in parts]
    log_prob_sum = np.concatenate([lp.sum(axis=1) for lp in log_probs])
    if planner == "learned":
        score = rank_mod.scores(ver.progress_m, ver.accel_rms_mps2, ver.jerk_rms_mps3, log_probs[0].mean(axis=1))
        order = rank_mod.rank(ver.valid, score)
    elif planner == "rule" and rp is not None:
        score, order = rp.score, rp.order
    else:
        score = rank_mod.hybrid_scores(ver.progress_m, ver.accel_rms_mps2, ver.jerk_rms_mps3)
        order = rank_mod.rank(ver.valid, score)
    return Pool(poses, ver, log_prob_sum, np.asarray(score, np.float64), source, index, np.asarray(order))
