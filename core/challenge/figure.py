"""Success rate per difficulty subset (the paper's "Logged Route vs. Novel Route success rate for different
challenge levels" figure), from ``planner eval`` reports' per-segment results and challenge scores.

Left panel: the Unbiased set, logged route; right panel: the Route Generalization set, novel route. Cut points
come from the Unbiased scores (``core.challenge.subsets``). Each cell: mean success +- 95 % CI (normal
approximation, as the paper's tables; 0 width at 0 % or 100 %) over the report's segments in that subset.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from core.challenge.scoring import roc_auc
from core.challenge.subsets import QUANTILES, SUBSETS, cut_points, subset_masks
from core.errors import PlannerError

PANELS = (("logged", "unbiased", "Unbiased set, logged route"),
          ("novel", "route_generalization", "Route Generalization set, novel route"))


def _rate(values: np.ndarray) -> dict:
    n = len(values)
    if n == 0:
        return {"n": 0, "success": None, "ci95": None}
    p = float(values.mean())
    return {"n": n, "success": 100 * p, "ci95": 100 * 1.96 * math.sqrt(p * (1 - p) / n)}


def panel_rows(scores: dict, reports: list[dict], cuts: dict[str, float], route: str, test_set: str) -> dict:
    """Per policy and subset: success over the report's segments in the subset (+ the set's subset sizes)."""
    if scores["test_set"] != test_set:
        raise PlannerError(f"{route} panel needs {test_set} scores, got {scores['test_set']}")
    score_of = dict(zip(scores["index"], scores["score"], strict=True))
    all_scores = np.asarray(scores["score"], np.float64)
    sizes = {k: int(m.sum()) for k, m in subset_masks(all_scores, cuts).items()}
    rows = []
    for r in reports:
        if (r["test_set"], r["route"]) != (test_set, route):
            raise PlannerError(f"report {r['policy']!r} is {r['test_set']}/{r['route']}, the panel {test_set}/{route}")
        if r["dataset"]["dataset_id"] != scores["dataset_id"]:
            raise PlannerError(f"report {r['policy']!r} is on dataset {r['dataset']['dataset_id']}, the scores on "
                               f"{scores['dataset_id']}")
        seg = r.get("per_segment")
        if not seg:
            raise PlannerError(f"report {r['policy']!r} has no per-segment results (rerun planner eval)")
        missing = [i for i in seg["index"] if i not in score_of]
        if missing:
            raise PlannerError(f"report {r['policy']!r}: {len(missing)} segments without a score")
        s = np.array([score_of[i] for i in seg["index"]], np.float64)
        ok = np.asarray(seg["success"], bool)
        masks = subset_masks(s, cuts)
        rows.append({"policy": r["policy"], "n_segments": r["n_segments"], "cases_sha256": r["cases_sha256"],
                     "command": r.get("command"), "policy_run": r.get("policy_run"),
                     "subsets": {k: _rate(ok[masks[k]]) for k in SUBSETS},
                     # does the score rank this policy's own failures / collisions on this set? (NaN: none)
                     "score_auc": {"failure": roc_auc(s, ~ok),
                                   "collision": roc_auc(s, np.asarray(seg["collision"], bool))
                                   if "collision" in seg else math.nan}})
    return {"route": route, "test_set": test_set, "dataset_id": scores["dataset_id"], "subset_sizes": sizes,
            "n_scored": len(all_scores), "rows": rows}


def _auc(x: float) -> str:
    return "n/a" if x is None or math.isnan(x) else f"{x:.3f}"


def _cell(c: dict) -> str:
    return "n/a" if c["success"] is None else f"{c['success']:.1f} ± {c['ci95']:.1f} ({c['n']})"


def challenge_figure(scores_logged: dict, scores_novel: dict, logged: list[dict], novel: list[dict], out: Path,
                     command: str) -> tuple[dict, str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cuts = cut_points(scores_logged["score"])
    panels = [panel_rows(scores_logged, logged, cuts, "logged", "unbiased"),
              panel_rows(scores_novel, novel, cuts, "novel", "route_generalization")]
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.6), sharey=True)
    for ax, panel, (_, _, title) in zip(axes, panels, PANELS, strict=True):
        k = len(panel["rows"])
        width = 0.8 / max(k, 1)
        for j, row in enumerate(panel["rows"]):
            xs = np.arange(len(SUBSETS)) + (j - (k - 1) / 2) * width
            ys = [row["subsets"][s]["success"] or 0.0 for s in SUBSETS]
            es = [row["subsets"][s]["ci95"] or 0.0 for s in SUBSETS]
            # the interval drawn within [0, 100] %
            err = [[min(e, y) for e, y in zip(es, ys, strict=True)],
                   [min(e, 100 - y) for e, y in zip(es, ys, strict=True)]]
            ax.bar(xs, ys, width, yerr=err, capsize=3, label=row["policy"] if ax is axes[0] else None)
        ax.set_xticks(np.arange(len(SUBSETS)))
        ax.set_xticklabels([f"{s}\n({panel['subset_sizes'][s]} in set)" for s in SUBSETS])
        ax.set_title(title)
        ax.grid(axis="y", alpha=0.3)
    axes[0].set_ylabel("success rate % (95 % CI)")
    axes[0].set_ylim(0, 105)
    fig.legend(loc="lower center", ncol=max(1, len(panels[0]["rows"])), fontsize=9)
    fig.suptitle("Success by challenge level (subsets by classifier score; cuts from the Unbiased set; "
                 "n per cell in reports/challenge_subsets.md)")
    fig.tight_layout(rect=(0, 0.07, 1, 1))
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120)
    plt.close(fig)
    table = {"command": command, "figure": str(out), "cut_points": cuts, "quantiles": QUANTILES,
             "scores": {"logged": scores_logged.get("command"), "novel": scores_novel.get("command"),
                        "model": scores_logged.get("model")}, "panels": panels}
    lines = ["# Success by challenge level", "",
             f"Figure: `{out}`. Command: `{command}`", "",
             f"Cut points (Unbiased scores' {QUANTILES['low']:.0%} / {QUANTILES['medium']:.0%} / "
             f"{QUANTILES['high']:.0%} quantiles, applied to both sets): Low: score <= {cuts['low']:.4g}; Medium: "
             f"score in ({cuts['medium']:.4g}, {cuts['high']:.4g}]; High: score > {cuts['high']:.4g}; Low, Medium "
             "and High are disjoint, All is the whole evaluated draw. Classifier "
             f"`{scores_logged.get('model')}`; dataset `{scores_logged['dataset_id']}`.", ""]
    for panel, (_, _, title) in zip(panels, PANELS, strict=True):
        sizes = panel["subset_sizes"]
        lines += [f"## {title}", "",
                  "Subset sizes in the whole set: " + ", ".join(
                      f"{s} {sizes[s]} ({100 * sizes[s] / panel['n_scored']:.1f} %)" for s in SUBSETS) + ".", "",
                  "| policy | segments evaluated | " + " | ".join(f"{s} success % (n)" for s in SUBSETS)
                  + " | score ROC-AUC vs its failures / collisions |",
                  "|---|---:|" + "---:|" * len(SUBSETS) + "---:|"]
        lines += [f"| {r['policy']} | {r['n_segments']} | " + " | ".join(_cell(r["subsets"][s]) for s in SUBSETS)
                  + f" | {_auc(r['score_auc']['failure'])} / {_auc(r['score_auc']['collision'])} |"
                  for r in panel["rows"]]
        lines += ["", "Reports:", ""] + [f"- {r['policy']}: `{r['command']}`" for r in panel["rows"]] + [""]
    return table, "\n".join(lines)
