"""Challenge labels without human labellers: events in a reference planner's closed-loop rollout.

The paper simulates a planning agent on logged data, asks labellers when "a realistic collision or close call"
happened, and marks the time steps within +-3 s of it positive. Here the labeller is a rule, stated once:

* **collision** at step t: the AV's box overlaps a valid agent's box (the collision metric's test,
  ``core.metrics.checks.ego_overlaps``: SAT, touching counts);
* **close call** at step t: the AV's box grown by ``CLOSE_CALL_GAP_M`` = 0.5 m on every side (length and width
  + 1 m) overlaps a valid agent's box, i.e. the boxes come within 0.5 m along both of the AV's axes (a box gap
  below 0.5 m; diagonally, near a corner, up to 0.5 sqrt 2 = 0.71 m). A collision is a close call too.

Evaluated steps are the rollout's ``CURRENT_STEP .. T-1`` (t0 and the 9 s future, 136 steps). A step is
**positive** when an event step lies within ``WINDOW_S`` = 3 s (45 steps) of it, either side. A segment is
positive when any of its steps is (equivalently: an event happened in its 9 s); its ``positive_fraction`` is
the share of positive steps (reported, not trained on: the classifier sees the scene at t0 only).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from core.metrics.checks import ego_overlaps
from core.scene import CURRENT_STEP, DT_S, Segment

WINDOW_S = 3.0
WINDOW_STEPS = round(WINDOW_S / DT_S)         # 45
CLOSE_CALL_GAP_M = 0.5


@dataclass(frozen=True)
class SegmentLabels:
    """collision / close_call / positive: (T',) bool over the evaluated steps (index 0 = t0)."""

    collision: np.ndarray
    close_call: np.ndarray
    positive: np.ndarray

    @property
    def label(self) -> bool:
        return bool(self.positive.any())

    @property
    def positive_fraction(self) -> float:
        return float(self.positive.mean())


def event_steps(rollout: Segment, start_step: int = CURRENT_STEP,
                gap_m: float = CLOSE_CALL_GAP_M) -> tuple[np.ndarray, np.ndarray]:
    """(collision (T',), close call (T',)) bool at steps ``start_step .. T-1`` of a rollout."""
    e = rollout.ego_index
    boxes = rollout.agents.boxes()[:, start_step:].astype(np.float64)       # (A, T', 5)
    valid = rollout.agents.valid[:, start_step:]
    others = np.arange(rollout.agents.num_agents) != e
    ego = boxes[e]
    grown = ego.copy()
    grown[:, 2:4] += 2.0 * gap_m
    collision = ego_overlaps(ego, boxes[others], valid[others]).any(axis=0)
    close = ego_overlaps(grown, boxes[others], valid[others]).any(axis=0)
    return np.asarray(collision), np.asarray(close | collision)


def dilate(events: np.ndarray, window_steps: int = WINDOW_STEPS) -> np.ndarray:
    """(T,) bool: steps within ``window_steps`` of an event step (either side, inclusive)."""
    events = np.asarray(events, dtype=bool)
    if events.ndim != 1:
        raise ValueError(f"events must be (T,), got {events.shape}")
    if window_steps < 0:
        raise ValueError("window_steps must be >= 0")
    hits = np.flatnonzero(events)
    if len(hits) == 0:
        return np.zeros_like(events)
    t = np.arange(len(events))
    # distance of every step to its nearest event step
    k = np.clip(np.searchsorted(hits, t), 1, len(hits)) - 1
    nearest = np.minimum(np.abs(t - hits[k]), np.abs(t - hits[np.minimum(k + 1, len(hits) - 1)]))
    return nearest <= window_steps


def segment_labels(rollout: Segment, start_step: int = CURRENT_STEP, gap_m: float = CLOSE_CALL_GAP_M,
                   window_steps: int = WINDOW_STEPS) -> SegmentLabels:
    collision, close = event_steps(rollout, start_step, gap_m)
    return SegmentLabels(collision=collision, close_call=close, positive=dilate(close, window_steps))
