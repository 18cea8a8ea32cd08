"""The exact lane-membership test compiled: ``FastLaneQuery.lane_flags``' definition (within a tolerance of a
lane's polygon: inside it by the even-odd rule, or within the tolerance of its outline) for one point at a
time inside a numba loop, so that the verification's points the settled-cell grid leaves need no Python.

A coarse grid (``CELL_M``) lists, per cell, the lanes that can contain a point of it within ``reach_m``:

* a lane whose outline pieces (``FastLaneQuery.seg_a`` / ``seg_b``, <= 1 m each) come within ``reach_m`` of
  the cell carries those pieces and whether the cell's centre is inside it (matplotlib, as
  ``FastLaneQuery``). A point p of the cell is within the tolerance if a piece is (the same
  point-to-segment arithmetic as ``FastLaneQuery._near_outline``); else it is inside iff the centre's status
  flipped by the parity of the pieces the segment centre -> p crosses (no other outline piece enters
  the cell, so none can cross it);
* a lane whose outline stays away from the cell but covers it (every cell of such a run along a grid row
  has the status of the run's first centre) contains every point of the cell.

The two differ from the staged query only where rounding decides (a point at the tolerance to within
~1e-15 m, a cell centre exactly on an outline, or a segment centre -> p through a piece's end), which
``tests/test_lane_grid.py`` checks does not occur on random points near the lanes.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from core.maps.lane_index import ON_OUTLINE_M


class LaneGrid:
    """Per-map arrays of the compiled exact test (see the module docstring); built from a ``FastLaneQuery``
    (its outline pieces, dense lane indices and matplotlib paths) once, for tolerances <= ``reach_m``."""

    CELL_M = 2.0
    ORIGIN_JITTER_M = 0.123456789   # keeps cell centres off axis-aligned outline lines of round coordinates

    def __init__(self, lanes, reach_m: float):
        self.reach_m = float(reach_m)
        seg_a, seg_b, seg_dense = lanes.seg_a, lanes.seg_b, lanes.seg_dense.astype(np.int64)
        g = self.CELL_M
        margin = max(self.reach_m, ON_OUTLINE_M) + 1e-6        # beyond floor() rounding of any tolerance used
        lo = np.minimum(seg_a, seg_b).min(axis=0) - margin - g - self.ORIGIN_JITTER_M
        hi = np.maximum(seg_a, seg_b).max(axis=0) + margin + g
        self.origin = lo
        self.nx, self.ny = (int(v) for v in np.ceil((hi - lo) / g) + 1)
        # cell ranges of every piece's bounding box grown by the margin (a piece <= 1 m spans <= 3 cells)
        p0 = np.floor((np.minimum(seg_a, seg_b) - margin - lo) / g).astype(np.int64)
        p1 = np.floor((np.maximum(seg_a, seg_b) + margin - lo) / g).astype(np.int64)
        span = int((p1 - p0).max()) + 1
        pair_cell, pair_piece = [], []
        for di in range(span):
            for dj in range(span):
                ok = (p0[:, 0] + di <= p1[:, 0]) & (p0[:, 1] + dj <= p1[:, 1])
                pair_cell.append((p0[ok, 0] + di) * self.ny + p0[ok, 1] + dj)
                pair_piece.append(np.flatnonzero(ok))
        cell = np.concatenate(pair_cell)
        piece = np.concatenate(pair_piece)
        n_lanes = len(lanes.lane_ids_sorted)
        key = cell * n_lanes + seg_dense[piece]
        order = np.lexsort((piece, key))
        key, self.bucket = key[order], piece[order]
        touched, first = np.unique(key, return_index=True)
        last = np.r_[first[1:], len(key)]
        centres = self._centres(touched // n_lanes)
        touched_in = np.zeros(len(touched), dtype=bool)
        by_lane = list(_groups(touched % n_lanes))
        for d, rows in by_lane:
            touched_in[rows] = lanes.paths[int(lanes.lane_ids_sorted[d])].contains_points(centres[rows])
        inner_key = self._covered_cells(lanes, touched // n_lanes, by_lane, n_lanes)
        # entries: (cell, lane) sorted by cell; covered cells have no pieces (an empty range)
        keys = np.r_[touched, inner_key]
        e_in = np.r_[touched_in, np.ones(len(inner_key), bool)]
        e_p0 = np.r_[first, np.zeros(len(inner_key), np.int64)]
        e_p1 = np.r_[last, np.zeros(len(inner_key), np.int64)]
        order = np.argsort(keys, kind="stable")
        keys = keys[order]
        self.e_lane = (keys % n_lanes).astype(np.int64)
        self.e_in, self.e_p0, self.e_p1 = e_in[order], e_p0[order].astype(np.int64), e_p1[order].astype(np.int64)
        self.start = np.searchsorted(keys // n_lanes, np.arange(self.nx * self.ny + 1)).astype(np.int64)
        self.seg_a, self.seg_b = np.ascontiguousarray(seg_a), np.ascontiguousarray(seg_b)

    def _centres(self, cells: np.ndarray) -> np.ndarray:
        """(N, 2) centres of flat cell indices, computed as the kernel computes them."""
        ij = np.stack([cells // self.ny, cells % self.ny], axis=1).astype(np.float64)
        return self.origin + (ij + 0.5) * self.CELL_M

    def _covered_cells(self, lanes, touched_cell: np.ndarray, by_lane: list, n_lanes: int) -> np.ndarray:
        """Keys (cell * lanes + lane) of the cells no piece of the lane reaches but its polygon covers: per
        lane, the runs of untouched cells along each grid row (fixed i) of its box, one centre tested per run."""
        out = []
        for d, rows in by_lane:
            c = touched_cell[rows]
            ci, cj = c // self.ny, c % self.ny
            i0, j0 = int(ci.min()), int(cj.min())
            mask = np.zeros((int(ci.max()) - i0 + 1, int(cj.max()) - j0 + 1), dtype=bool)
            mask[ci - i0, cj - j0] = True
            free = ~mask
            start = free.copy()
            start[:, 1:] &= mask[:, :-1]                           # an untouched cell after a touched one
            si, sj = np.nonzero(start)
            if len(si) == 0:
                continue
            inside = lanes.paths[int(lanes.lane_ids_sorted[d])].contains_points(
                self._centres((si + i0) * self.ny + sj + j0))
            run = np.cumsum(start.ravel()) - 1                     # the run each cell belongs to (row-major)
            fi, fj = np.nonzero(free)
            keep = inside[run[fi * mask.shape[1] + fj]]
            out.append(((fi[keep] + i0) * self.ny + fj[keep] + j0) * n_lanes + d)
        return np.concatenate(out) if out else np.zeros(0, np.int64)

    def arrays(self) -> tuple:
        """The kernel's arguments after the point, the tolerance and the wanted lanes (``within_lanes``)."""
        return (self.origin, self.CELL_M, self.nx, self.ny, self.start, self.e_lane, self.e_in, self.e_p0,
                self.e_p1, self.bucket, self.seg_a, self.seg_b)


@njit(cache=True)
def within_lanes(px, py, tol, wanted, only_wanted, origin, cell_m, nx, ny, start, e_lane, e_in, e_p0, e_p1,
                 bucket, seg_a, seg_b):
    """Whether point (px, py) lies within ``tol`` (<= the grid's ``reach_m``) of some lane, or, with
    ``only_wanted``, of some lane with ``wanted[dense index]``; see the module docstring."""
    if not (math.isfinite(px) and math.isfinite(py)):
        return False
    i = math.floor((px - origin[0]) / cell_m)
    j = math.floor((py - origin[1]) / cell_m)
    if not (0 <= i < nx and 0 <= j < ny):
        return False
    t = max(tol, ON_OUTLINE_M)
    t2 = t * t
    cell = i * ny + j
    rx = origin[0] + (i + 0.5) * cell_m
    ry = origin[1] + (j + 0.5) * cell_m
    for e in range(start[cell], start[cell + 1]):
        if only_wanted and not wanted[e_lane[e]]:
            continue
        inside = e_in[e]
        for k in range(e_p0[e], e_p1[e]):
            q = bucket[k]
            ax, ay = seg_a[q, 0], seg_a[q, 1]
            abx, aby = seg_b[q, 0] - ax, seg_b[q, 1] - ay
            apx, apy = px - ax, py - ay
            u = (apx * abx + apy * aby) / max(abx * abx + aby * aby, 1e-18)
            u = min(max(u, 0.0), 1.0)
            ex, ey = apx - u * abx, apy - u * aby
            if ex * ex + ey * ey <= t2:
                return True
            # does the segment centre -> p cross this piece? (strict sides; ties have measure zero)
            s1 = abx * (ry - ay) - aby * (rx - ax) > 0.0
            s2 = abx * apy - aby * apx > 0.0
            if s1 != s2:
                dx, dy = px - rx, py - ry
                s3 = dx * (ay - ry) - dy * (ax - rx) > 0.0
                s4 = dx * (seg_b[q, 1] - ry) - dy * (seg_b[q, 0] - rx) > 0.0
                if s3 != s4:
                    inside = not inside
        if inside:
            return True
    return False


def _groups(keys: np.ndarray):
    """(key, the rows with that key) for each distinct key, by one stable sort."""
    order = np.argsort(keys, kind="stable")
    k = keys[order]
    cuts = np.flatnonzero(k[1:] != k[:-1]) + 1
    for rows in np.split(order, cuts):
        yield int(keys[rows[0]]), rows
