"""Closed-loop evaluation of a policy on a test set: roll out, score with the paper's metrics, pool.

A policy is a callable ``policy(segment, route) -> rollout`` returning the segment with the AV's future
(and, for interactive agents, others' futures) replaced by simulated states. ``playback`` returns the log
itself: the expert's own score, the paper's first table row. Learned policies (later issues) plug in
through the same signature.
"""

from __future__ import annotations

import functools
import hashlib
import json
import math
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from core.data.storage import DatasetReader
from core.data.test_sets import TestCase, goal_route, select
from core.errors import PlannerError
from core.maps import load_map
from core.maps.lane_index import LaneIndex
from core.metrics import aggregate, evaluate_segment
from core.routing import LaneGraph
from core.scene import RouteRef, Segment

Policy = Callable[[Segment, RouteRef], Segment]
TABLE_METRICS = ("success", "route_failure", "collision", "offroad", "route_progress_ratio")
REPORT_NAMES = {"route_progress_ratio": "progress_ratio"}      # the report's key for each metric


def playback(segment: Segment, route: RouteRef) -> Segment:
    """The logged expert, unchanged."""
    return segment


def constant_velocity(segment: Segment, route: RouteRef) -> Segment:
    """A sanity baseline, not a planner: the AV keeps its current speed and heading for the whole future.
    It shows what the metrics catch when a policy ignores the road (turns, lights, traffic)."""
    import dataclasses

    from core.scene import CURRENT_STEP, DT_S

    t = segment.agents
    e, c = segment.ego_index, CURRENT_STEP
    steps = np.arange(1, t.num_steps - c) * DT_S
    x, y, h = (np.array(getattr(t, f), dtype=np.float64) for f in ("x", "y", "heading"))
    v = float(t.speed[e, c])
    x[e, c + 1:] = x[e, c] + v * np.cos(h[e, c]) * steps
    y[e, c + 1:] = y[e, c] + v * np.sin(h[e, c]) * steps
    h[e, c + 1:] = h[e, c]
    speed = np.array(t.speed, dtype=np.float64)
    speed[e, c + 1:] = v
    agents = dataclasses.replace(t, x=x, y=y, heading=h, speed=speed)
    return dataclasses.replace(segment, agents=agents)


def rule(segment: Segment, route: RouteRef) -> Segment:
    """The PDM-Closed-style rule planner (``core.planning.rule``) replanning at 5 Hz along ``route``, the
    other agents on their log and forecast at constant velocity (``core.planning.drive``)."""
    from core.planning.drive import drive_rule

    graph, _ = _map_context(segment.map_id)
    _, road_lanes = graph.road_route(route.lane_ids)
    return drive_rule(segment, route, graph.road_map, road_lanes, _fast_lanes(segment.map_id))


POLICIES: dict[str, Policy] = {"playback": playback, "constant_velocity": constant_velocity, "rule": rule}


@functools.lru_cache(maxsize=8)
def _map_context(map_id: str) -> tuple[LaneGraph, LaneIndex]:
    road_map = load_map(map_id)
    return LaneGraph(road_map), LaneIndex(road_map)


@functools.lru_cache(maxsize=8)
def _fast_lanes(map_id: str):
    from core.metrics.lane_query import FastLaneQuery

    return FastLaneQuery(_map_context(map_id)[1])


def _score(reader: DatasetReader, policy: Policy, route: str, cases: list[TestCase]) -> tuple[list, dict[str, int]]:
    rows = []
    per_map: dict[str, int] = {}
    for case in cases:
        seg = reader[case.index]
        goal = goal_route(seg, route)
        graph, index = _map_context(seg.map_id)
        rows.append(evaluate_segment(policy(seg, goal), seg, graph, index, route=goal))
        per_map[seg.map_id] = per_map.get(seg.map_id, 0) + 1
    return rows, per_map


def _score_chunk(root: str, policy_name: str, route: str, cases: list[TestCase]) -> tuple[list, dict[str, int]]:
    """Worker-process entry: built-in policies only (they are importable by name)."""
    return _score(DatasetReader(root), POLICIES[policy_name], route, cases)


BatchPolicy = Callable[[list[Segment], list[RouteRef]], list[Segment]]


def _score_batched(reader: DatasetReader, policy: BatchPolicy, route: str, cases: list[TestCase],
                   batch_size: int) -> tuple[list, dict[str, int]]:
    """Learned policies roll out many segments at once (batched inference), then score each."""
    rows = []
    per_map: dict[str, int] = {}
    for k in range(0, len(cases), batch_size):
        segs = [reader[c.index] for c in cases[k:k + batch_size]]
        goals = [goal_route(s, route) for s in segs]
        for seg, goal, rollout in zip(segs, goals, policy(segs, goals), strict=True):
            graph, index = _map_context(seg.map_id)
            rows.append(evaluate_segment(rollout, seg, graph, index, route=goal))
            per_map[seg.map_id] = per_map.get(seg.map_id, 0) + 1
    return rows, per_map


def evaluate(reader: DatasetReader, policy_name: str, test_set: str, route: str = "logged",
             limit: int | None = None, seed: int = 0, policy: Policy | None = None, workers: int = 1,
             batch_policy: BatchPolicy | None = None, batch_size: int = 32) -> dict:
    """Score ``policy`` (or the named built-in, or a ``batch_policy`` such as a trained run) on ``test_set``;
    returns the report dict. ``workers`` > 1 scores built-in policies in that many processes
    (order-independent: the pooled numbers are the same)."""
    if policy is None and batch_policy is None:
        if policy_name not in POLICIES:
            raise PlannerError(f"unknown policy {policy_name!r}; built in: {', '.join(POLICIES)} "
                               "(a trained run directory needs the training extra)")
        policy = POLICIES[policy_name]
    t0 = time.perf_counter()
    cases: list[TestCase] = select(reader, test_set, limit=limit, seed=seed)
    if route == "novel" and test_set != "route_generalization":
        cases = [c for c in cases if reader[c.index].alternative_routes]
    if not cases:
        raise PlannerError(f"test set {test_set!r} is empty in {reader.root}")
    per_map: dict[str, int]
    if batch_policy is not None:
        rows, per_map = _score_batched(reader, batch_policy, route, cases, batch_size)
    elif workers > 1 and policy_name in POLICIES:
        from concurrent.futures import ProcessPoolExecutor

        chunks = [cases[k::workers] for k in range(workers)]
        with ProcessPoolExecutor(workers) as pool:
            parts = list(pool.map(_score_chunk, [str(reader.root)] * workers, [policy_name] * workers,
                                  [route] * workers, chunks))
        rows = [r for part in parts for r in part[0]]
        per_map = {}
        for part in parts:
            for k, v in part[1].items():
                per_map[k] = per_map.get(k, 0) + v
    else:
        assert policy is not None
        rows, per_map = _score(reader, policy, route, cases)
    return report_from_rows(policy_name, test_set, route, rows, per_map, reader, cases,
                            time.perf_counter() - t0)


def score_segment(rollout: Segment, logged: Segment, route: RouteRef) -> dict:
    """The registered metrics of one rollout against its log on ``route`` (the map's context cached)."""
    graph, index = _map_context(logged.map_id)
    return evaluate_segment(rollout, logged, graph, index, route=route)


def report_from_rows(policy_name: str, test_set: str, route: str, rows: list, per_map: dict[str, int],
                     reader: DatasetReader, cases: list[TestCase], seconds: float) -> dict:
    """The report dict of per-segment metric rows (``evaluate``'s answer)."""
    pooled = aggregate(rows)
    return {
        "policy": policy_name,
        "test_set": test_set,
        "route": route,
        "n_segments": len(rows),
        "metrics": {REPORT_NAMES.get(k, k): {"mean": _num(v["mean"]), "ci95": _num(v["ci95"]), "n": v["n"]}
                    for k, v in pooled.items()},
        "segments_per_map": dict(sorted(per_map.items())),
        "dataset": {"root": str(reader.root), "dataset_id": reader.dataset_id},
        # which segments were scored: reports with equal digests are comparable row by row (``table``)
        "cases_sha256": hashlib.sha256(json.dumps([c.index for c in cases]).encode()).hexdigest(),
        "seconds": round(seconds, 2),
        "expert": "scripted driver on CARLA towns",
    }


def _num(x) -> float | None:
    return None if x is None or (isinstance(x, float) and math.isnan(x)) else round(float(x), 4)


def table_row(report: dict) -> str:
    cells = []
    for k in TABLE_METRICS:
        m = report["metrics"][REPORT_NAMES.get(k, k)]
        cells.append("n/a" if m["mean"] is None else f"{m['mean']:.2f} ± {(m['ci95'] or 0.0):.2f}")
    return f"| {report['policy']} | " + " | ".join(cells) + " |"


TABLE_HEADER = ("| method | success % | route failure % | collision % | off-road % | route progress ratio % |\n"
                "|---|---:|---:|---:|---:|---:|")


def write_report(report: dict, out: Path, command: str) -> tuple[Path, Path]:
    out.parent.mkdir(parents=True, exist_ok=True)
    report = {**report, "command": command}
    json_path, md_path = out.with_suffix(".json"), out.with_suffix(".md")
    json_path.write_text(json.dumps(report, indent=2) + "\n")
    md = (f"# {report['policy']} on the {report['test_set']} test set, {report['route']} route\n\n"
          f"Command: `{command}`  \nDataset: `{report['dataset']['dataset_id']}` ({report['n_segments']} segments; "
          f"expert = {report['expert']}); mean ± 95 % CI (normal approximation).\n\n"
          f"{TABLE_HEADER}\n{table_row(report)}\n\n"
          f"ADE {report['metrics'].get('ade', {}).get('mean')} m, "
          f"FDE {report['metrics'].get('fde', {}).get('mean')} m; "
          f"segments per map: {report['segments_per_map']}.\n")
    md_path.write_text(md)
    return json_path, md_path


def comparison_table(reports: list[dict], title: str, command: str, notes: str = "") -> tuple[dict, str]:
    """One table (JSON + markdown) from several evaluation reports of the *same* segments: refuses reports
    of different test sets, routes, datasets or segment draws (a row-by-row comparison would be wrong)."""
    if not reports:
        raise PlannerError("no reports to tabulate")
    keys = ("test_set", "route", "n_segments", "cases_sha256")
    ref = reports[0]
    for r in reports[1:]:
        for k in keys:
            if r.get(k) != ref.get(k):
                raise PlannerError(f"report {r['policy']!r} differs from {ref['policy']!r} in {k}: "
                                   f"{r.get(k)!r} != {ref.get(k)!r} (evaluate both on the same segments)")
        if r["dataset"]["dataset_id"] != ref["dataset"]["dataset_id"]:
            raise PlannerError(f"report {r['policy']!r} is on dataset {r['dataset']['dataset_id']}, "
                               f"{ref['policy']!r} on {ref['dataset']['dataset_id']}")
    table = {"title": title, "command": command, **{k: ref[k] for k in keys}, "dataset": ref["dataset"],
             "expert": ref["expert"],
             "rows": [{"policy": r["policy"], "metrics": r["metrics"], "command": r.get("command"),
                       "policy_run": r.get("policy_run")} for r in reports]}
    lines = [f"# {title}", "",
             f"Test set `{ref['test_set']}`, {ref['route']} route, {ref['n_segments']} segments of dataset "
             f"`{ref['dataset']['dataset_id']}` (segment draw `{ref['cases_sha256'][:12]}`, the same for every "
             f"row); expert = {ref['expert']}; other agents on log playback; mean ± 95 % CI.", "",
             TABLE_HEADER, *(table_row(r) for r in reports), ""]
    if notes:
        lines += [notes, ""]
    lines += ["Rows and the commands that made them:", ""]
    lines += [f"- {r['policy']}: `{r.get('command')}`"
              + (f" (trained by `{r['policy_run']['command']}`)" if r.get("policy_run") else "") for r in reports]
    lines += ["", f"Table: `{command}`", ""]
    return table, "\n".join(lines)
