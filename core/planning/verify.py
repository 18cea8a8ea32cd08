"""Verify every candidate trajectory at once: collision, off-road, road-route, progress, kinematics.

Shapes: S candidates, T future steps (pose index 1..T of a rollout; the current pose, index 0, is not
checked: the AV is where it is), A other agents. Boxes ``(..., 5)`` = [x, y, length, width, heading]
(``core.geometry``); metres, radians, seconds, map frame. The checks are core's
(``core.metrics.checks``): the same definitions and tolerances as the closed-loop metrics.

* collision: the AV's oriented box overlaps an agent's box at the same step (separating-axis test,
  ``core.geometry.boxes_overlap``, touching counts); a circle pre-test (centre distance > the sum of the
  half diagonals cannot overlap) keeps the SAT to the few pairs that could. Reports the first step and
  the agent hit there (lowest id on ties).
* fault (``collision_fault``): each collision (candidate, agent) is judged at its first contact, after
  nuPlan's ``no_ego_at_fault_collisions`` (which PDM-Closed scores with; Dauner et al., CoRL 2023): the AV
  stopped (|v| <= ``STOPPED_SPEED_MPS``) -> not its fault; else the agent stopped -> the AV's; else the
  AV's front bumper touches the agent -> the AV's (it ran into something ahead); else its rear bumper ->
  not its fault (a follower ran into it); else a side contact -> the AV's. nuPlan counts a side contact
  against the AV only while it straddles lanes or leaves the drivable area; we count every one (stricter).
  With ``collision_rule="at_fault"`` (the default) only the AV's collisions invalidate a candidate; the
  others are still reported (``collision_step``).
* offroad: a corner of the AV's box is more than ``OFFROAD_TOLERANCE_M`` from every lane.
* route: the AV's centre is more than ``ROUTE_TOLERANCE_M`` from every lane of the route's road-route.
* progress: arc length gained along the route polyline (``route_progress_m``).
* kinematics (bounds in ``KinematicLimits``): speed along the heading from pose differences; the
  acceleration is the change of the speed's trailing mean over ``smooth_steps`` (8 steps, 0.53 s),
  averaged again over as many steps (a triangular filter over ~1 s: sampled actions jitter by
  ~0.5 m/s per step, which is noise, not a 7 m/s^2 acceleration); lateral acceleration = smoothed speed x
  smoothed yaw rate, curvature = smoothed yaw rate / smoothed speed (only above
  ``curvature_min_speed_mps``); reversing faster than ``max_reverse_mps`` (smoothed speed).

Speed (``bench/verify.py``): the checks are compiled (``core.planning.verify_kernels``): the first
contact of each (candidate, agent) pair without the (S, A, T) cube, windows of steps whose centre boxes are
too far apart for the circle test skipped; the kinematic series; the off-road and off-route tests of every
box corner and centre in one pass (the grid of settled cells, then the exact test of
``core.metrics.lane_grid``, no Python per point); and the progress projection. The results are those of
the numpy implementation, kept as ``tests/verify_reference.py`` and tested equal on recorded requests.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from core.geometry import _check_polyline, boxes_overlap, polyline_arclength, wrap_angle
from core.metrics.checks import OFFROAD_TOLERANCE_M, ROUTE_TOLERANCE_M
from core.metrics.lane_query import FastLaneQuery
from core.planning.verify_kernels import first_contacts, kinematic_series, lane_steps, project_many
from core.scene import DT_S

NO_FAILURE = -1
STOPPED_SPEED_MPS = 0.05       # nuPlan's stopped threshold for the fault rules
COLLISION_RULES = ("at_fault", "any")


@dataclass(frozen=True)
class KinematicLimits:
    """Plausibility bounds of a car's motion (not comfort: the ranking handles comfort).

    4 m/s^2 forward is a brisk car; 8 m/s^2 braking is an emergency stop on dry asphalt; 6 m/s^2 lateral
    is near the tyres' limit; 0.25 1/m (4 m radius) is tighter than any car's turning circle at speed."""

    max_accel_mps2: float = 4.0
    max_decel_mps2: float = 8.0
    max_lateral_accel_mps2: float = 6.0
    max_curvature_1pm: float = 0.25
    curvature_min_speed_mps: float = 2.0
    max_reverse_mps: float = 0.5
    smooth_steps: int = 8


@dataclass(frozen=True)
class Verification:
    """Per candidate ``(S,)``: the first failing step of each check (pose index 1..T; NO_FAILURE if none),
    the agent id hit first (-1), progress and the kinematic summaries; ``valid`` = no check failed, where
    the collision check is the AV-at-fault one (``collision_rule="at_fault"``) or any overlap ("any").
    ``collision_step`` / ``collision_agent``: any collision; ``at_fault_step`` / ``at_fault_agent``: the
    first collision the AV causes (see the module docstring)."""

    collision_step: np.ndarray
    collision_agent: np.ndarray
    at_fault_step: np.ndarray
    at_fault_agent: np.ndarray
    offroad_step: np.ndarray
    route_step: np.ndarray
    kinematics_step: np.ndarray
    kinematics_reason: list[str | None]
    progress_m: np.ndarray
    speed_mps: np.ndarray            # (S, T + 1) signed speed per pose (index 0: the given current speed)
    max_accel_mps2: np.ndarray
    max_decel_mps2: np.ndarray
    max_lateral_accel_mps2: np.ndarray
    max_curvature_1pm: np.ndarray
    accel_rms_mps2: np.ndarray
    jerk_rms_mps3: np.ndarray
    collision_rule: str = "at_fault"

    @classmethod
    def empty(cls, horizon: int, collision_rule: str = "at_fault") -> Verification:
        """The verification of no candidates."""
        import dataclasses

        vals: dict[str, Any] = {f.name: np.zeros(0, np.int64) for f in dataclasses.fields(cls)}
        vals.update(speed_mps=np.zeros((0, horizon + 1)), kinematics_reason=[], collision_rule=collision_rule)
        return cls(**vals)

    @property
    def counted_collision_step(self) -> np.ndarray:
        """(S,) the collision step that decides validity under ``collision_rule``."""
        return self.at_fault_step if self.collision_rule == "at_fault" else self.collision_step

    @property
    def valid(self) -> np.ndarray:
        return ((self.counted_collision_step == NO_FAILURE) & (self.offroad_step == NO_FAILURE)
                & (self.route_step == NO_FAILURE) & (self.kinematics_step == NO_FAILURE))


def has_length(polyline: np.ndarray, min_step_m: float = 1e-3) -> bool:
    """The polyline (P, 2) has two points at least ``min_step_m`` apart (a route of one waypoint has not)."""
    return len(polyline) >= 2 and bool(np.any(np.linalg.norm(np.diff(polyline, axis=0), axis=1) > min_step_m))


def first_true(flags: np.ndarray, offset: int = 1) -> np.ndarray:
    """Index (+ ``offset``) of the first True along the last axis, NO_FAILURE where none."""
    any_ = flags.any(axis=-1)
    return np.where(any_, np.argmax(flags, axis=-1) + offset, NO_FAILURE)


def ego_boxes(poses: np.ndarray, length_m: float, width_m: float) -> np.ndarray:
    """(S, T, 5) boxes of poses (S, T, 3) [x, y, heading]."""
    s, t = poses.shape[:2]
    size = np.broadcast_to(np.array([length_m, width_m]), (s, t, 2))
    return np.concatenate([poses[..., :2], size, poses[..., 2:3]], axis=-1)


def collisions(ego: np.ndarray, others: np.ndarray, others_valid: np.ndarray) -> np.ndarray:
    """(S, A, T) bool: candidate s's box ``ego (S, T, 5)`` overlaps agent a's ``others (A, T, 5)`` at step t,
    the agent valid ``(A, T)`` there. Only pairs whose bounding circles meet reach the SAT test."""
    s, t = ego.shape[:2]
    a = others.shape[0]
    out = np.zeros((s, a, t), dtype=bool)
    if a == 0 or s == 0:
        return out
    reach = 0.5 * np.hypot(ego[..., 2], ego[..., 3])[:, None] + 0.5 * np.hypot(others[..., 2], others[..., 3])[None]
    d2 = (ego[:, None, :, 0] - others[None, :, :, 0]) ** 2 + (ego[:, None, :, 1] - others[None, :, :, 1]) ** 2
    near = (d2 <= reach ** 2) & others_valid[None]                           # (S, A, T)
    si, ai, ti = np.nonzero(near)
    if len(si):
        out[si, ai, ti] = boxes_overlap(ego[si, ti], others[ai, ti])
    return out


def _bumper(boxes: np.ndarray, sign: float) -> np.ndarray:
    """The front (sign +1) or rear (-1) edge of boxes (..., 5) as zero-length boxes (segments)."""
    c, s = np.cos(boxes[..., 4]), np.sin(boxes[..., 4])
    half = 0.5 * sign * boxes[..., 2]
    return np.stack([boxes[..., 0] + half * c, boxes[..., 1] + half * s, np.zeros_like(c), boxes[..., 3],
                     boxes[..., 4]], axis=-1)


def collision_fault(hit: np.ndarray, ego: np.ndarray, ego_speed_mps: np.ndarray, others: np.ndarray,
                    others_speed_mps: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Who caused each collision. ``hit`` (S, A, T) from ``collisions``; the AV's boxes ``ego`` (S, T, 5) and
    signed speeds (S, T); the agents' boxes (A, T, 5) and speeds (A, T). Returns ``first`` (S, A): the first
    contact step index (0-based, -1: never) and ``at_fault`` (S, A) bool, judged at that step by the rules
    of the module docstring."""
    first = np.where(hit.any(axis=-1), np.argmax(hit, axis=-1), -1)
    return first, fault_at_first_contact(first, ego, ego_speed_mps, others, others_speed_mps)


def fault_at_first_contact(first: np.ndarray, ego: np.ndarray, ego_speed_mps: np.ndarray, others: np.ndarray,
                           others_speed_mps: np.ndarray) -> np.ndarray:
    """``collision_fault``'s ``at_fault`` (S, A) from the first contact steps ``first`` (S, A) (-1: none)."""
    at_fault = np.zeros(first.shape, dtype=bool)
    si, ai = np.nonzero(first >= 0)
    if len(si) == 0:
        return at_fault
    ti = first[si, ai]
    e, o = ego[si, ti], others[ai, ti]
    ego_stopped = np.abs(ego_speed_mps[si, ti]) <= STOPPED_SPEED_MPS
    agent_stopped = np.abs(others_speed_mps[ai, ti]) <= STOPPED_SPEED_MPS
    front = boxes_overlap(_bumper(e, 1.0), o)
    rear = boxes_overlap(_bumper(e, -1.0), o)
    at_fault[si, ai] = ~ego_stopped & (agent_stopped | front | ~rear)
    return at_fault


def first_contact_steps(ego: np.ndarray, others: np.ndarray, others_valid: np.ndarray) -> np.ndarray:
    """(S, A) the first step index (0-based, -1: never) where candidate s's box ``ego (S, T, 5)`` overlaps
    agent a's ``others (A, T, 5)``, valid ``(A, T)`` there: ``collisions(...)``'s first True along T,
    compiled (``verify_kernels.first_contacts``), stopping at the first contact."""
    s, a = ego.shape[0], others.shape[0]
    if a == 0 or s == 0:
        return np.full((s, a), -1, dtype=np.int64)
    if np.any(ego[..., 2:4] < 0) or np.any(others[..., 2:4] < 0):
        raise ValueError("box lengths and widths must be non-negative")
    ego_reach = 0.5 * np.hypot(ego[..., 2], ego[..., 3])
    oth_reach = 0.5 * np.hypot(others[..., 2], others[..., 3])
    return first_contacts(np.ascontiguousarray(ego, dtype=np.float64), np.cos(ego[..., 4]), np.sin(ego[..., 4]),
                          ego_reach, np.ascontiguousarray(others, dtype=np.float64), np.cos(others[..., 4]),
                          np.sin(others[..., 4]), oth_reach, np.ascontiguousarray(others_valid, dtype=np.bool_))


def speeds_from_boxes(boxes: np.ndarray, valid: np.ndarray, dt_s: float = DT_S) -> np.ndarray:
    """(A, T) speeds from consecutive box centres (A, T, 5) (the first step repeats the second's; a lone
    valid step counts as moving): the fallback when a caller has no speeds."""
    if boxes.shape[1] < 2:
        return np.full(boxes.shape[:2], np.inf)
    v = np.linalg.norm(np.diff(boxes[..., :2], axis=1), axis=-1) / dt_s
    v = np.where(valid[:, 1:] & valid[:, :-1], v, np.inf)
    return np.concatenate([v[:, :1], v], axis=1)


KINEMATIC_REASONS = ("acceleration", "deceleration", "lateral acceleration", "curvature", "reversing")


def kinematics(poses: np.ndarray, speed0_mps: float, limits: KinematicLimits, dt_s: float = DT_S) -> dict:
    """Per-candidate kinematic quantities from poses (S, T + 1, 3); see the module docstring. The series and
    first failures are compiled (``verify_kernels.kinematic_series``); the trigonometry, the angle wrap and
    the means stay numpy's (their rounding is numpy's own)."""
    h_prev = poses[:, :-1, 2]
    yaw_rate = np.ascontiguousarray(wrap_angle(np.diff(poses[..., 2], axis=1)) / dt_s)        # (S, T)
    k = max(1, min(limits.smooth_steps, poses.shape[1]))
    speed, accel, jerk, lat, curv, step, code = kinematic_series(
        np.ascontiguousarray(poses), np.ascontiguousarray(np.cos(h_prev)), np.ascontiguousarray(np.sin(h_prev)),
        yaw_rate, float(speed0_mps), float(dt_s), k, float(limits.max_accel_mps2), float(limits.max_decel_mps2),
        float(limits.max_lateral_accel_mps2), float(limits.max_curvature_1pm), float(limits.curvature_min_speed_mps),
        float(limits.max_reverse_mps))
    if accel.shape[1] < 2:
        jerk = np.zeros_like(accel)
    reason: list[str | None] = [None if c < 0 else KINEMATIC_REASONS[c] for c in code.tolist()]
    return {
        "step": step, "reason": reason, "speed": speed,
        "max_accel": np.maximum(accel.max(axis=1), 0.0), "max_decel": np.maximum(-accel.min(axis=1), 0.0),
        "max_lat": lat.max(axis=1), "max_curv": curv.max(axis=1),
        "accel_rms": np.sqrt(np.mean(accel ** 2, axis=1)), "jerk_rms": np.sqrt(np.mean(jerk ** 2, axis=1)),
    }


def lane_checks(boxes: np.ndarray, lanes: FastLaneQuery, road_lanes: frozenset[int]) -> tuple[np.ndarray, np.ndarray]:
    """First off-road and first off-route step (S,) of boxes (S, T, 5), ``lanes.lane_flags``' definitions
    compiled in one pass (``verify_kernels.lane_steps``): each corner and centre is looked up in the grid
    of settled cells, the points it leaves are tested exactly (``lanes.exact_grid()``), and a candidate
    leaves a check once it has failed it (only the first failure is reported)."""
    s, t = boxes.shape[:2]
    if s == 0 or t == 0:
        return np.full(s, NO_FAILURE), np.full(s, NO_FAILURE)
    grid = lanes.exact_grid()
    if max(OFFROAD_TOLERANCE_M, ROUTE_TOLERANCE_M) > grid.reach_m:
        raise ValueError(f"the lane grid reaches {grid.reach_m} m, less than the checks' tolerances")
    use_cells = min(OFFROAD_TOLERANCE_M, ROUTE_TOLERANCE_M) >= lanes.CELL_TOLERANCE_M   # lane_flags' own rule
    cells = lanes.cells if use_cells else np.full((0, 0), -1, dtype=lanes.cells.dtype)
    boxes = np.ascontiguousarray(boxes, dtype=np.float64)
    return lane_steps(boxes, np.cos(boxes[..., 4]), np.sin(boxes[..., 4]), cells, lanes.cell_origin,
                      float(lanes.CELL_M), lanes._wanted_dense(road_lanes), float(OFFROAD_TOLERANCE_M),
                      float(ROUTE_TOLERANCE_M), *grid.arrays())


def route_progress_m(poses: np.ndarray, route_polyline: np.ndarray) -> np.ndarray:
    """(S,) arc length gained along the route polyline (P, 2) from the first to the last pose of each
    candidate ``poses`` (S, T + 1, 3): ``core.geometry.project_to_polyline``'s arc positions (the nearest
    segment's), compiled (``verify_kernels.project_many``); 0 for a route of one waypoint."""
    poly = np.asarray(route_polyline, dtype=np.float64)
    if not has_length(poly):    # a route of one waypoint (the AV is at its goal): nothing to progress along
        return np.zeros(len(poses))
    _check_polyline(poly)
    a = np.ascontiguousarray(poly[:-1])
    ab = np.ascontiguousarray(poly[1:] - a)
    ab2 = np.maximum(np.einsum("sk,sk->s", ab, ab), 1e-12)
    ends = project_many(np.ascontiguousarray(poses[:, [0, -1], :2].reshape(-1, 2)), a, ab, ab2,
                        polyline_arclength(poly))
    return ends.reshape(len(poses), 2) @ np.array([-1.0, 1.0])


def verify(poses: np.ndarray, length_m: float, width_m: float, speed0_mps: float, agent_boxes: np.ndarray,
           agent_valid: np.ndarray, agent_ids: np.ndarray, lanes: FastLaneQuery, road_lanes: frozenset[int],
           route_polyline: np.ndarray, limits: KinematicLimits | None = None,
           agent_speed_mps: np.ndarray | None = None, collision_rule: str = "at_fault") -> Verification:
    """All checks for candidates ``poses`` (S, T + 1, 3) map frame against agents ``agent_boxes`` (A, T, 5)
    valid (A, T) at the same T future steps; ``agent_ids`` (A,); ``agent_speed_mps`` (A, T) for the fault
    rules (None: from the boxes' displacements)."""
    limits = limits or KinematicLimits()
    if collision_rule not in COLLISION_RULES:
        raise ValueError(f"collision_rule must be one of {COLLISION_RULES}, got {collision_rule!r}")
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[-1] != 3 or poses.shape[1] < 2:
        raise ValueError(f"poses must be (S, T + 1 >= 2, 3), got {poses.shape}")
    s, t = poses.shape[0], poses.shape[1] - 1
    if agent_boxes.shape[1:] != (t, 5) or agent_valid.shape != agent_boxes.shape[:2]:
        raise ValueError(f"agents must be (A, {t}, 5) with valid (A, {t}), got {agent_boxes.shape}, "
                         f"{agent_valid.shape}")
    boxes = ego_boxes(poses[:, 1:], length_m, width_m)                       # (S, T, 5)

    first = first_contact_steps(boxes, np.asarray(agent_boxes, dtype=np.float64), agent_valid)   # (S, A)
    never = 2 ** 62
    contact = np.where(first >= 0, first, never)
    collision_step = np.where((first >= 0).any(axis=1), contact.min(axis=1, initial=never) + 1, NO_FAILURE)
    collision_agent = np.full(s, -1, dtype=np.int64)
    ids = np.asarray(agent_ids, dtype=np.int64)
    for i in np.flatnonzero(collision_step != NO_FAILURE).tolist():
        collision_agent[i] = int(ids[contact[i] == collision_step[i] - 1].min())

    kin = kinematics(poses, speed0_mps, limits)
    if agent_speed_mps is None:
        agent_speed_mps = speeds_from_boxes(agent_boxes, agent_valid)
    fault = fault_at_first_contact(first, boxes, kin["speed"][:, 1:], agent_boxes, np.asarray(agent_speed_mps))
    fault_first = np.where(fault, first, never)                                   # (S, A)
    at_fault_step = np.where(fault.any(axis=1), fault_first.min(axis=1, initial=never) + 1, NO_FAILURE)
    at_fault_agent = np.full(s, -1, dtype=np.int64)
    for i in np.flatnonzero(at_fault_step != NO_FAILURE).tolist():
        at_fault_agent[i] = int(ids[fault_first[i] == at_fault_step[i] - 1].min())

    offroad_step, route_step = lane_checks(boxes, lanes, road_lanes)

    progress = route_progress_m(poses, route_polyline)

    return Verification(collision_step, collision_agent, at_fault_step, at_fault_agent, offroad_step, route_step,
                        kin["step"], kin["reason"], progress, kin["speed"], kin["max_accel"], kin["max_decel"],
                        kin["max_lat"], kin["max_curv"], kin["accel_rms"], kin["jerk_rms"], collision_rule)


def concat(*parts: Verification) -> Verification:
    """One Verification of several candidate sets (e.g. the policy's samples and the rule planner's
    proposals of one request), in order; they must share the horizon and the collision rule."""
    import dataclasses

    rules = {p.collision_rule for p in parts}
    if len(rules) != 1:
        raise ValueError(f"verifications under different collision rules: {sorted(rules)}")
    fields: dict[str, Any] = {}
    for f in dataclasses.fields(Verification):
        vals = [getattr(p, f.name) for p in parts]
        if isinstance(vals[0], np.ndarray):
            fields[f.name] = np.concatenate(vals)
        elif isinstance(vals[0], list):
            fields[f.name] = [v for vs in vals for v in vs]
        else:
            fields[f.name] = vals[0]
    return Verification(**fields)
