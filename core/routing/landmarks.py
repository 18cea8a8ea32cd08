"""ALT landmark preprocessing: farthest selection, forward and backward distance tables."""

from __future__ import annotations

import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import connected_components, dijkstra


def csr(num_nodes: int, src: np.ndarray, dst: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(indptr, indices, weights) with parallel edges collapsed to the cheapest."""
    order = np.lexsort((w, dst, src))
    src, dst, w = src[order], dst[order], w[order]
    keep = np.ones(len(src), dtype=bool)
    keep[1:] = (src[1:] != src[:-1]) | (dst[1:] != dst[:-1])
    src, dst, w = src[keep], dst[keep], w[keep]
    indptr = np.zeros(num_nodes + 1, dtype=np.int64)
    np.add.at(indptr, src + 1, 1)
    return np.cumsum(indptr), dst.astype(np.int64), w.astype(np.float64)


def _scipy_graph(num_nodes, indptr, indices, weights):
    # scipy treats explicit zeros as missing edges; a tiny epsilon keeps zero-cost edges.
    return csr_matrix((np.maximum(weights, 1e-12), indices, indptr), shape=(num_nodes, num_nodes))


def select_landmarks(
    num_nodes, indptr, indices, weights, count=16, seed=0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Farthest selection on the largest strongly connected component.

    Start from a random node; each next landmark maximises the minimum (forward + backward) distance to
    the landmarks chosen so far. Returns ``(landmarks (K,), d_from (K, N), d_to (K, N))``.
    """
    g = _scipy_graph(num_nodes, indptr, indices, weights)
    gt = g.T.tocsr()
    _, label = connected_components(g, directed=True, connection="strong")
    big = np.flatnonzero(label == np.bincount(label).argmax())
    rng = np.random.default_rng(seed)
    count = min(count, len(big))
    landmarks: list[int] = []
    d_from = np.empty((count, num_nodes))
    d_to = np.empty((count, num_nodes))
    closest = np.full(num_nodes, np.inf)
    first = int(rng.choice(big))
    seed_dist = dijkstra(g, indices=first) + dijkstra(gt, indices=first)
    nxt = int(big[np.argmax(seed_dist[big])])
    for k in range(count):
        landmarks.append(nxt)
        d_from[k] = dijkstra(g, indices=nxt)
        d_to[k] = dijkstra(gt, indices=nxt)
        closest = np.minimum(closest, d_from[k] + d_to[k])
        score = np.where(np.isfinite(closest[big]), closest[big], -1.0)
        nxt = int(big[np.argmax(score)])
    return np.asarray(landmarks, dtype=np.int64), d_from, d_to
