"""Rank candidates: valid first, then a score that trades progress against discomfort and likelihood.

    score = progress_m - ACCEL_WEIGHT * accel_rms_mps2 - JERK_WEIGHT * jerk_rms_mps3
            + LIKELIHOOD_WEIGHT * mean_log_prob_per_step

Progress (metres along the route) dominates: a candidate that gets 5 m further wins unless it is much
rougher (1 m/s^2 of rms acceleration costs 2 m, 1 m/s^3 of rms jerk 0.5 m); the policy's own likelihood
(per step, nats) breaks near-ties between similar samples (1 nat per step = 1 m).

Hybrid planning (the policy's samples and the rule planner's proposals in one pool, ``POST /plan`` with
``options.planner = "hybrid"``) ranks every candidate by the same score without the likelihood term: the
rule's proposals have no likelihood, and a term only one source has would tilt the choice between sources.
So among valid candidates the one that gets furthest along the route wins, a stop only when nothing valid
moves; the fallback stop is only built when no candidate of either source is valid.
"""

from __future__ import annotations

import numpy as np

ACCEL_WEIGHT = 2.0
JERK_WEIGHT = 0.5
LIKELIHOOD_WEIGHT = 1.0


def scores(progress_m: np.ndarray, accel_rms_mps2: np.ndarray, jerk_rms_mps3: np.ndarray,
           mean_log_prob: np.ndarray | None) -> np.ndarray:
    """(S,) the score of each candidate (higher is better); ``mean_log_prob`` None: no likelihood term."""
    s = progress_m - ACCEL_WEIGHT * accel_rms_mps2 - JERK_WEIGHT * jerk_rms_mps3
    if mean_log_prob is not None:
        s = s + LIKELIHOOD_WEIGHT * mean_log_prob
    return np.asarray(s, dtype=np.float64)


def hybrid_scores(progress_m: np.ndarray, accel_rms_mps2: np.ndarray, jerk_rms_mps3: np.ndarray) -> np.ndarray:
    """(S,) the score of candidates of any source on one scale (see the module docstring)."""
    return scores(progress_m, accel_rms_mps2, jerk_rms_mps3, None)


def rank(valid: np.ndarray, score: np.ndarray) -> np.ndarray:
    """Candidate indices best first: valid before invalid, then by score (descending), then by index."""
    idx = np.arange(len(score))
    return np.lexsort((idx, -score, ~np.asarray(valid, bool)))
