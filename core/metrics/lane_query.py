"""Fast lane-membership queries for many points: ``LaneIndex.lane_flags``'s definition, tuned for the
S candidates x T steps of a planning request (the service's verification); tested equal to ``LaneIndex``."""

from __future__ import annotations

import itertools

import numpy as np
from scipy.spatial import cKDTree

from core.maps.lane_index import ON_OUTLINE_M, LaneIndex, _distance_to_outline
from core.metrics.checks import OFFROAD_TOLERANCE_M, ROUTE_TOLERANCE_M
from core.metrics.lane_grid import LaneGrid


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

    def exact_grid(self) -> LaneGrid:
        """The compiled exact test's per-map grid (``core.metrics.lane_grid``) for the verification's
        tolerances, built on first use (the service builds it at start-up)."""
        grid = self.__dict__.get("_exact_grid")
        if grid is None:
            grid = self._exact_grid = LaneGrid(self, max(OFFROAD_TOLERANCE_M, ROUTE_TOLERANCE_M))
        return grid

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
