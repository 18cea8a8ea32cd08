"""Compiled (numba) inner loops of ``core.planning.verify``; ``.py_func`` gives each one's pure-Python form.

Each computes exactly what the vectorised numpy it replaced computed: the same floating-point operations in
the same order (no fastmath, so no reassociation or fused multiply-adds), with the trigonometry done by
numpy before the call, so the results are bit-for-bit those of ``tests/verify_reference.py`` (today's
implementation, tested equal on recorded requests and random boxes).

* ``first_contacts``: the first step each candidate's box overlaps each agent's (the bounding-circle
  pre-test, then the separating-axis test of ``core.geometry.boxes_overlap``), stopping at the first
  contact: the (S, A, T) overlap cube is never built.
* ``settled_by_cells``: ``FastLaneQuery``'s grid of settled cells looked up for every corner and centre of
  every box: which steps the grid alone proves on the road and on the road-route.
* ``project_many``: ``core.geometry.project_to_polyline``'s arc position, point by point.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from core.sim.kernels import project


@njit(cache=True)
def first_contacts(ego, ego_cos, ego_sin, ego_reach, others, oth_cos, oth_sin, oth_reach, valid):
    """(S, A) int64: the first step index (0-based) where candidate s's box ``ego[s, t]`` (S, T, 5) overlaps
    agent a's ``others[a, t]`` (A, T, 5) with ``valid[a, t]``; -1 where never. ``*_cos`` / ``*_sin``: the
    headings' cosines and sines; ``*_reach``: half the box diagonals (the circle pre-test)."""
    s_n, t_n = ego.shape[0], ego.shape[1]
    a_n = others.shape[0]
    first = np.full((s_n, a_n), -1, dtype=np.int64)
    for s in range(s_n):
        for a in range(a_n):
            for t in range(t_n):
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
                first[s, a] = t
                break
    return first


@njit(cache=True)
def settled_by_cells(corners, centres, cells, origin, cell_m, wanted_dense):
    """``FastLaneQuery``'s step -1 for the corners (S, T, 4, 2) and centres (S, T, 2) of boxes: per corner
    (S, T, 4), whether it lies in a cell settled on some lane (on the road within the tolerance), and per
    (s, t) whether the centre lies in a cell settled on a lane with ``wanted_dense`` (on the road-route).
    False means "not proven here", never "off": those points go to the exact query."""
    s_n, t_n = corners.shape[0], corners.shape[1]
    nx, ny = cells.shape[0], cells.shape[1]
    on_road = np.zeros((s_n, t_n, 4), dtype=np.bool_)
    in_route = np.zeros((s_n, t_n), dtype=np.bool_)
    for s in range(s_n):
        for t in range(t_n):
            for c in range(4):
                x, y = corners[s, t, c, 0], corners[s, t, c, 1]
                if math.isfinite(x) and math.isfinite(y):
                    i = math.floor((x - origin[0]) / cell_m)
                    j = math.floor((y - origin[1]) / cell_m)
                    on_road[s, t, c] = 0 <= i < nx and 0 <= j < ny and cells[i, j] >= 0
            x, y = centres[s, t, 0], centres[s, t, 1]
            if math.isfinite(x) and math.isfinite(y):
                i = math.floor((x - origin[0]) / cell_m)
                j = math.floor((y - origin[1]) / cell_m)
                if 0 <= i < nx and 0 <= j < ny and cells[i, j] >= 0:
                    in_route[s, t] = wanted_dense[cells[i, j]]
    return on_road, in_route


@njit(cache=True)
def project_many(points, a, ab, ab2, arc):
    """Arc position (N,) along a polyline of each point (N, 2): ``core.geometry.project_to_polyline``'s
    ``s`` (the nearest segment, the first on ties), given its segments' starts ``a`` (P-1, 2), directions
    ``ab``, squared lengths ``ab2`` (floored at 1e-12) and the arc length at each vertex ``arc`` (P,): the
    scripted world's compiled projection (``core.sim.kernels.project``), its arc positions only."""
    return project(points, a, ab, ab2, arc)[0]
