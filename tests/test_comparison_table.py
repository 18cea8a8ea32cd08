"""core.evaluation.comparison_table: rows only from reports of the same segments."""

from __future__ import annotations

import pytest

from core.errors import PlannerError
from core.evaluation import REPORT_NAMES, TABLE_METRICS, comparison_table


def _report(policy: str, success: float, sha: str = "a" * 64, n: int = 10, dataset: str = "d1") -> dict:
    metrics = {REPORT_NAMES.get(k, k): {"mean": success if k == "success" else 1.0, "ci95": 0.5, "n": n}
               for k in TABLE_METRICS}
    return {"policy": policy, "test_set": "unbiased", "route": "logged", "n_segments": n, "cases_sha256": sha,
            "metrics": metrics, "dataset": {"root": "x", "dataset_id": dataset}, "expert": "scripted",
            "command": f"planner eval --policy {policy}"}


def test_rows_in_order_with_their_numbers_and_commands():
    table, md = comparison_table([_report("playback", 99.5), _report("bc", 7.25)], "T1", "planner table ...")
    assert [r["policy"] for r in table["rows"]] == ["playback", "bc"]
    rows = [line for line in md.splitlines() if line.startswith("| playback") or line.startswith("| bc")]
    assert rows[0].startswith("| playback | 99.50 ± 0.50 |") and rows[1].startswith("| bc | 7.25 ± 0.50 |")
    assert "`planner eval --policy bc`" in md and table["cases_sha256"] == "a" * 64


@pytest.mark.parametrize("other", [_report("x", 1.0, sha="b" * 64), _report("x", 1.0, n=11),
                                   _report("x", 1.0, dataset="d2")])
def test_refuses_reports_of_different_segments(other):
    with pytest.raises(PlannerError, match=r"differs|dataset"):
        comparison_table([_report("playback", 99.0), other], "T1", "cmd")
