"""Verify every candidate trajectory at once: collision, off-road, road-route, progress, kinematics.

Shapes: S candidates, T future steps (pose index 1..T of a rollout; the current pose, index 0, is not
checked: the AV is where it is), A other agents. Boxes ``(..., 5)`` = [x, y, length, width, heading]
(``core.geometry``); metres, radians, seconds, map frame. The checks are core's
(``core.metrics.checks``): the same definitions and tolerances as the closed-loop metrics.

* collision: the AV's oriented box overlaps an agent's box at the same step (separating-axis test,
  ``core.geometry.boxes_overlap``, touching counts); a circle pre-test (centre distance > the sum of the
  half diagonals cannot overlap) keeps the SAT to the few pairs that could. Reports the first step and
  the agent hit there (lowest id on ties).
* offroad: a corner of the AV's box is more than ``OFFROAD_TOLERANCE_M`` from every lane.
* route: the AV's centre is more than ``ROUTE_TOLERANCE_M`` from every lane of the route's road-route.
* progress: arc length gained along the route polyline (``route_progress_m``).
* kinematics (bounds in ``KinematicLimits``): speed along the heading from pose differences; the
  acceleration is the change of the speed's trailing mean over ``smooth_steps`` (8 steps, 0.53 s),
  averaged again over as many steps (a triangular filter over ~1 s: sampled actions jitter by
  ~0.5 m/s per step, which is noise, not a 7 m/s^2 acceleration); lateral acceleration = smoothed speed x
  smoothed yaw rate, curvature = smoothed yaw rate / smoothed speed (only above
  ``curvature_min_speed_mps``); reversing faster than ``max_reverse_mps`` (smoothed speed).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from core.geometry import box_corners, boxes_overlap, project_to_polyline, wrap_angle
from core.maps.lane_index import ON_OUTLINE_M, LaneIndex, _distance_to_outline
from core.metrics.checks import OFFROAD_TOLERANCE_M, ROUTE_TOLERANCE_M
from core.scene import DT_S

NO_FAILURE = -1
LANE_CHUNK_STEPS = 15          # 1 s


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
    the agent id hit first (-1), progress and the kinematic summaries; ``valid`` = no check failed."""

    collision_step: np.ndarray
    collision_agent: np.ndarray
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

    @property
    def valid(self) -> np.ndarray:
        return ((self.collision_step == NO_FAILURE) & (self.offroad_step == NO_FAILURE)
                & (self.route_step == NO_FAILURE) & (self.kinematics_step == NO_FAILURE))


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


class FastLaneQuery:
    """``LaneIndex.lane_flags`` (within a tolerance of the union of the lane polygons, and of a lane set),
    the same definition, faster for the many points of S candidates x T steps:

    -1. a grid over the map whose cells are settled in advance by the discs of step 0 (a lookup);
    0. discs: every centerline sample of the index carries the radius of the largest disc around it that
       lies inside its lane's polygon (its distance to the outline, 0 if it lies outside); a point within
       radius + tolerance of one of its ``DISC_NEIGHBOURS`` nearest samples is within the tolerance of that
       lane. One vectorised k-NN query settles most points of a trajectory that stays on its lanes;
    1. each point left is tested against the polygon of the lane of its nearest centerline sample
       (matplotlib's C point-in-path test; a point it puts inside, even on the outline, is within any
       tolerance >= 0);
    2. the points this does not settle are tested for being inside every lane whose centerline samples
       lie within the index's search radius (``LaneIndex``'s bound): a k-NN query bounded by the radius,
       and the exact ball query for the few points with more than k samples inside it;
    3. the points still not settled are within the tolerance of a lane iff some piece of its outline is:
       every outline edge is cut into pieces of at most ``OUTLINE_PIECE_M``, a KD-tree over the pieces'
       midpoints finds those within tolerance + half a piece, and the exact point-to-segment distance
       decides (no point x every-vertex matrices: CARLA lane outlines have up to ~1,200 vertices).
    """

    OUTLINE_PIECE_M = 1.0
    DISC_NEIGHBOURS = 4
    CANDIDATE_NEIGHBOURS = 32
    CELL_M = 0.5
    CELL_TOLERANCE_M = OFFROAD_TOLERANCE_M

    def __init__(self, index: LaneIndex):
        from matplotlib.path import Path as MplPath

        self.index = index
        lanes = index.road_map.lanes
        self.paths = {lid: MplPath(lane.polygon) for lid, lane in lanes.items()}
        a_all, b_all, lane_all = [], [], []
        for lid, lane in lanes.items():
            a = lane.polygon
            b = np.roll(a, -1, axis=0)
            k = np.maximum(1, np.ceil(np.linalg.norm(b - a, axis=1) / self.OUTLINE_PIECE_M)).astype(np.int64)
            edge = np.repeat(np.arange(len(a)), k)
            j = np.arange(int(k.sum())) - np.repeat(np.cumsum(k) - k, k)
            t0, t1 = (j / k[edge])[:, None], ((j + 1) / k[edge])[:, None]
            d = (b - a)[edge]
            a_all.append(a[edge] + t0 * d)
            b_all.append(a[edge] + t1 * d)
            lane_all.append(np.full(len(edge), lid, dtype=np.int64))
        self.seg_a, self.seg_b = np.concatenate(a_all), np.concatenate(b_all)
        self.seg_lane = np.concatenate(lane_all)
        self.seg_half_m = float(0.5 * np.linalg.norm(self.seg_b - self.seg_a, axis=1).max())
        self.seg_tree = cKDTree(0.5 * (self.seg_a + self.seg_b))
        radius = np.zeros(len(index.xy))
        for lid, rows in _groups(index.lane.astype(np.int64), np.arange(len(index.xy))):
            pts = index.xy[rows]
            inside = self.paths[lid].contains_points(pts)
            radius[rows] = np.where(inside, _distance_to_outline(pts, lanes[lid].polygon), 0.0)
        self.disc_radius_m = radius
        self._build_cells()

    def _build_cells(self) -> None:
        """A grid of ``CELL_M`` cells over the map: a cell gets the (dense) index of a lane when every
        point of the cell is within ``CELL_TOLERANCE_M`` of that lane by the disc rule (its centre's
        distance to a sample + half the cell diagonal <= the sample's disc radius + the tolerance),
        else -1. Looking a point's cell up costs a division and a gather."""
        idx, c = self.index, self.CELL_M
        x0, y0, x1, y1 = idx.road_map.extent
        self.cell_origin = np.array([x0 - 1.0, y0 - 1.0])
        nx, ny = int(np.ceil((x1 - x0 + 2.0) / c)), int(np.ceil((y1 - y0 + 2.0) / c))
        self.lane_ids_sorted = np.array(sorted(self.paths), dtype=np.int64)
        dense = np.searchsorted(self.lane_ids_sorted, idx.lane.astype(np.int64))       # per sample
        cells = np.full(nx * ny, -1, dtype=np.int32)
        reach = float(self.disc_radius_m.max()) + self.CELL_TOLERANCE_M
        gx, gy = np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij")
        centres = self.cell_origin + (np.stack([gx.ravel(), gy.ravel()], axis=1) + 0.5) * c
        dist, near = idx.tree.query(centres, k=self.DISC_NEIGHBOURS, distance_upper_bound=reach)
        ok = np.isfinite(dist)
        safe = np.where(ok, near, 0)
        margin = np.where(ok, self.disc_radius_m[safe] + self.CELL_TOLERANCE_M - dist - 0.5 * np.sqrt(2) * c - 1e-9,
                          -np.inf)
        best = np.argmax(margin, axis=1)
        rows = np.arange(len(centres))
        good = margin[rows, best] >= 0
        cells[good] = dense[safe[rows, best]][good]
        self.cells = cells.reshape(nx, ny)
        self.sample_dense = dense
        self.seg_dense = np.searchsorted(self.lane_ids_sorted, self.seg_lane)

    def _cell_lanes(self, pts: np.ndarray) -> np.ndarray:
        """(N,) dense lane index settling each point's cell, -1 where none (or outside the grid)."""
        ij = np.floor((pts - self.cell_origin) / self.CELL_M).astype(np.int64)
        inside = (ij[:, 0] >= 0) & (ij[:, 0] < self.cells.shape[0]) & (ij[:, 1] >= 0) & (ij[:, 1] < self.cells.shape[1])
        out = np.full(len(pts), -1, dtype=np.int64)
        out[inside] = self.cells[ij[inside, 0], ij[inside, 1]]
        return out

    def _near_outline(self, pts: np.ndarray, tolerance_m: float) -> tuple[np.ndarray, np.ndarray]:
        """(point row, outline piece) pairs, the point within ``tolerance_m`` of that piece."""
        tol = max(tolerance_m, ON_OUTLINE_M)
        cand = self.seg_tree.query_ball_point(pts, tol + self.seg_half_m + 1e-9)
        counts = np.fromiter((len(c) for c in cand), dtype=np.int64, count=len(cand))
        if counts.sum() == 0:
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        seg = np.fromiter(itertools.chain.from_iterable(cand), dtype=np.int64, count=int(counts.sum()))
        row = np.repeat(np.arange(len(pts)), counts)
        a, ab = self.seg_a[seg], self.seg_b[seg] - self.seg_a[seg]
        ap = pts[row] - a
        t = np.clip(np.einsum("nk,nk->n", ap, ab) / np.maximum(np.einsum("nk,nk->n", ab, ab), 1e-18), 0.0, 1.0)
        close = np.sum((ap - t[:, None] * ab) ** 2, axis=1) <= tol * tol
        return row[close], seg[close]

    def _dense(self, lane_ids: np.ndarray) -> np.ndarray:
        return np.searchsorted(self.lane_ids_sorted, np.asarray(lane_ids, dtype=np.int64))

    def _wanted_dense(self, wanted: frozenset[int]) -> np.ndarray:
        """(L + 1,) bool over dense lane indices (the extra last entry: 'no lane')."""
        out = np.zeros(len(self.lane_ids_sorted) + 1, dtype=bool)
        if wanted:
            w = np.fromiter(wanted, dtype=np.int64, count=len(wanted))
            pos = self._dense(w)
            known = pos < len(self.lane_ids_sorted)
            known[known] = self.lane_ids_sorted[pos[known]] == w[known]
            out[pos[known]] = True
        return out

    def lane_flags(self, points: np.ndarray, tolerance_m: float, lane_ids: frozenset[int] | None = None,
                   need_on_road: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(on_road, in_set) like ``LaneIndex.lane_flags`` for points (N, 2). ``need_on_road`` (N,) bool:
        rows whose on-road flag the caller does not need (False) are only resolved for ``in_set``."""
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        n = len(pts)
        wanted = frozenset() if lane_ids is None else lane_ids
        wanted_dense = self._wanted_dense(wanted)
        on_road = np.zeros(n, dtype=bool)
        in_set = np.zeros(n, dtype=bool)
        finite = np.all(np.isfinite(pts), axis=1)
        need_road = np.ones(n, dtype=bool) if need_on_road is None else np.asarray(need_on_road, bool).reshape(-1)
        need_set = np.full(n, lane_ids is not None)

        def unsettled(rows: np.ndarray) -> np.ndarray:
            return rows[(need_road[rows] & ~on_road[rows]) | (need_set[rows] & ~in_set[rows])]

        def mark(rows: np.ndarray, dense_lanes: np.ndarray) -> None:
            on_road[rows] = True
            in_set[rows[wanted_dense[dense_lanes]]] = True

        def inside_by_lane(rows: np.ndarray, dense_lanes: np.ndarray) -> None:
            """Exact inside tests of (point row, dense lane) pairs, one matplotlib call per lane."""
            key = np.unique(dense_lanes.astype(np.int64) * n + rows)
            for d, p in _groups(key // n, key % n):
                p = unsettled(p)
                if len(p):
                    inside = p[self.paths[int(self.lane_ids_sorted[d])].contains_points(pts[p])]
                    mark(inside, np.full(len(inside), d))

        idx = self.index
        radius = np.hypot(idx.max_half_width + tolerance_m, idx.step_m) + 0.5     # LaneIndex's bound
        rows = np.flatnonzero(finite)
        reachable = np.zeros(n, dtype=bool)
        if len(rows) and tolerance_m >= self.CELL_TOLERANCE_M:          # -1. the grid of settled cells
            dense = self._cell_lanes(pts[rows])
            settled = dense >= 0
            mark(rows[settled], dense[settled])
            reachable[rows[settled]] = True
            rows = unsettled(rows)
        if len(rows):                                                   # 0. discs around the samples
            queried = rows
            dist, near = idx.tree.query(pts[queried], k=self.DISC_NEIGHBOURS)
            reachable[queried] = dist[:, 0] <= radius   # beyond it no lane is within the tolerance
            hit = dist <= self.disc_radius_m[near] + tolerance_m                 # (n, k)
            on_road[queried] |= hit.any(axis=1)
            in_set[queried] |= (hit & wanted_dense[self.sample_dense[near]]).any(axis=1)
            rows = unsettled(queried[reachable[queried]])
            if len(rows):                                               # 1. the nearest sample's lane
                inside_by_lane(rows, self.sample_dense[near[np.searchsorted(queried, rows), 0]])
        todo = unsettled(np.flatnonzero(reachable))
        if len(todo):                                                   # 2. inside any nearby lane
            k = min(self.CANDIDATE_NEIGHBOURS, len(idx.xy))
            dist, near = idx.tree.query(pts[todo], k=k, distance_upper_bound=radius)
            found = np.isfinite(dist)
            inside_by_lane(np.broadcast_to(todo[:, None], near.shape)[found], self.sample_dense[near[found]])
            # points with k samples inside the radius may have more: the exact ball query for those
            full = todo[found[:, -1]]
            full = unsettled(full)
            if len(full):
                cand = idx.tree.query_ball_point(pts[full], radius)
                counts = np.fromiter((len(c) for c in cand), dtype=np.int64, count=len(cand))
                flat = np.fromiter(itertools.chain.from_iterable(cand), dtype=np.int64, count=int(counts.sum()))
                inside_by_lane(np.repeat(full, counts), self.sample_dense[flat])
            todo = unsettled(todo)
        if len(todo):                                                   # 3. near some outline
            r, seg = self._near_outline(pts[todo], tolerance_m)
            mark(todo[r], self.seg_dense[seg])
        return on_road, in_set


def _groups(keys: np.ndarray, values: np.ndarray):
    """(key, values with that key) for each distinct key."""
    order = np.argsort(keys, kind="stable")
    k, v = keys[order], values[order]
    starts = np.flatnonzero(np.r_[True, k[1:] != k[:-1]])
    for i, j in zip(starts, np.r_[starts[1:], len(k)], strict=True):
        yield int(k[i]), v[i:j]


def kinematics(poses: np.ndarray, speed0_mps: float, limits: KinematicLimits, dt_s: float = DT_S) -> dict:
    """Per-candidate kinematic quantities from poses (S, T + 1, 3); see the module docstring."""
    d = np.diff(poses[..., :2], axis=1)                                       # (S, T, 2)
    h_prev = poses[:, :-1, 2]
    v = (d[..., 0] * np.cos(h_prev) + d[..., 1] * np.sin(h_prev)) / dt_s      # (S, T) signed speed
    speed = np.concatenate([np.full((len(poses), 1), speed0_mps), v], axis=1)  # (S, T + 1)
    yaw_rate = wrap_angle(np.diff(poses[..., 2], axis=1)) / dt_s              # (S, T)
    k = max(1, min(limits.smooth_steps, speed.shape[1]))

    def smooth(x: np.ndarray) -> np.ndarray:
        """Trailing moving average (causal; the first k-1 values average what exists)."""
        c = np.cumsum(np.pad(x, ((0, 0), (k, 0)), mode="edge"), axis=1)
        return (c[:, k:] - c[:, :-k]) / k

    v_s = smooth(speed)                                                       # (S, T + 1)
    accel = smooth(np.diff(v_s, axis=1) / dt_s)                               # (S, T): triangular filter
    jerk = np.diff(accel, axis=1) / dt_s if accel.shape[1] > 1 else np.zeros_like(accel)
    yaw_s = smooth(yaw_rate)
    v_mid = v_s[:, 1:]
    lat = np.abs(v_mid * yaw_s)
    curv = np.where(np.abs(v_mid) >= limits.curvature_min_speed_mps, np.abs(yaw_s) / np.maximum(np.abs(v_mid), 1e-6),
                    0.0)
    fails = {
        "acceleration": accel > limits.max_accel_mps2,
        "deceleration": -accel > limits.max_decel_mps2,
        "lateral acceleration": lat > limits.max_lateral_accel_mps2,
        "curvature": curv > limits.max_curvature_1pm,
        "reversing": v_s[:, 1:] < -limits.max_reverse_mps,
    }
    step = np.full(len(poses), NO_FAILURE)
    reason: list[str | None] = [None] * len(poses)
    for name, f in fails.items():
        first = first_true(f)
        better = (first != NO_FAILURE) & ((step == NO_FAILURE) | (first < step))
        step = np.where(better, first, step)
        for s in np.flatnonzero(better).tolist():
            reason[s] = name
    return {
        "step": step, "reason": reason, "speed": speed,
        "max_accel": np.maximum(accel.max(axis=1), 0.0), "max_decel": np.maximum(-accel.min(axis=1), 0.0),
        "max_lat": lat.max(axis=1), "max_curv": curv.max(axis=1),
        "accel_rms": np.sqrt(np.mean(accel ** 2, axis=1)), "jerk_rms": np.sqrt(np.mean(jerk ** 2, axis=1)),
    }


def lane_checks(boxes: np.ndarray, lanes: FastLaneQuery, road_lanes: frozenset[int],
                chunk_steps: int = LANE_CHUNK_STEPS) -> tuple[np.ndarray, np.ndarray]:
    """First off-road and first off-route step (S,) of boxes (S, T, 5). Steps are tested in chunks of
    ``chunk_steps``; a candidate leaves a check's queries once it has failed it (only the first failure is
    reported), so a sample that drifts off the road does not pay for every later point."""
    s, t = boxes.shape[:2]
    offroad_step = np.full(s, NO_FAILURE)
    route_step = np.full(s, NO_FAILURE)
    one_query = OFFROAD_TOLERANCE_M == ROUTE_TOLERANCE_M
    for lo in range(0, t, chunk_steps):
        hi = min(t, lo + chunk_steps)
        off_rows = np.flatnonzero(offroad_step == NO_FAILURE)
        route_rows = np.flatnonzero(route_step == NO_FAILURE)
        if len(off_rows) == 0 and len(route_rows) == 0:
            break
        corners = box_corners(boxes[off_rows, lo:hi]).reshape(-1, 2)          # (s' * c * 4, 2)
        centres = boxes[route_rows, lo:hi, :2].reshape(-1, 2)                   # (s'' * c, 2)
        if one_query:
            pts = np.concatenate([corners, centres])
            need_road = np.r_[np.ones(len(corners), bool), np.zeros(len(centres), bool)]
            on_road, in_route = lanes.lane_flags(pts, OFFROAD_TOLERANCE_M, road_lanes, need_road)
            corner_on, centre_in = on_road[:len(corners)], in_route[len(corners):]
        else:
            corner_on, _ = lanes.lane_flags(corners, OFFROAD_TOLERANCE_M)
            _, centre_in = lanes.lane_flags(centres, ROUTE_TOLERANCE_M, road_lanes, np.zeros(len(centres), bool))
        off = first_true(np.asarray(~corner_on.reshape(len(off_rows), hi - lo, 4).all(axis=-1)), offset=lo + 1)
        offroad_step[off_rows] = off
        route_step[route_rows] = first_true(~centre_in.reshape(len(route_rows), hi - lo), offset=lo + 1)
    return offroad_step, route_step


def verify(poses: np.ndarray, length_m: float, width_m: float, speed0_mps: float, agent_boxes: np.ndarray,
           agent_valid: np.ndarray, agent_ids: np.ndarray, lanes: FastLaneQuery, road_lanes: frozenset[int],
           route_polyline: np.ndarray, limits: KinematicLimits | None = None) -> Verification:
    """All checks for candidates ``poses`` (S, T + 1, 3) map frame against agents ``agent_boxes`` (A, T, 5)
    valid (A, T) at the same T future steps; ``agent_ids`` (A,)."""
    limits = limits or KinematicLimits()
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[-1] != 3 or poses.shape[1] < 2:
        raise ValueError(f"poses must be (S, T + 1 >= 2, 3), got {poses.shape}")
    s, t = poses.shape[0], poses.shape[1] - 1
    if agent_boxes.shape[1:] != (t, 5) or agent_valid.shape != agent_boxes.shape[:2]:
        raise ValueError(f"agents must be (A, {t}, 5) with valid (A, {t}), got {agent_boxes.shape}, "
                         f"{agent_valid.shape}")
    boxes = ego_boxes(poses[:, 1:], length_m, width_m)                       # (S, T, 5)

    hit = collisions(boxes, agent_boxes, agent_valid)                        # (S, A, T)
    hit_any = np.asarray(hit.any(axis=1))                                    # (S, T)
    collision_step = first_true(hit_any)
    collision_agent = np.full(s, -1, dtype=np.int64)
    ids = np.asarray(agent_ids, dtype=np.int64)
    for i in np.flatnonzero(collision_step != NO_FAILURE).tolist():
        who = np.flatnonzero(hit[i, :, collision_step[i] - 1])
        collision_agent[i] = int(ids[who].min())

    offroad_step, route_step = lane_checks(boxes, lanes, road_lanes)

    poly = np.asarray(route_polyline, dtype=np.float64)
    ends, _ = project_to_polyline(poses[:, [0, -1], :2].reshape(-1, 2), poly)
    progress = ends.reshape(s, 2) @ np.array([-1.0, 1.0])

    kin = kinematics(poses, speed0_mps, limits)
    return Verification(collision_step, collision_agent, offroad_step, route_step, kin["step"], kin["reason"],
                        progress, kin["speed"], kin["max_accel"], kin["max_decel"], kin["max_lat"], kin["max_curv"],
                        kin["accel_rms"], kin["jerk_rms"])
