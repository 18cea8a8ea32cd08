"""The paper's three test sets (and our unseen-town set), drawn from a dataset's held-out splits.

* unbiased: random test-split segments.
* route_generalization: test segments where the router gives at least two distinct routes; the *novel*
  route is the first alternative (a route that is not the logged one), the *logged* route the expert's.
* interactive: test segments with at least 8 fully observed road users besides the AV; the 8 closest to
  the AV's logged trajectory (minimum distance over the segment) are marked for replacement by
  interactive agents.
* unseen_town: segments of the held-out town (Town10HD), never in train or val. Not in the paper.
* validation: random val-split segments: checkpoint selection during training (``planner train``), never a
  reported test result.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from core.data.reader import DatasetReader
from core.errors import PlannerError
from core.scene import RouteRef, Segment

TEST_SETS = ("unbiased", "route_generalization", "interactive", "unseen_town", "validation")
SPLIT_OF = {"unseen_town": "unseen_town", "validation": "val"}       # the rest draw from "test"
ROUTE_CHOICES = ("logged", "novel")
INTERACTIVE_AGENTS = 8


@dataclass(frozen=True)
class TestCase:
    index: int                               # global index in the dataset
    interactive_agents: tuple[int, ...] = ()  # rows to hand to interactive agents (interactive set)


def select(reader: DatasetReader, test_set: str, limit: int | None = None, seed: int = 0) -> list[TestCase]:
    """The cases of ``test_set`` in a seeded random order, at most ``limit`` of them."""
    if test_set not in TEST_SETS:
        raise PlannerError(f"unknown test set {test_set!r}; known: {', '.join(TEST_SETS)}")
    split = SPLIT_OF.get(test_set, "test")
    order = np.random.default_rng(seed).permutation(reader.split_indices(split))
    cases: list[TestCase] = []
    for i in order.tolist():
        if limit is not None and len(cases) >= limit:
            break
        if test_set in ("unbiased", "unseen_town", "validation"):
            cases.append(TestCase(i))
            continue
        seg = reader[i]
        if test_set == "route_generalization" and seg.alternative_routes:
            cases.append(TestCase(i))
        elif test_set == "interactive":
            chosen = interactive_agents(seg)
            if chosen:
                cases.append(TestCase(i, chosen))
    return cases


def interactive_agents(seg: Segment, count: int = INTERACTIVE_AGENTS) -> tuple[int, ...]:
    """The ``count`` fully observed agents closest to the AV's logged trajectory, or () if too few."""
    e = seg.ego_index
    rows = np.flatnonzero(seg.fully_observed & (np.arange(seg.agents.num_agents) != e))
    if len(rows) < count:
        return ()
    xy = seg.agents.xy
    closest = np.linalg.norm(xy[rows] - xy[e][None], axis=-1).min(axis=1)
    return tuple(int(r) for r in rows[np.argsort(closest, kind="stable")[:count]])


def goal_route(seg: Segment, choice: str) -> RouteRef:
    if choice == "logged":
        return seg.logged_route
    if choice == "novel":
        if not seg.alternative_routes:
            raise PlannerError(f"segment {seg.segment_id} has no novel route (no alternatives)")
        return seg.alternative_routes[0]
    raise PlannerError(f"unknown route choice {choice!r}; known: {', '.join(ROUTE_CHOICES)}")
