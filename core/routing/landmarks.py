"""ALT landmark preprocessing: farthest selection, forward and backward distance tables."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import connected_components, dijkstra


@dataclass(frozen=True)
class CSRLayout:
    """Edges sorted by (src, dst) into CSR; parallel edges form one group whose weight is the cheapest.

    The layout is fixed per graph, so re-weighting (the alternatives' penalties) costs one gather and one
    ``minimum.reduceat`` instead of a sort.
    """

    indptr: np.ndarray
    indices: np.ndarray
    order: np.ndarray
    starts: np.ndarray

    def weights(self, w: np.ndarray) -> np.ndarray:
        return np.minimum.reduceat(np.asarray(w, dtype=np.float64)[self.order], self.starts)

    def with_weights(self, w: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return self.indptr, self.indices, self.weights(w)


def csr_layout(num_nodes: int, src: np.ndarray, dst: np.ndarray) -> CSRLayout:
    order = np.lexsort((dst, src))
    s, d = src[order], dst[order]
    first = np.ones(len(s), dtype=bool)
    first[1:] = (s[1:] != s[:-1]) | (d[1:] != d[:-1])
    starts = np.flatnonzero(first)
    indptr = np.zeros(num_nodes + 1, dtype=np.int64)
    np.add.at(indptr, s[starts] + 1, 1)
    return CSRLayout(np.cumsum(indptr), d[starts].astype(np.int64), order, starts)


def csr(num_nodes: int, src: np.ndarray, dst: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(indptr, indices, weights) with parallel edges collapsed to the cheapest."""
    return csr_layout(num_nodes, src, dst).with_weights(w)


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
