"""Ranking quality and calibration of classifier scores (numpy): ROC-AUC, PR-AUC (average precision), a
reliability table, and the prior correction that undoes positive upsampling."""

from __future__ import annotations

import math

import numpy as np


def _check(scores, labels) -> tuple[np.ndarray, np.ndarray]:
    s = np.asarray(scores, dtype=np.float64).ravel()
    y = np.asarray(labels).ravel().astype(bool)
    if s.shape != y.shape:
        raise ValueError(f"{s.shape} scores for {y.shape} labels")
    if not np.all(np.isfinite(s)):
        raise ValueError("scores must be finite")
    return s, y


def roc_auc(scores, labels) -> float:
    """P(score of a random positive > score of a random negative), ties counting 1/2 (the Mann-Whitney U
    statistic over n_pos * n_neg): average ranks, O(n log n). NaN without both classes."""
    s, y = _check(scores, labels)
    n_pos, n_neg = int(y.sum()), int((~y).sum())
    if n_pos == 0 or n_neg == 0:
        return math.nan
    order = np.argsort(s, kind="mergesort")
    ranks = np.empty(len(s))
    sorted_s = s[order]
    # average 1-based ranks over ties
    starts = np.flatnonzero(np.r_[True, sorted_s[1:] != sorted_s[:-1]])
    ends = np.r_[starts[1:], len(s)]
    for a, b in zip(starts, ends, strict=True):
        ranks[order[a:b]] = 0.5 * (a + 1 + b)
    u = ranks[y].sum() - n_pos * (n_pos + 1) / 2
    return float(u / (n_pos * n_neg))


def average_precision(scores, labels) -> float:
    """PR-AUC as average precision: the mean, over positives, of the precision among all segments scored at
    least as high as that positive (ties share their group's precision). NaN without positives."""
    s, y = _check(scores, labels)
    n_pos = int(y.sum())
    if n_pos == 0:
        return math.nan
    order = np.argsort(-s, kind="mergesort")
    s_sorted, y_sorted = s[order], y[order]
    # cumulative counts at the end of each tie group
    last = np.r_[s_sorted[1:] != s_sorted[:-1], True]
    tp = np.cumsum(y_sorted)[last]
    seen = np.flatnonzero(last) + 1
    pos_in_group = np.diff(np.r_[0, tp])
    return float(np.sum(pos_in_group * tp / seen) / n_pos)


def reliability_table(scores, labels, bins: int = 10) -> list[dict]:
    """Equal-count bins of the score (by rank): per bin its score range, mean score, observed positive
    rate with a 95 % normal-approximation CI, and size."""
    s, y = _check(scores, labels)
    order = np.argsort(s, kind="mergesort")
    rows = []
    for part in np.array_split(order, bins):
        if len(part) == 0:
            continue
        p = float(y[part].mean())
        rows.append({"n": len(part), "score_min": float(s[part].min()), "score_max": float(s[part].max()),
                     "mean_score": float(s[part].mean()), "positive_rate": p,
                     "ci95": 1.96 * math.sqrt(p * (1 - p) / len(part))})
    return rows


def undo_upsampling(p, factor: float) -> np.ndarray:
    """Scores of a model trained with positives repeated ``factor`` times, mapped back to the true prior:
    the odds of an upsampled model are ``factor`` times too high (Bayes), so divide them."""
    if factor <= 0:
        raise ValueError("factor must be > 0")
    p = np.clip(np.asarray(p, dtype=np.float64), 1e-12, 1 - 1e-12)
    odds = p / (1 - p) / factor
    return odds / (1 + odds)
