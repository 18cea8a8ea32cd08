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


def _cell(policy: str, success: float, **fields) -> dict:
    return {**_report(policy, success), "seconds": 2.0, "cpu_seconds": 3.0, "workers": 2, **fields}


def test_table2_puts_logged_and_novel_side_by_side_per_policy():
    reports = [_cell("playback", 100.0, route="logged"), _cell("playback", 84.0, route="novel"),
               _cell("bc", 50.0, route="novel"), _cell("bc", 60.0, route="logged")]
    table, md = comparison_table(reports, "T2", "planner table --layout table2", layout="table2")
    assert table["columns"] == ["logged", "novel"] and [r["policy"] for r in table["rows"]] == ["playback", "bc"]
    assert table["rows"][1]["cells"]["logged"]["metrics"]["success"]["mean"] == 60.0
    row = next(line for line in md.splitlines() if line.startswith("| bc |"))
    assert row.startswith("| bc | 60.00 ± 0.50 |") and "| 50.00 ± 0.50 |" in row
    assert "success % (logged)" in md and "success % (novel)" in md
    assert "| bc | novel | 10 | 2 | 2.0 | 3.0 | 0.300 | 5.0 min |" in md     # cost: 0.3 s x 2,000 / 2 cores


def test_table3_columns_by_agent_kind_and_the_same_segments_guard():
    reports = [_cell("rule", 90.0, route="novel", agents="log"), _cell("rule", 95.0, route="novel", agents="scripted")]
    table, _ = comparison_table(reports, "T3", "cmd", layout="table3")
    assert table["columns"] == ["log", "scripted"] and table["route"] == "novel"
    with pytest.raises(PlannerError, match="differs"):
        comparison_table([*reports[:1], _cell("rule", 95.0, route="novel", agents="scripted", cases_sha256="c" * 64)],
                         "T3", "cmd", layout="table3")
    with pytest.raises(PlannerError, match="route"):                   # table3 holds the route fixed
        comparison_table([*reports[:1], _cell("rule", 95.0, route="logged", agents="scripted")], "T3", "cmd",
                         layout="table3")
    with pytest.raises(PlannerError, match="every column"):
        comparison_table([*reports, _cell("bc", 1.0, route="novel", agents="log")], "T3", "cmd", layout="table3")
    with pytest.raises(PlannerError, match="two reports"):
        comparison_table([*reports, reports[0]], "T3", "cmd", layout="table3")
