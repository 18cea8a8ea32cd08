"""How ``planner loadtest`` judges one answer's selected plan (``service.loadtest``): against the logged expert
(ADE/FDE), replayed in the logged scene (collision, off-road), and the spread of the sampled candidates."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from core.scene import CURRENT_STEP, DT_S, Segment
from service.loadtest_client import Snapshot

ADE_HORIZONS_S = (1.0, 3.0, 6.0)
_TIME_EPS_S = 1e-3


def expert_errors(t_s: np.ndarray, xy: np.ndarray, segment: Segment,
                  horizons_s: Sequence[float] = ADE_HORIZONS_S) -> dict[str, float]:
    """ADE/FDE (m) of a plan ``(t_s (T,), xy (T, 2))`` against the logged AV of ``segment``, at each horizon.

    A plan state at time t (after the current state) is compared with the log at step CURRENT_STEP + t/dt.
    ADE@H: mean distance over the plan's states with 0 < t <= H; FDE@H: distance at t = H; NaN when the plan
    does not reach H.
    """
    t_s, xy = np.asarray(t_s, dtype=np.float64), np.asarray(xy, dtype=np.float64)
    future = t_s > _TIME_EPS_S
    steps = CURRENT_STEP + np.rint(t_s[future] / DT_S).astype(np.int64)
    e = segment.ego_index
    keep = steps < segment.agents.num_steps
    steps, pts = steps[keep], xy[future][keep]
    ref = np.stack([segment.agents.x[e, steps], segment.agents.y[e, steps]], axis=-1).astype(np.float64)
    d = np.linalg.norm(pts - ref, axis=-1)
    t = t_s[future][keep]
    out: dict[str, float] = {}
    for h in horizons_s:
        name = f"{h:g}s"
        upto = t <= h + _TIME_EPS_S
        reaches = len(t) > 0 and t.max() >= h - _TIME_EPS_S
        out[f"ade_{name}"] = float(d[upto].mean()) if reaches and upto.any() else math.nan
        at = np.flatnonzero(np.abs(t - h) <= _TIME_EPS_S)
        out[f"fde_{name}"] = float(d[at[0]]) if reaches and len(at) else math.nan
    return out


def replay_checks(t_s: np.ndarray, traj: dict[str, np.ndarray], segment: Segment, index) -> dict[str, bool]:
    """Collision and off-road of a plan in the logged scene: the AV's box (its logged size) along the plan
    against every other agent's logged box at the same step (``core.metrics.checks.ego_overlaps``) and
    against the drivable surface (``offroad_steps`` with ``index``, a ``LaneIndex`` of the segment's map).

    The logged agents do not react to the plan, so a plan slower than the expert may be hit from behind by
    a follower that was following the logged AV: ``collision_front`` counts only first contacts with an
    agent whose centre is ahead of the AV's (positive along its heading), the plan driving into someone."""
    from core.metrics.checks import ego_overlaps, offroad_steps

    t_s = np.asarray(t_s, dtype=np.float64)
    future = t_s > _TIME_EPS_S
    steps = CURRENT_STEP + np.rint(t_s[future] / DT_S).astype(np.int64)
    keep = steps < segment.agents.num_steps
    steps = steps[keep]
    a = segment.agents
    e = segment.ego_index
    ego = np.stack([traj["x"][future][keep], traj["y"][future][keep], a.length[e, steps], a.width[e, steps],
                    traj["heading"][future][keep]], axis=-1)                                   # (T, 5)
    others = np.arange(a.num_agents) != e
    other_boxes = a.boxes()[others][:, steps]                                                  # (A, T, 5)
    other_valid = a.valid[others][:, steps]
    hits = ego_overlaps(ego, other_boxes, other_valid)                                         # (A, T)
    front = False
    if hits.any():
        t_first = int(np.flatnonzero(hits.any(axis=0))[0])
        rel = other_boxes[hits[:, t_first], t_first, :2] - ego[t_first, :2]                   # (hit, 2)
        h = ego[t_first, 4]
        front = bool(np.any(rel[:, 0] * np.cos(h) + rel[:, 1] * np.sin(h) > 0.0))
    return {"collision": bool(hits.any()), "collision_front": front,
            "offroad": bool(offroad_steps(ego, index).any())}


def mean_pairwise_distance(points: np.ndarray) -> float:
    """Mean Euclidean distance over all unordered pairs of ``points (N, 2)``; NaN for N < 2."""
    p = np.asarray(points, dtype=np.float64)
    if len(p) < 2:
        return math.nan
    d = np.linalg.norm(p[:, None] - p[None], axis=-1)
    iu = np.triu_indices(len(p), k=1)
    return float(d[iu].mean())


def snapshot_quality(summary: dict, snap: Snapshot, index) -> dict[str, float | bool]:
    """The per-snapshot trajectory metrics of one answer (see the module docstring)."""
    row: dict[str, float | bool] = {
        "valid_fraction": summary["num_valid"] / summary["num_samples"] if summary["num_samples"] else math.nan,
        "fallback": summary["fallback"],
        "selected_valid": summary["selected_valid"],
        "diversity_final_m": mean_pairwise_distance(summary["finals"]),
    }
    sel = summary["selected"]
    if sel is None:
        return row
    row.update(expert_errors(sel["t_s"], np.stack([sel["x"], sel["y"]], axis=-1), snap.segment))
    row.update({f"replay_{k}": v for k, v in replay_checks(sel["t_s"], sel, snap.segment, index).items()})
    # the same replay of the logged expert over the same times: what the log itself scores (its collisions with
    # logged traffic, its off-road corners), the reference the plan's numbers are read against
    a, e = snap.segment.agents, snap.segment.ego_index
    steps = np.clip(CURRENT_STEP + np.rint(sel["t_s"] / DT_S).astype(np.int64), 0, a.num_steps - 1)
    logged = {"x": a.x[e, steps], "y": a.y[e, steps], "heading": a.heading[e, steps]}
    row.update({f"expert_replay_{k}": v for k, v in replay_checks(sel["t_s"], logged, snap.segment, index).items()})
    return row
