"""The paper's closed-loop metrics (Sec. "Metrics") for one segment, and their pooling over a test set.

Each failure metric is computed per timestep and a failure at any evaluated step fails the segment:

* ``route_failure``: the AV's centre leaves the goal road-route (``LaneGraph.road_route`` of the route's
  lanes: every lane of every road section passed), ``ROUTE_TOLERANCE_M`` leeway.
* ``collision``: the AV's box overlaps the box of another valid agent at the same step (SAT,
  ``core.geometry.boxes_overlap``; touching counts).
* ``offroad``: a corner of the AV's box leaves the drivable surface (the union of all lanes) by more than
  ``OFFROAD_TOLERANCE_M``.
* ``success``: none of the three.
* ``route_progress_ratio``: arc length gained along the route polyline by the policy over that of the
  expert (logged AV), defined only where neither had a route failure and the expert moved at least
  ``MIN_EXPERT_PROGRESS_M`` (NaN otherwise, and left out of the pooled mean).
* ``ade`` / ``fde``: mean / final distance (m) of the AV to its logged positions over the future steps.
* ``at_fault_collision`` (beyond the paper): a collision the AV causes, judged at each agent's first
  contact by nuPlan's rules as ``core.planning.verify.collision_fault`` judges candidates (the AV runs into
  an agent ahead or beside it, or into a stopped one; being hit while standing or from behind is not its
  fault); speeds from the boxes' displacements. With logged agents that do not react, a follower of the
  logged expert can run into a slower AV: ``collision`` counts that, this does not.
* ``stall`` (beyond the paper): the AV covers less than ``STALL_FRACTION`` of the distance the expert
  covered, where the expert covered at least ``MIN_EXPERT_PROGRESS_M`` (a stop that leaves the AV standing
  where the expert drove on: a failure a planner can hide behind "no collision").

Evaluated steps are ``start_step .. T-1`` (the current state included: a segment that starts in a
collision fails for every policy, the playback too); ADE/FDE use ``start_step + 1 .. T-1`` (the current
state is shared, its error is 0 by construction). The route is ``rollout.logged_route`` unless another
(e.g. a novel route the policy was conditioned on) is given; policy and expert are judged on the same one.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from core.geometry import box_corners
from core.maps.lane_index import LaneIndex
from core.metrics.checks import (
    MIN_EXPERT_PROGRESS_M,
    OFFROAD_TOLERANCE_M,
    ROUTE_TOLERANCE_M,
    displacement_errors,
    ego_overlaps,
    progress_ratio,
    route_progress_m,
)
from core.metrics.registry import METRICS, get_metric, register
from core.scene import CURRENT_STEP, RouteRef, Segment

Z_95 = 1.96
STALL_FRACTION = 0.5


@dataclass(frozen=True)
class SegmentChecks:
    """Plain arrays for one segment, steps ``start_step .. T-1`` (index 0 = ``start_step``), and the
    per-step checks derived from them (computed lazily, once).

    ego_boxes / logged_ego_boxes: (T, 5) the AV in the rollout / in the log. other_boxes: (A, T, 5) and
    other_valid: (A, T), every agent of the rollout but the AV. route_polyline: (P, 2). road_lanes: the
    road-route's lane ids. index: a ``LaneIndex``.
    """

    ego_boxes: np.ndarray
    logged_ego_boxes: np.ndarray
    other_boxes: np.ndarray
    other_valid: np.ndarray
    route_polyline: np.ndarray
    road_lanes: frozenset[int]
    index: LaneIndex
    route_tolerance_m: float = ROUTE_TOLERANCE_M
    offroad_tolerance_m: float = OFFROAD_TOLERANCE_M
    min_expert_progress_m: float = MIN_EXPERT_PROGRESS_M

    @functools.cached_property
    def _lane_checks(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        # (corners on road (T, 4), rollout centre on route (T,), logged centre on route (T,)): one lane
        # query for all points when the tolerances agree (the usual case), two otherwise.
        corners = box_corners(self.ego_boxes)
        centres = np.stack([self.ego_boxes[:, :2], self.logged_ego_boxes[:, :2]])         # (2, T, 2)
        if self.route_tolerance_m == self.offroad_tolerance_m:
            t = len(self.ego_boxes)
            pts = np.concatenate([corners.reshape(-1, 2), centres.reshape(-1, 2)])
            on_road, in_route = self.index.lane_flags(pts, self.offroad_tolerance_m, self.road_lanes)
            return on_road[:4 * t].reshape(t, 4), in_route[4 * t:5 * t], in_route[5 * t:]
        on_road, _ = self.index.lane_flags(corners, self.offroad_tolerance_m)
        _, in_route = self.index.lane_flags(centres, self.route_tolerance_m, self.road_lanes)
        return on_road, in_route[0], in_route[1]

    @functools.cached_property
    def collision_steps(self) -> np.ndarray:
        """(T,) bool"""
        return np.asarray(self.collision_agents.any(axis=0))

    @functools.cached_property
    def collision_agents(self) -> np.ndarray:
        """(A, T) bool: which other agent the AV overlaps at which step."""
        return ego_overlaps(self.ego_boxes, self.other_boxes, self.other_valid)

    @property
    def offroad_steps(self) -> np.ndarray:
        """(T,) bool"""
        return ~np.asarray(self._lane_checks[0].all(axis=1))

    @property
    def route_failure_steps(self) -> np.ndarray:
        """(T,) bool: the rollout's AV is off the road-route."""
        return ~self._lane_checks[1]

    @property
    def expert_route_failure_steps(self) -> np.ndarray:
        """(T,) bool: the logged AV is off the road-route."""
        return ~self._lane_checks[2]


# ---------------------------------------------------------------------------------------------- metrics
@register("route_failure", kind="rate")
def route_failure(c: SegmentChecks) -> bool:
    """The AV left the goal road-route at some step."""
    return bool(c.route_failure_steps.any())


@register("collision", kind="rate")
def collision(c: SegmentChecks) -> bool:
    """The AV's box overlapped another valid agent's box at some step."""
    return bool(c.collision_steps.any())


@register("offroad", kind="rate")
def offroad(c: SegmentChecks) -> bool:
    """The AV's box left the drivable surface at some step."""
    return bool(c.offroad_steps.any())


@register("success", kind="rate")
def success(c: SegmentChecks) -> bool:
    """No route failure, no collision, no off-road at any step."""
    return not (route_failure(c) or collision(c) or offroad(c))


@register("route_progress_ratio", kind="ratio")
def route_progress_ratio(c: SegmentChecks) -> float:
    """Route progress of the policy over the expert's, where both followed the route (else NaN)."""
    if c.route_failure_steps.any() or c.expert_route_failure_steps.any():
        return float("nan")
    return progress_ratio(route_progress_m(c.ego_boxes[:, :2], c.route_polyline),
                          route_progress_m(c.logged_ego_boxes[:, :2], c.route_polyline),
                          c.min_expert_progress_m)


@register("ade", kind="mean", unit="m")
def ade(c: SegmentChecks) -> float:
    """Mean distance of the AV to its logged position over the future steps."""
    return displacement_errors(c.ego_boxes[1:, :2], c.logged_ego_boxes[1:, :2])[0]


@register("fde", kind="mean", unit="m")
def fde(c: SegmentChecks) -> float:
    """Distance of the AV to its logged position at the last step."""
    return displacement_errors(c.ego_boxes[1:, :2], c.logged_ego_boxes[1:, :2])[1]


@register("at_fault_collision", kind="rate")
def at_fault_collision(c: SegmentChecks) -> bool:
    """The AV caused a collision (ran into an agent ahead or beside it, or into a stopped one)."""
    hit = c.collision_agents                                                          # (A, T)
    if not hit.any():
        return False
    from core.planning.verify import collision_fault, speeds_from_boxes  # core.planning imports core.metrics

    ego_valid = np.ones((1, len(c.ego_boxes)), bool)
    ego_speed = speeds_from_boxes(c.ego_boxes[None], ego_valid)
    other_speed = speeds_from_boxes(c.other_boxes, c.other_valid)
    _, fault = collision_fault(hit[None], c.ego_boxes[None], ego_speed, c.other_boxes, other_speed)
    return bool(fault.any())


def _distance_m(xy: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(xy, axis=0), axis=1).sum())


@register("stall", kind="rate")
def stall(c: SegmentChecks) -> bool:
    """The AV covered < STALL_FRACTION of the expert's distance although the expert moved."""
    expert = _distance_m(c.logged_ego_boxes[:, :2])
    return expert >= c.min_expert_progress_m and _distance_m(c.ego_boxes[:, :2]) < STALL_FRACTION * expert


# ---------------------------------------------------------------------------------------------- entry points
def segment_checks(rollout: Segment, logged: Segment, graph, index, start_step: int = CURRENT_STEP,
                   route: RouteRef | None = None, route_tolerance_m: float = ROUTE_TOLERANCE_M,
                   offroad_tolerance_m: float = OFFROAD_TOLERANCE_M) -> SegmentChecks:
    """Slice a rollout and its log into the plain arrays the metrics read (see ``SegmentChecks``).

    ``rollout`` is ``logged`` with the AV's (and possibly other agents') future replaced by simulated
    states; ``graph`` a ``LaneGraph`` and ``index`` a ``LaneIndex`` of the segment's map.
    """
    t = rollout.agents.num_steps
    if logged.agents.num_steps != t or rollout.agents.num_agents != logged.agents.num_agents:
        raise ValueError(f"rollout {rollout.agents.x.shape} and log {logged.agents.x.shape} differ in shape")
    if rollout.ego_index != logged.ego_index:
        raise ValueError(f"rollout ego_index {rollout.ego_index} != logged ego_index {logged.ego_index}")
    for name, m in (("graph", graph.road_map.map_id), ("index", index.road_map.map_id), ("log", logged.map_id)):
        if m != rollout.map_id:
            raise ValueError(f"the {name} is for map {m!r}, the rollout for {rollout.map_id!r}")
    if not 0 <= start_step <= t - 2:
        raise ValueError(f"start_step must be in [0, {t - 2}] (at least two evaluated steps), got {start_step}")
    e = rollout.ego_index
    steps = slice(start_step, t)
    if not (rollout.agents.valid[e, steps].all() and logged.agents.valid[e, steps].all()):
        raise ValueError("the AV must be valid at every evaluated step of the rollout and the log")
    boxes = rollout.agents.boxes()[:, steps]                  # (A, T', 5)
    others = np.arange(rollout.agents.num_agents) != e
    route = route if route is not None else rollout.logged_route
    _, road_lanes = graph.road_route(route.lane_ids)
    return SegmentChecks(
        ego_boxes=boxes[e],
        logged_ego_boxes=logged.agents.boxes()[e, steps],
        other_boxes=boxes[others],
        other_valid=rollout.agents.valid[others, steps],
        route_polyline=np.asarray(route.polyline, dtype=np.float64),
        road_lanes=road_lanes,
        index=index,
        route_tolerance_m=route_tolerance_m,
        offroad_tolerance_m=offroad_tolerance_m,
    )


def evaluate_checks(checks: SegmentChecks, metrics: Sequence[str] | None = None) -> dict[str, bool | float]:
    """``{name: value}`` for the named registered metrics (all of them by default)."""
    names = list(METRICS) if metrics is None else list(metrics)
    return {name: get_metric(name).fn(checks) for name in names}


def evaluate_segment(rollout: Segment, logged: Segment, graph, index, start_step: int = CURRENT_STEP,
                     route: RouteRef | None = None, metrics: Sequence[str] | None = None,
                     route_tolerance_m: float = ROUTE_TOLERANCE_M,
                     offroad_tolerance_m: float = OFFROAD_TOLERANCE_M) -> dict[str, bool | float]:
    """The registered metrics of one rollout against its log: ``{name: value}`` (bool for rates, float
    for ratios and means, NaN where undefined). Unknown metric names raise ``UnknownMetricError``."""
    if metrics is not None:
        for name in metrics:
            get_metric(name)
    checks = segment_checks(rollout, logged, graph, index, start_step, route, route_tolerance_m,
                            offroad_tolerance_m)
    return evaluate_checks(checks, metrics)


def aggregate(per_segment: Iterable[Mapping[str, bool | float]]) -> dict[str, dict[str, float | int | str]]:
    """Pool per-segment values like the paper's tables: ``{name: {"mean", "ci95", "n", "unit"}}``.

    rate: mean = 100 p, ci95 = 100 * 1.96 sqrt(p (1 - p) / n) over all n segments. ratio: 100 * mean and
    100 * 1.96 std / sqrt(n) (sample std, ddof=1) over the n segments where it is defined (finite);
    mean: the same without the factor 100. n < 2 gives ci95 = NaN for ratio/mean; n = 0 gives mean NaN.
    """
    rows = list(per_segment)
    names: list[str] = []
    for r in rows:
        names += [k for k in r if k not in names]
    out: dict[str, dict[str, float | int | str]] = {}
    for name in names:
        m = get_metric(name)
        vals = np.array([float(r[name]) for r in rows if name in r], dtype=np.float64)
        if m.kind == "rate":
            if np.any(np.isnan(vals)) or not np.all((vals == 0) | (vals == 1)):
                raise ValueError(f"rate metric {name!r} must be True/False per segment")
            n = len(vals)
            p = float(vals.mean()) if n else math.nan
            ci = Z_95 * math.sqrt(p * (1 - p) / n) if n else math.nan
            scale = 100.0
        else:
            vals = vals[np.isfinite(vals)]
            n = len(vals)
            p = float(vals.mean()) if n else math.nan
            ci = Z_95 * float(vals.std(ddof=1)) / math.sqrt(n) if n >= 2 else math.nan
            scale = 100.0 if m.kind == "ratio" else 1.0
        out[name] = {"mean": p * scale, "ci95": ci * scale, "n": n, "unit": m.unit}
    return out
