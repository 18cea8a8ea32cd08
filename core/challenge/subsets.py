"""Difficulty subsets of a test set by challenge score, as in the paper's figure: Low / All / Medium / High.

Cut points are quantiles of the **Unbiased** test set's scores and are applied unchanged to every test set
(the paper's novel-route subsets are different fractions of their set for the same reason):

* Low: score <= q(0.10) — the least challenging ~10 %;
* All: every segment;
* Medium: q(0.88) < score <= q(0.97) — ~9 %;
* High: score > q(0.97) — the top ~3 %.

Low, Medium and High are disjoint (Low lies below Medium's lower cut); All contains them all. The paper's
sizes on its Unbiased set: 8,436 / 82,198 / 7,148 / 2,401 (10.3 / 100 / 8.7 / 2.9 %).
"""

from __future__ import annotations

import numpy as np

SUBSETS = ("Low", "All", "Medium", "High")
QUANTILES = {"low": 0.10, "medium": 0.88, "high": 0.97}


def cut_points(reference_scores) -> dict[str, float]:
    s = np.asarray(reference_scores, dtype=np.float64)
    if s.ndim != 1 or len(s) == 0 or not np.all(np.isfinite(s)):
        raise ValueError("reference scores must be a non-empty finite (N,) array")
    return {k: float(np.quantile(s, q)) for k, q in QUANTILES.items()}


def subset_masks(scores, cuts: dict[str, float]) -> dict[str, np.ndarray]:
    """``{subset: (N,) bool}`` for ``scores`` under ``cuts`` (``cut_points``)."""
    s = np.asarray(scores, dtype=np.float64)
    if not cuts["low"] <= cuts["medium"] <= cuts["high"]:
        raise ValueError(f"cut points must be ordered, got {cuts}")
    return {"Low": s <= cuts["low"], "All": np.ones(len(s), bool),
            "Medium": (s > cuts["medium"]) & (s <= cuts["high"]), "High": s > cuts["high"]}
