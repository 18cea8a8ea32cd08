"""Every agent's reference path in one set of flat arrays, so that the simulator reads the paths of all its
agents in one numpy call per step instead of one ``AgentPath.at`` per agent (the Python loop was most of
a step's cost).

The lookups repeat, element by element, the arithmetic of ``np.interp`` and ``np.searchsorted`` on each
agent's own path, so the results are bit-equal to the per-agent calls (the data generator runs on this
world: its datasets must not change; ``tests/test_sim_vectorised.py`` checks it against the old code).
"""

from __future__ import annotations

import numpy as np

from core.geometry import wrap_angle
from core.sim.paths import AgentPath


class PackedPaths:
    """Paths ``(A,)`` (None: no path) and per-point speed limits concatenated; ``rows`` index agents."""

    def __init__(self, paths: list[AgentPath | None], limits: list[np.ndarray | None] | None = None):
        n = len(paths)
        counts = np.array([0 if p is None else len(p.s) for p in paths], dtype=np.int64)
        self.start = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)
        self.end = self.start + counts                       # one past each path's last point
        self.length = np.array([np.nan if p is None else p.length_m for p in paths])

        def cat(get) -> np.ndarray:
            parts = [np.asarray(get(p, k), dtype=np.float64) for k, p in enumerate(paths) if p is not None]
            return np.concatenate(parts) if parts else np.zeros(0)

        self.s = cat(lambda p, k: p.s)
        self.x = cat(lambda p, k: p.xy[:, 0])
        self.y = cat(lambda p, k: p.xy[:, 1])
        self.heading = cat(lambda p, k: p.heading_unwrapped)
        self.curvature = cat(lambda p, k: p.curvature)
        lim = limits if limits is not None else [None] * n
        self.limit = cat(lambda p, k: lim[k] if lim[k] is not None else np.full(len(p.s), np.nan))
        # One sorted search key for all paths: each path's arc shifted by its own power-of-two block
        # (longer than any path), so one searchsorted finds the segment on every path at once. The shift
        # may round a key onto its neighbour's; the exact comparison in _right/_left undoes that.
        longest = np.nanmax(self.length) if np.isfinite(self.length).any() else 1.0
        self._block = 2.0 ** np.ceil(np.log2(longest + 2.0))
        self._base = np.arange(n) * self._block
        self._key = self.s + np.repeat(self._base, counts)

    def _right(self, rows: np.ndarray, s: np.ndarray) -> np.ndarray:
        """Flat index j of the last path point with s_j <= s (np.interp's segment); s (R, W) within [0, L]."""
        j = np.searchsorted(self._key, s + self._base[rows][:, None], side="right") - 1
        j -= self.s[j] > s
        return np.clip(j, self.start[rows][:, None], self.end[rows][:, None] - 1)

    def left(self, rows: np.ndarray, s: np.ndarray) -> np.ndarray:
        """Flat index of the first path point with s_j >= s (``np.searchsorted(path.s, s)`` clipped to the
        path), s (R, W) within [0, L]."""
        i = np.searchsorted(self._key, s + self._base[rows][:, None], side="left")
        i = np.minimum(i, self.end[rows][:, None] - 1)
        i += self.s[i] < s
        return np.clip(i, self.start[rows][:, None], self.end[rows][:, None] - 1)

    def at(self, rows: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``AgentPath.at`` of each row's path: positions (R, W, 2) and headings (R, W) at arc lengths s (R, W)."""
        s = np.clip(s, 0.0, self.length[rows][:, None])
        j = self._right(rows, s)
        x, y, h = (self._interp(f, j, s, rows) for f in (self.x, self.y, self.heading))
        return np.stack([x, y], axis=-1), wrap_angle(h)

    def _interp(self, f: np.ndarray, j: np.ndarray, s: np.ndarray, rows: np.ndarray) -> np.ndarray:
        """np.interp's formula (numpy/_core/src/multiarray/compiled_base.c, arr_interp) at segment j."""
        last = j == self.end[rows][:, None] - 1
        nxt = np.where(last, j, j + 1)
        xs, xn, fs, fn = self.s[j], self.s[nxt], f[j], f[nxt]
        with np.errstate(invalid="ignore", divide="ignore"):
            slope = (fn - fs) / (xn - xs)
            out = slope * (s - xs) + fs
            bad = np.isnan(out)
            if bad.any():                       # "if we get nan in one direction, try the other"
                out = np.where(bad, slope * (s - xn) + fn, out)
                out = np.where(np.isnan(out) & bad & (fs == fn), fs, out)
        return np.where(last | (xs == s), fs, out)
