"""Compiled (numba) inner loops of ``core.planning.verify``; ``.py_func`` gives each one's pure-Python form.

Each computes exactly what the vectorised numpy it replaced computed: the same floating-point operations in
the same order (no fastmath, so no reassociation or fused multiply-adds), with the trigonometry done by
numpy before the call, so the results are bit-for-bit those of ``tests/verify_reference.py`` (today's
implementation, tested equal on recorded requests and random boxes).

* ``first_contacts``: the first step each candidate's box overlaps each agent's (the bounding-circle
  pre-test, then the separating-axis test of ``core.geometry.boxes_overlap``), stopping at the first
  contact: the (S, A, T) overlap cube is never built.
* ``lane_steps``: the off-road and off-route checks of every box corner and centre in one pass:
  ``FastLaneQuery``'s grid of settled cells first, then the exact test of ``core.metrics.lane_grid`` for
  the points it leaves, stopping each check at its first failure.
* ``kinematic_series``: the kinematic check's speeds, smoothed accelerations, jerk, lateral acceleration and
  curvature and each candidate's first failure, in one pass per candidate (the reductions stay numpy's).
* ``project_many``: ``core.geometry.project_to_polyline``'s arc position, point by point.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from core.metrics.lane_grid import within_lanes
from core.sim.kernels import project

CULL_STEPS = 10      # steps per window of the broad phase


@njit(cache=True)
def _window_bounds(boxes, reach, valid, w):
    """(N, W, 5): per box track (N, T, 5) and window of ``w`` steps, [min x, max x, min y, max y, max reach]
    over its valid steps with finite coordinates (NaN ones are skipped: they never overlap; an empty
    window is [inf, -inf, inf, -inf, 0])."""
    n, t_n = boxes.shape[0], boxes.shape[1]
    n_w = (t_n + w - 1) // w
    out = np.empty((n, n_w, 5))
    for i in range(n):
        for k in range(n_w):
            x0, x1, y0, y1, r = np.inf, -np.inf, np.inf, -np.inf, 0.0
            for t in range(k * w, min(t_n, (k + 1) * w)):
                if not valid[i, t]:
                    continue
                x, y = boxes[i, t, 0], boxes[i, t, 1]
                x0, x1 = min(x0, x) if x == x else x0, max(x1, x) if x == x else x1
                y0, y1 = min(y0, y) if y == y else y0, max(y1, y) if y == y else y1
                if reach[i, t] > r:
                    r = reach[i, t]
            out[i, k, 0], out[i, k, 1], out[i, k, 2], out[i, k, 3], out[i, k, 4] = x0, x1, y0, y1, r
    return out


@njit(cache=True, inline="always")
def _first_overlap(ego, ego_cos, ego_sin, ego_reach, others, oth_cos, oth_sin, oth_reach, valid, s, a, lo, hi):
    """The first step in [lo, hi) where box ``ego[s]`` overlaps ``others[a]`` (valid there), -1 if none: the
    circle pre-test, then ``core.geometry.boxes_overlap(a=ego, b=other)`` term by term."""
    for t in range(lo, hi):
        if not valid[a, t]:
            continue
        reach = ego_reach[s, t] + oth_reach[a, t]
        ex, ey = ego[s, t, 0], ego[s, t, 1]
        bx, by = others[a, t, 0], others[a, t, 1]
        d2 = (ex - bx) ** 2 + (ey - by) ** 2
        if not d2 <= reach ** 2:
            continue
        # core.geometry.boxes_overlap(a=ego, b=other), term by term
        dx, dy = bx - ex, by - ey
        ca, sa, cb, sb = ego_cos[s, t], ego_sin[s, t], oth_cos[a, t], oth_sin[a, t]
        cos_rel = abs(ca * cb + sa * sb)
        sin_rel = abs(sa * cb - ca * sb)
        hla, hwa = 0.5 * ego[s, t, 2], 0.5 * ego[s, t, 3]
        hlb, hwb = 0.5 * others[a, t, 2], 0.5 * others[a, t, 3]
        if not abs(dx * ca + dy * sa) <= hla + hlb * cos_rel + hwb * sin_rel:
            continue
        if not abs(-dx * sa + dy * ca) <= hwa + hlb * sin_rel + hwb * cos_rel:
            continue
        if not abs(dx * cb + dy * sb) <= hlb + hla * cos_rel + hwa * sin_rel:
            continue
        if not abs(-dx * sb + dy * cb) <= hwb + hla * sin_rel + hwa * cos_rel:
            continue
        return t
    return -1


@njit(cache=True)
def first_contacts(ego, ego_cos, ego_sin, ego_reach, others, oth_cos, oth_sin, oth_reach, valid):
    """(S, A) int64: the first step index (0-based) where candidate s's box ``ego[s, t]`` (S, T, 5) overlaps
    agent a's ``others[a, t]`` (A, T, 5) with ``valid[a, t]``; -1 where never. ``*_cos`` / ``*_sin``: the
    headings' cosines and sines; ``*_reach``: half the box diagonals (the circle pre-test).

    Broad phase: a window of ``CULL_STEPS`` steps is skipped when the pair's centre boxes over it are
    farther apart along x or y than the sum of their largest reaches (with a 1e-12 relative margin, far
    above the rounding of the circle test), so no step in it could pass the circle test."""
    s_n, t_n = ego.shape[0], ego.shape[1]
    a_n = others.shape[0]
    first = np.full((s_n, a_n), -1, dtype=np.int64)
    w = CULL_STEPS
    eb = _window_bounds(ego, ego_reach, np.ones((s_n, t_n), dtype=np.bool_), w)
    ob = _window_bounds(others, oth_reach, valid, w)
    for s in range(s_n):
        for a in range(a_n):
            for k in range(eb.shape[1]):
                gap = max(ob[a, k, 0] - eb[s, k, 1], eb[s, k, 0] - ob[a, k, 1], ob[a, k, 2] - eb[s, k, 3],
                          eb[s, k, 2] - ob[a, k, 3])
                if gap > (eb[s, k, 4] + ob[a, k, 4]) * (1.0 + 1e-12) + 1e-12:
                    continue
                t = _first_overlap(ego, ego_cos, ego_sin, ego_reach, others, oth_cos, oth_sin, oth_reach, valid,
                                   s, a, k * w, min(t_n, (k + 1) * w))
                if t >= 0:
                    first[s, a] = t
                    break
    return first


@njit(cache=True, inline="always")
def _cell_lane(x, y, cells, origin, cell_m):
    """``FastLaneQuery``'s settled cell of a point: the dense lane it is settled on, -1 if none."""
    if not (math.isfinite(x) and math.isfinite(y)):
        return -1
    i = math.floor((x - origin[0]) / cell_m)
    j = math.floor((y - origin[1]) / cell_m)
    if 0 <= i < cells.shape[0] and 0 <= j < cells.shape[1]:
        return cells[i, j]
    return -1


@njit(cache=True)
def lane_steps(boxes, cos_h, sin_h, cells, cell_origin, cell_m, wanted, off_tol, route_tol, origin, g_m, nx, ny,
               start, e_lane, e_in, e_p0, e_p1, bucket, seg_a, seg_b):
    """(S,), (S,): the first step (pose index 1..T, -1: none) where a corner of box ``boxes[s, t]`` (S, T, 5)
    is more than ``off_tol`` from every lane, and where its centre is more than ``route_tol`` from every
    lane with ``wanted[dense index]``. Each point is looked up in the settled cells first, then tested
    exactly (``lane_grid.within_lanes``, the grid's arrays after ``g_m``); a candidate stops a check at its
    first failure. Corners as ``core.geometry.box_corners`` computes them, headings' trigonometry given."""
    s_n, t_n = boxes.shape[0], boxes.shape[1]
    off = np.full(s_n, -1, dtype=np.int64)
    route = np.full(s_n, -1, dtype=np.int64)
    for s in range(s_n):
        for t in range(t_n):
            off_open, route_open = off[s] < 0, route[s] < 0
            if not (off_open or route_open):
                break
            x, y = boxes[s, t, 0], boxes[s, t, 1]
            if off_open:
                hl, hw = 0.5 * boxes[s, t, 2], 0.5 * boxes[s, t, 3]
                c, sn = cos_h[s, t], sin_h[s, t]
                for k in range(4):                      # front-left, rear-left, rear-right, front-right
                    lx = hl if k == 0 or k == 3 else -hl
                    ly = hw if k < 2 else -hw
                    px = x + lx * c - ly * sn
                    py = y + lx * sn + ly * c
                    if _cell_lane(px, py, cells, cell_origin, cell_m) >= 0:
                        continue
                    if not within_lanes(px, py, off_tol, wanted, False, origin, g_m, nx, ny, start, e_lane, e_in,
                                        e_p0, e_p1, bucket, seg_a, seg_b):
                        off[s] = t + 1
                        break
            if route_open:
                d = _cell_lane(x, y, cells, cell_origin, cell_m)
                if not (d >= 0 and wanted[d]) and not within_lanes(x, y, route_tol, wanted, True, origin, g_m, nx,
                                                                   ny, start, e_lane, e_in, e_p0, e_p1, bucket,
                                                                   seg_a, seg_b):
                    route[s] = t + 1
    return off, route


@njit(cache=True, inline="always")
def _smooth_row(x, k, out):
    """``verify.kinematics``' trailing mean of one row: cumsum of the row padded by k copies of its first
    value, then (c[i + k] - c[i]) / k, sum by sum in numpy's order."""
    n = x.shape[0]
    c = np.empty(n + k)
    acc = 0.0
    for i in range(n + k):
        acc = acc + (x[0] if i < k else x[i - k])
        c[i] = acc
    for i in range(n):
        out[i] = (c[i + k] - c[i]) / k


@njit(cache=True)
def kinematic_series(poses, cos_h, sin_h, yaw_rate, speed0, dt, k, max_accel, max_decel, max_lat, max_curv,
                     curv_min_speed, max_reverse):
    """``verify.kinematics``' per-step series of candidates ``poses`` (S, T + 1, 3), the headings' cosines and
    sines (S, T) and the wrapped yaw rates (S, T) given: speed (S, T + 1), accel (S, T), jerk (S, T - 1), lat
    and curv (S, T); and per candidate the first failing step (1..T, -1) and which check (0 acceleration,
    1 deceleration, 2 lateral acceleration, 3 curvature, 4 reversing; the first listed on ties)."""
    s_n, t1 = poses.shape[0], poses.shape[1]
    t_n = t1 - 1
    speed = np.empty((s_n, t1))
    accel = np.empty((s_n, t_n))
    jerk = np.empty((s_n, max(t_n - 1, 0)))
    lat = np.empty((s_n, t_n))
    curv = np.empty((s_n, t_n))
    step = np.full(s_n, -1, dtype=np.int64)
    reason = np.full(s_n, -1, dtype=np.int64)
    v_s = np.empty(t1)
    dv = np.empty(t_n)
    yaw_s = np.empty(t_n)
    for s in range(s_n):
        speed[s, 0] = speed0
        for t in range(t_n):
            dx = poses[s, t + 1, 0] - poses[s, t, 0]
            dy = poses[s, t + 1, 1] - poses[s, t, 1]
            speed[s, t + 1] = (dx * cos_h[s, t] + dy * sin_h[s, t]) / dt
        _smooth_row(speed[s], k, v_s)
        for t in range(t_n):
            dv[t] = (v_s[t + 1] - v_s[t]) / dt
        _smooth_row(dv, k, accel[s])
        for t in range(t_n - 1):
            jerk[s, t] = (accel[s, t + 1] - accel[s, t]) / dt
        _smooth_row(yaw_rate[s], k, yaw_s)
        for t in range(t_n):
            v_mid = v_s[t + 1]
            lat[s, t] = abs(v_mid * yaw_s[t])
            curv[s, t] = abs(yaw_s[t]) / max(abs(v_mid), 1e-6) if abs(v_mid) >= curv_min_speed else 0.0
            if step[s] < 0:
                a = accel[s, t]
                if a > max_accel:
                    reason[s] = 0
                elif -a > max_decel:
                    reason[s] = 1
                elif lat[s, t] > max_lat:
                    reason[s] = 2
                elif curv[s, t] > max_curv:
                    reason[s] = 3
                elif v_mid < -max_reverse:
                    reason[s] = 4
                if reason[s] >= 0:
                    step[s] = t + 1
    return speed, accel, jerk, lat, curv, step, reason


@njit(cache=True)
def project_many(points, a, ab, ab2, arc):
    """Arc position (N,) along a polyline of each point (N, 2): ``core.geometry.project_to_polyline``'s
    ``s`` (the nearest segment, the first on ties), given its segments' starts ``a`` (P-1, 2), directions
    ``ab``, squared lengths ``ab2`` (floored at 1e-12) and the arc length at each vertex ``arc`` (P,): the
    scripted world's compiled projection (``core.sim.kernels.project``), its arc positions only."""
    return project(points, a, ab, ab2, arc)[0]
