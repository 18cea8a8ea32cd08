"""Every agent's reference path in one set of flat arrays, so that the simulator reads the paths of all its
agents in one compiled call per step instead of one ``AgentPath.at`` per agent (the Python loop was most of
a step's cost).

The lookups (``core.sim.kernels``) repeat, element by element, the arithmetic of ``np.interp`` and
``np.searchsorted`` on each agent's own path, so the results are bit-equal to the per-agent calls (the
data generator runs on this world: its datasets must not change; ``tests/test_sim_vectorised.py``).
"""

from __future__ import annotations

import numpy as np

from core.sim import kernels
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

    def at(self, rows: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``AgentPath.at`` of each row's path: positions (R, W, 2) and headings (R, W) at arc lengths s (R, W)."""
        x, y, h = kernels.path_at(self.s, self.x, self.y, self.heading, self.start[rows], self.end[rows],
                                  self.length[rows], np.ascontiguousarray(s, dtype=np.float64))
        return np.stack([x, y], axis=-1), h
