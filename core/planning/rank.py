"""Rank candidates: valid first, then a score that trades progress against discomfort and likelihood.

    score = progress_m - ACCEL_WEIGHT * accel_rms_mps2 - JERK_WEIGHT * jerk_rms_mps3
            + LIKELIHOOD_WEIGHT * mean_log_prob_per_step

Progress (metres along the route) dominates: a candidate that gets 5 m further wins unless it is much
rougher (1 m/s^2 of rms acceleration costs 2 m, 1 m/s^3 of rms jerk 0.5 m); the policy's own likelihood
(per step, nats) breaks near-ties between similar samples (1 nat per step = 1 m).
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


def rank(valid: np.ndarray, score: np.ndarray) -> np.ndarray:
    """Candidate indices best first: valid before invalid, then by score (descending), then by index."""
    idx = np.arange(len(score))
    return np.lexsort((idx, -score, ~np.asarray(valid, bool)))
