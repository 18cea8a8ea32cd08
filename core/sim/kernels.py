"""Compiled (numba) inner loops of the scripted world (``core.sim.world``).

A reactive world has few agents (~19, 8 of them scripted), so its step cost was the Python and numpy call
overhead of a few hundred small array operations, not arithmetic. These loops do the same floating-point
operations in the same order as the numpy they replace (no fastmath: no reassociation, no fused
multiply-adds; the trigonometry stays in numpy, before or after the call), so the world's results are
bit-for-bit those of the per-agent code (``tests/sim_reference.py``; ``tests/test_sim_vectorised.py``).
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True, inline="always")
def _seg(s, lo, hi, x):
    """Index j in [lo, hi) of the last s[j] <= x (np.interp's segment; s[lo] <= x)."""
    a, b = lo, hi - 1
    while a < b:
        m = (a + b + 1) // 2
        if s[m] <= x:
            a = m
        else:
            b = m - 1
    return a


@njit(cache=True, inline="always")
def _interp(s, f, lo, hi, j, x):
    """np.interp's value at x in segment j (numpy/_core/src/multiarray/compiled_base.c, arr_interp)."""
    if j == hi - 1 or s[j] == x:
        return f[j]
    slope = (f[j + 1] - f[j]) / (s[j + 1] - s[j])
    out = slope * (x - s[j]) + f[j]
    if out != out:
        out = slope * (x - s[j + 1]) + f[j + 1]
        if out != out and f[j] == f[j + 1]:
            out = f[j]
    return out


@njit(cache=True)
def path_at(s, px, py, ph, start, end, length, q):
    """``AgentPath.at`` for each row: q (R, W) arc lengths -> x, y, wrapped heading (R, W) each.
    start/end/length (R,): each row's slice of the packed arrays (``core.sim.packed``) and its length."""
    r_n, w_n = q.shape
    x, y, h = np.empty((r_n, w_n)), np.empty((r_n, w_n)), np.empty((r_n, w_n))
    for r in range(r_n):
        lo, hi = start[r], end[r]
        for w in range(w_n):
            v = q[r, w]
            if v != v:                                # np.interp of NaN is NaN
                x[r, w] = y[r, w] = h[r, w] = v
                continue
            v = 0.0 if v < 0.0 else v                 # np.clip(s, 0, length)
            v = length[r] if v > length[r] else v
            j = _seg(s, lo, hi, v)
            x[r, w] = _interp(s, px, lo, hi, j, v)
            y[r, w] = _interp(s, py, lo, hi, j, v)
            h[r, w] = (_interp(s, ph, lo, hi, j, v) + np.pi) % (2.0 * np.pi) - np.pi   # wrap_angle
    return x, y, h


@njit(cache=True)
def desired_speed(s, curvature, limit, start, end, s_now, arc, half_len, lat_accel, decel, speed_factor):
    """(R,) the speed limit at each scripted agent, capped by the curves ahead that it can still slow down
    for with comfortable braking: over the finite arcs of its window (R, W)."""
    r_n, w_n = arc.shape
    v0 = np.empty(r_n)
    for r in range(r_n):
        lo, hi = start[r], end[r]
        best = np.inf
        first = -1
        for w in range(w_n):
            d = arc[r, w]
            if not np.isfinite(d):
                continue
            x = s_now[r] + d
            a, b = lo, hi                              # np.searchsorted(path.s, x) (side left), clipped
            while a < b:
                m = (a + b) // 2
                if s[m] < x:
                    a = m + 1
                else:
                    b = m
            i = min(a, hi - 1)
            if first < 0:
                first = i
            c = curvature[i]
            v_curve = np.sqrt(lat_accel[r] / (c if c >= 1e-4 or c != c else 1e-4))
            rest = d - half_len[r]
            allowed = np.sqrt(v_curve * v_curve + 2 * decel[r] * (rest if rest >= 0.0 or rest != rest else 0.0))
            if allowed < best:
                best = allowed
        own = speed_factor[r] * limit[first]
        v0[r] = own if own <= best else best
    return v0


@njit(cache=True)
def bbox(points, ok):
    """Per-row bounding box (R, 2) lo/hi of points (R, W, 2) where ok (R, W); empty rows: lo inf, hi -inf."""
    r_n, w_n = ok.shape
    lo, hi = np.full((r_n, 2), np.inf), np.full((r_n, 2), -np.inf)
    for r in range(r_n):
        for w in range(w_n):
            if ok[r, w]:
                for c in range(2):
                    v = points[r, w, c]
                    lo[r, c] = v if v < lo[r, c] else lo[r, c]
                    hi[r, c] = v if v > hi[r, c] else hi[r, c]
    return lo, hi


@njit(cache=True)
def corridor_leads(win, arc, pts, lo, hi, reach, half_len, row_ids, other_ids, step_m):
    """For each scripted row (R) and other valid box (O, its 5 points ``pts``): the bumper gap (R, O) to
    the first point of my window (R, W, 2) with any of its points within ``reach`` of it (inf: none) and
    that window index (-1: none). Boxes outside my window's bounding box grown by ``reach`` are skipped."""
    r_n, w_n = arc.shape
    o_n = pts.shape[0]
    gap = np.full((r_n, o_n), np.inf)
    first = np.full((r_n, o_n), -1, dtype=np.int64)
    for o in range(o_n):
        pmin0, pmin1, pmax0, pmax1 = np.inf, np.inf, -np.inf, -np.inf
        for k in range(5):
            pmin0, pmax0 = min(pmin0, pts[o, k, 0]), max(pmax0, pts[o, k, 0])
            pmin1, pmax1 = min(pmin1, pts[o, k, 1]), max(pmax1, pts[o, k, 1])
        for r in range(r_n):
            if other_ids[o] == row_ids[r]:
                continue
            if not (pmin0 <= hi[r, 0] + reach[r] and pmin1 <= hi[r, 1] + reach[r]
                    and pmax0 >= lo[r, 0] - reach[r] and pmax1 >= lo[r, 1] - reach[r]):
                continue
            r2 = reach[r] * reach[r]
            for w in range(w_n):
                if not (np.isfinite(arc[r, w]) and arc[r, w] > 0):
                    continue
                hit = False
                for k in range(5):
                    dx = win[r, w, 0] - pts[o, k, 0]
                    dy = win[r, w, 1] - pts[o, k, 1]
                    if dx * dx + dy * dy < r2:
                        hit = True
                        break
                if hit:
                    g = arc[r, w] - half_len[r] - step_m / 2
                    gap[r, o] = g if g >= 0.0 else 0.0
                    first[r, o] = w
                    break
    return gap, first


@njit(cache=True)
def conflicts(win, arc, ok, thr, has):
    """Where the strided windows (O, V, 2) of each candidate pair ``has`` (O, O) first come within
    ``thr`` (O, O) of each other (points where ``ok``): my arc to that spot d_i and theirs d_j (inf: never)."""
    o_n, v_n = ok.shape
    d_i, d_j = np.full((o_n, o_n), np.inf), np.full((o_n, o_n), np.inf)
    mine = np.empty(v_n, dtype=np.bool_)
    theirs = np.empty(v_n, dtype=np.bool_)
    for i in range(o_n):
        for j in range(o_n):
            if not has[i, j]:
                continue
            t2 = thr[i, j] * thr[i, j]
            mine[:] = False
            theirs[:] = False
            for a in range(v_n):
                if not ok[i, a]:
                    continue
                for b in range(v_n):
                    if not ok[j, b]:
                        continue
                    dx = win[i, a, 0] - win[j, b, 0]
                    dy = win[i, a, 1] - win[j, b, 1]
                    if dx * dx + dy * dy < t2:
                        mine[a] = True
                        theirs[b] = True
            for a in range(v_n):
                if mine[a]:
                    d_i[i, j] = arc[i, a]
                    break
            for b in range(v_n):
                if theirs[b]:
                    d_j[i, j] = arc[j, b]
                    break
    return d_i, d_j


@njit(cache=True)
def project(points, a, ab, ab2, arc):
    """``core.geometry.project_to_polyline`` point by point: arc position s (N,) and signed lateral offset d
    (N,) of each point (N, 2) on the nearest segment (the first on ties), given the segments' starts ``a``
    (P-1, 2), directions ``ab``, squared lengths ``ab2`` (floored at 1e-12) and vertex arc lengths (P,)."""
    n, m = points.shape[0], a.shape[0]
    s, d = np.empty(n), np.empty(n)
    for i in range(n):
        best, best_k, best_t = np.inf, 0, 0.0
        for k in range(m):
            apx, apy = points[i, 0] - a[k, 0], points[i, 1] - a[k, 1]
            t = (apx * ab[k, 0] + apy * ab[k, 1]) / ab2[k]
            t = min(max(t, 0.0), 1.0)
            qx, qy = points[i, 0] - (a[k, 0] + t * ab[k, 0]), points[i, 1] - (a[k, 1] + t * ab[k, 1])
            d2 = qx * qx + qy * qy
            if d2 < best:
                best, best_k, best_t = d2, k, t
        s[i] = arc[best_k] + best_t * np.sqrt(ab2[best_k])
        apx, apy = points[i, 0] - a[best_k, 0], points[i, 1] - a[best_k, 1]
        cross = ab[best_k, 0] * apy - ab[best_k, 1] * apx
        d[i] = np.sign(cross) * np.sqrt(best)
    return s, d
