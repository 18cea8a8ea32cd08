"""Shortest-path kernels over CSR graphs, compiled with numba (``.py_func`` gives the pure-Python form).

All kernels take the forward CSR ``(indptr, indices, weights)``; the bidirectional one also takes the
reverse CSR. Each returns ``(cost, path, settled)``: cost is ``inf`` and the path empty when the target is
unreachable; ``settled`` counts nodes taken off a priority queue for good (both directions together).

Heuristics (``mode`` of ``unidirectional``):
  0 Dijkstra; 1 A* with a Euclidean lower bound ``|xy[v] - xy[t]| * scale`` (scale = 1 / max speed for
  travel time, 1 for distance); 2 A* with the ALT landmark bound.

ALT (Goldberg & Harrelson 2005): with ``d_from[k, v] = d(L_k, v)`` and ``d_to[k, v] = d(v, L_k)``, the
triangle inequality gives d(v, t) >= max_k max(d_from[k,t] - d_from[k,v], d_to[k,v] - d_to[k,t]).
Infinite distances are exact information, not noise: if L reaches v but not t, then v cannot reach t.
"""

from __future__ import annotations

import heapq

import numpy as np
from numba import njit

INF = np.inf


@njit(cache=True)
def alt_lower_bound(d_from, d_to, v, t):
    """Lower bound on d(v, t); inf when the landmarks prove t unreachable from v."""
    best = 0.0
    for k in range(d_from.shape[0]):
        fv, ft = d_from[k, v], d_from[k, t]
        if fv < INF:
            if ft == INF:
                return INF
            if ft - fv > best:
                best = ft - fv
        tv, tt = d_to[k, v], d_to[k, t]
        if tt < INF:
            if tv == INF:
                return INF
            if tv - tt > best:
                best = tv - tt
    return best


@njit(cache=True)
def _trace(pred, s, t):
    n = 1
    v = t
    while v != s:
        v = pred[v]
        n += 1
    path = np.empty(n, dtype=np.int64)
    v = t
    for i in range(n - 1, -1, -1):
        path[i] = v
        if i > 0:
            v = pred[v]
    return path


@njit(cache=True)
def unidirectional(indptr, indices, weights, s, t, mode, xy, scale, d_from, d_to):
    n = indptr.shape[0] - 1
    g = np.full(n, INF)
    h = np.full(n, -1.0)            # heuristic cache (-1 = not computed yet)
    pred = np.full(n, -1, dtype=np.int64)
    done = np.zeros(n, dtype=np.bool_)
    g[s] = 0.0
    heap = [(0.0, s)]
    settled = 0
    while len(heap) > 0:
        _, v = heapq.heappop(heap)
        if done[v]:
            continue
        done[v] = True
        settled += 1
        if v == t:
            return g[t], _trace(pred, s, t), settled
        for e in range(indptr[v], indptr[v + 1]):
            w = indices[e]
            ng = g[v] + weights[e]
            if ng < g[w]:
                if h[w] < 0.0:
                    if mode == 0:
                        h[w] = 0.0
                    elif mode == 1:
                        dx = xy[w, 0] - xy[t, 0]
                        dy = xy[w, 1] - xy[t, 1]
                        h[w] = np.sqrt(dx * dx + dy * dy) * scale
                    else:
                        h[w] = alt_lower_bound(d_from, d_to, w, t)
                if h[w] == INF:
                    continue
                g[w] = ng
                pred[w] = v
                heapq.heappush(heap, (ng + h[w], w))
    return INF, np.empty(0, dtype=np.int64), settled


@njit(cache=True)
def bidirectional_alt(f_indptr, f_indices, f_weights, r_indptr, r_indices, r_weights, s, t, d_from, d_to):
    """Bidirectional A* with balanced ALT potentials.

    p_f(v) = (pi_t(v) - pi_s(v)) / 2 and p_r = -p_f, with pi_t(v) <= d(v, t), pi_s(v) <= d(s, v). Both
    searches then run Dijkstra on the same reduced graph (l(v,w) - p_f(v) + p_f(w) >= 0), so with keys
    k_f = g_f + p_f and k_r = g_r + p_r the search may stop as soon as top_f + top_r >= mu, the best
    s-t path length seen (Ikeda et al. 1994; Goldberg & Harrelson 2005, section 5).
    """
    n = f_indptr.shape[0] - 1
    if s == t:
        return 0.0, np.array([s], dtype=np.int64), 0
    gf = np.full(n, INF)
    gr = np.full(n, INF)
    pot = np.full(n, np.nan)            # p_f(v), lazily computed
    pi_t = np.full(n, np.nan)
    pi_s = np.full(n, np.nan)
    pf = np.full(n, -1, dtype=np.int64)
    pr = np.full(n, -1, dtype=np.int64)
    done_f = np.zeros(n, dtype=np.bool_)
    done_r = np.zeros(n, dtype=np.bool_)

    def potential(v):
        if np.isnan(pot[v]):
            pi_t[v] = alt_lower_bound(d_from, d_to, v, t)
            # d(s, v) bound: the same inequality with the roles of the landmark tables swapped.
            pi_s[v] = alt_lower_bound(d_to, d_from, v, s)
            if pi_t[v] == INF or pi_s[v] == INF:
                pot[v] = INF
            else:
                pot[v] = 0.5 * (pi_t[v] - pi_s[v])
        return pot[v]

    ps = potential(s)
    pt = potential(t)
    if ps == INF or pt == INF:
        return INF, np.empty(0, dtype=np.int64), 0
    gf[s] = 0.0
    gr[t] = 0.0
    heap_f = [(ps, s)]
    heap_r = [(-pt, t)]
    mu = INF
    meet = -1
    settled = 0
    while len(heap_f) > 0 and len(heap_r) > 0:
        if heap_f[0][0] + heap_r[0][0] >= mu:
            break
        if heap_f[0][0] <= heap_r[0][0]:
            _, v = heapq.heappop(heap_f)
            if done_f[v]:
                continue
            done_f[v] = True
            settled += 1
            for e in range(f_indptr[v], f_indptr[v + 1]):
                w = f_indices[e]
                ng = gf[v] + f_weights[e]
                if ng < gf[w]:
                    pw = potential(w)
                    if pw == INF:
                        continue
                    gf[w] = ng
                    pf[w] = v
                    heapq.heappush(heap_f, (ng + pw, w))
                    if gr[w] < INF and ng + gr[w] < mu:
                        mu = ng + gr[w]
                        meet = w
        else:
            _, v = heapq.heappop(heap_r)
            if done_r[v]:
                continue
            done_r[v] = True
            settled += 1
            for e in range(r_indptr[v], r_indptr[v + 1]):
                w = r_indices[e]
                ng = gr[v] + r_weights[e]
                if ng < gr[w]:
                    pw = potential(w)
                    if pw == INF:
                        continue
                    gr[w] = ng
                    pr[w] = v
                    heapq.heappush(heap_r, (ng - pw, w))
                    if gf[w] < INF and gf[w] + ng < mu:
                        mu = gf[w] + ng
                        meet = w
    if meet < 0:
        return INF, np.empty(0, dtype=np.int64), settled
    # s -> meet from the forward tree, meet -> t from the reverse tree.
    head = _trace(pf, s, meet) if meet != s else np.array([s], dtype=np.int64)
    m = 0
    v = meet
    while v != t:
        v = pr[v]
        m += 1
    path = np.empty(head.shape[0] + m, dtype=np.int64)
    path[: head.shape[0]] = head
    v = meet
    for i in range(m):
        v = pr[v]
        path[head.shape[0] + i] = v
    return mu, path, settled
