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
import os
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from core.data.reader import DatasetReader
from core.data.test_sets import TestCase, goal_route, select
from core.errors import PlannerError
from core.maps import load_map
from core.maps.lane_index import LaneIndex
from core.metrics import aggregate, evaluate_segment
from core.routing.lane_graph import LaneGraph, lane_graph_for_map
from core.scene import RouteRef, Segment
from core.sim.reactive import AGENT_KINDS, ReactiveAgents, react_to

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


def rule(segment: Segment, route: RouteRef, world: ReactiveAgents | None = None) -> Segment:
    """The PDM-Closed-style rule planner (``core.planning.rule``) replanning at 5 Hz along ``route``, the
    other agents on their log (or reacting to it in ``world``) and forecast at constant velocity
    (``core.planning.drive``)."""
    from core.planning.drive import drive_rule

    graph, _ = _map_context(segment.map_id)
    _, road_lanes = graph.road_route(route.lane_ids)
    return drive_rule(segment, route, graph.road_map, road_lanes, _fast_lanes(segment.map_id), world=world)


POLICIES: dict[str, Policy] = {"playback": playback, "constant_velocity": constant_velocity, "rule": rule}
# Built-ins whose AV reacts to the other agents: they drive inside the reactive world step by step. The
# others decide the AV's future without looking at anyone (open loop), so the agents react to it afterwards.
CLOSED_LOOP = {"rule"}


@functools.lru_cache(maxsize=8)
def _map_context(map_id: str) -> tuple[LaneGraph, LaneIndex]:
    return lane_graph_for_map(map_id), LaneIndex(load_map(map_id))


@functools.lru_cache(maxsize=8)
def _fast_lanes(map_id: str):
    from core.metrics.lane_query import FastLaneQuery

    return FastLaneQuery(_map_context(map_id)[1])


def _world(seg: Segment, case: TestCase, agents: str) -> ReactiveAgents | None:
    """The reactive world of a case (None: every other agent on its log)."""
    if agents == "log":
        return None
    from core.data.episodes import episode_scenario

    return ReactiveAgents(seg, case.interactive_agents, episode_scenario(seg))


def _score(reader: DatasetReader, policy_name: str, policy: Policy, route: str, cases: list[TestCase],
           agents: str = "log") -> tuple[list, dict[str, int]]:
    rows = []
    per_map: dict[str, int] = {}
    for case in cases:
        seg = reader[case.index]
        goal = goal_route(seg, route)
        graph, index = _map_context(seg.map_id)
        world = _world(seg, case, agents)
        if world is None:
            rollout = policy(seg, goal)
        elif policy_name in CLOSED_LOOP:
            rollout = rule(seg, goal, world)
        else:
            rollout = react_to(policy(seg, goal), world)
        rows.append(evaluate_segment(rollout, seg, graph, index, route=goal))
        per_map[seg.map_id] = per_map.get(seg.map_id, 0) + 1
    return rows, per_map


def _score_chunk(root: str, policy_name: str, route: str, cases: list[TestCase],
                 agents: str) -> tuple[list, dict[str, int]]:
    """Worker-process entry: built-in policies only (they are importable by name)."""
    return _score(DatasetReader(root), policy_name, POLICIES[policy_name], route, cases, agents)


# segments, goal routes and (reactive agents) one world per segment or None -> rollouts; for --workers it also
# has ``factory`` (a picklable zero-argument callable that builds it again, in a worker process) and
# ``skip(n)`` (advance its noise stream past n segments' draws)
BatchPolicy = Callable[[list[Segment], list[RouteRef], list[ReactiveAgents | None]], list[Segment]]


def _score_batched_block(root: str, factory: Callable[[], BatchPolicy], route: str, cases: list[TestCase],
                         batch_size: int, agents: str, only: range) -> tuple[list, dict[str, int]]:
    """Worker-process entry for a trained run: its own policy, a contiguous block of the batches."""
    return _score_batched(DatasetReader(root), factory(), route, cases, batch_size, agents, only)


def _score_batched(reader: DatasetReader, policy: BatchPolicy, route: str, cases: list[TestCase],
                   batch_size: int, agents: str = "log", only: range | None = None) -> tuple[list, dict[str, int]]:
    """Learned policies roll out many segments at once (batched inference), then score each. ``only``: the
    batches (by number) to score; the others only advance the policy's noise stream (``skip``), so a worker
    scoring a block draws what one process scoring all of them would."""
    rows = []
    per_map: dict[str, int] = {}
    for b, k in enumerate(range(0, len(cases), batch_size)):
        chunk = cases[k:k + batch_size]
        if only is not None and b not in only:
            if b < only.start:
                policy.skip(len(chunk))  # type: ignore[attr-defined]
            continue
        segs = [reader[c.index] for c in chunk]
        goals = [goal_route(s, route) for s in segs]
        worlds = [_world(s, c, agents) for s, c in zip(segs, chunk, strict=True)]
        for seg, goal, rollout in zip(segs, goals, policy(segs, goals, worlds), strict=True):
            graph, index = _map_context(seg.map_id)
            rows.append(evaluate_segment(rollout, seg, graph, index, route=goal))
            per_map[seg.map_id] = per_map.get(seg.map_id, 0) + 1
    return rows, per_map


def evaluate(reader: DatasetReader, policy_name: str, test_set: str, route: str = "logged",
             limit: int | None = None, seed: int = 0, policy: Policy | None = None, workers: int = 1,
             batch_policy: BatchPolicy | None = None, batch_size: int = 32, agents: str = "log") -> dict:
    """Score ``policy`` (or the named built-in, or a ``batch_policy`` such as a trained run) on ``test_set``;
    returns the report dict. ``workers`` > 1 scores built-in policies in that many processes
    (order-independent: the pooled numbers are the same), and trained runs too (the same draws as one
    process). ``agents``: how the other road users move
    (``core.sim.reactive``): ``log`` playback, or ``scripted`` for the Interactive set's 8 chosen agents."""
    if agents not in AGENT_KINDS:
        raise PlannerError(f"unknown agent kind {agents!r}; known: {', '.join(AGENT_KINDS)}")
    if agents == "learned":
        raise PlannerError("--agents learned: the learned agent policy is not built yet (use log or scripted)")
    if agents != "log" and test_set != "interactive":
        raise PlannerError(f"--agents {agents} controls the Interactive set's 8 chosen agents: use "
                           f"--test-set interactive (got {test_set!r})")
    if agents != "log" and policy is not None and batch_policy is None:
        raise PlannerError(f"--agents {agents} needs a built-in policy or a trained run")
    if policy is None and batch_policy is None:
        if policy_name not in POLICIES:
            raise PlannerError(f"unknown policy {policy_name!r}; built in: {', '.join(POLICIES)} "
                               "(a trained run directory needs the training extra)")
        policy = POLICIES[policy_name]
    t0, cpu0 = time.perf_counter(), _cpu_s()
    cases: list[TestCase] = select(reader, test_set, limit=limit, seed=seed)
    if route == "novel" and test_set != "route_generalization":
        cases = [c for c in cases if reader[c.index].alternative_routes]
    if not cases:
        raise PlannerError(f"test set {test_set!r} is empty in {reader.root}")
    per_map: dict[str, int]
    if batch_policy is not None and workers > 1:
        rows, per_map = _score_batched_in_workers(reader, batch_policy, route, cases, batch_size, agents, workers)
    elif batch_policy is not None:
        rows, per_map = _score_batched(reader, batch_policy, route, cases, batch_size, agents)
    elif workers > 1 and policy_name in POLICIES:
        from concurrent.futures import ProcessPoolExecutor

        # Each worker takes a contiguous block of the cases in dataset order: an episode's segments are
        # stored together, so with scripted agents each worker re-spawns only its own episodes (about a
        # CPU second each on the towns) instead of every worker re-spawning all of them.
        order = sorted(range(len(cases)), key=lambda k: cases[k].index)
        bounds = [len(cases) * w // workers for w in range(workers + 1)]
        blocks = [order[bounds[w]:bounds[w + 1]] for w in range(workers)]
        with ProcessPoolExecutor(workers) as pool:
            parts = list(pool.map(_score_chunk, [str(reader.root)] * workers, [policy_name] * workers,
                                  [route] * workers, [[cases[k] for k in b] for b in blocks], [agents] * workers))
        # back into the cases' order: per-segment rows line up
        rows = [None] * len(cases)
        for block, part in zip(blocks, parts, strict=True):
            for k, row in zip(block, part[0], strict=True):
                rows[k] = row
        per_map = {}
        for part in parts:
            for map_id, n in part[1].items():
                per_map[map_id] = per_map.get(map_id, 0) + n
    else:
        assert policy is not None
        rows, per_map = _score(reader, policy_name, policy, route, cases, agents)
    return report_from_rows(policy_name, test_set, route, rows, per_map, reader, cases,
                            time.perf_counter() - t0, agents=agents, cpu_seconds=_cpu_s() - cpu0,
                            workers=workers)


def _score_batched_in_workers(reader: DatasetReader, policy: BatchPolicy, route: str, cases: list[TestCase],
                              batch_size: int, agents: str, workers: int) -> tuple[list, dict[str, int]]:
    """A trained run in ``workers`` processes, each a contiguous block of the batches in the one-process order:
    the same batches, the same noise, so the same report as one process (tested). Spawned, not forked: the
    parent holds torch's thread pools."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    factory = getattr(policy, "factory", None)
    if factory is None or not hasattr(policy, "skip"):
        raise PlannerError("--workers > 1 needs a policy that can be rebuilt in a worker (a trained run directory)")
    n_batches = -(-len(cases) // batch_size)
    workers = min(workers, n_batches)
    bounds = [n_batches * w // workers for w in range(workers + 1)]
    blocks = [range(bounds[w], bounds[w + 1]) for w in range(workers)]
    with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn")) as pool:
        parts = list(pool.map(_score_batched_block, [str(reader.root)] * workers, [factory] * workers,
                              [route] * workers, [cases] * workers, [batch_size] * workers, [agents] * workers,
                              blocks))
    rows = [row for part in parts for row in part[0]]
    per_map: dict[str, int] = {}
    for part in parts:
        for map_id, n in part[1].items():
            per_map[map_id] = per_map.get(map_id, 0) + n
    return rows, per_map


def score_segment(rollout: Segment, logged: Segment, route: RouteRef) -> dict:
    """The registered metrics of one rollout against its log on ``route`` (the map's context cached)."""
    graph, index = _map_context(logged.map_id)
    return evaluate_segment(rollout, logged, graph, index, route=route)


def report_from_rows(policy_name: str, test_set: str, route: str, rows: list, per_map: dict[str, int],
                     reader: DatasetReader, cases: list[TestCase], seconds: float, agents: str = "log",
                     cpu_seconds: float | None = None, workers: int = 1) -> dict:
    """The report dict of per-segment metric rows (``evaluate``'s answer); ``cpu_seconds``: this process's
    and its finished workers' CPU time (the cost on a shared machine), None where not measured."""
    pooled = aggregate(rows)
    return {
        "policy": policy_name,
        "test_set": test_set,
        "route": route,
        "agents": agents,
        "n_segments": len(rows),
        "metrics": {REPORT_NAMES.get(k, k): {"mean": _num(v["mean"]), "ci95": _num(v["ci95"]), "n": v["n"]}
                    for k, v in pooled.items()},
        "segments_per_map": dict(sorted(per_map.items())),
        "dataset": {"root": str(reader.root), "dataset_id": reader.dataset_id},
        # which segments were scored: reports with equal digests are comparable row by row (``table``)
        "cases_sha256": hashlib.sha256(json.dumps([c.index for c in cases]).encode()).hexdigest(),
        # every scored segment's outcome, in the cases' order: subsets of the draw (e.g. the challenge
        # classifier's difficulty levels) are pooled from these without simulating again
        "per_segment": per_segment_columns(rows, cases),
        "seconds": round(seconds, 2),
        # CPU time of this process and its finished workers: the cost on a shared machine, where wall time
        # depends on everyone else's load
        "cpu_seconds": None if cpu_seconds is None else round(cpu_seconds, 2),
        "workers": workers,
        "expert": "scripted driver on CARLA towns",
    }


PER_SEGMENT_METRICS = ("success", "route_failure", "collision", "offroad", "at_fault_collision", "stall")


def per_segment_columns(rows: list, cases: list[TestCase]) -> dict[str, list[int]]:
    """``{"index": dataset indices, metric: 0/1 per segment}`` for the failure metrics, columnar (compact JSON);
    rows and cases in the same order."""
    if len(rows) != len(cases):
        raise ValueError(f"{len(rows)} metric rows for {len(cases)} cases")
    out = {"index": [int(c.index) for c in cases]}
    for name in PER_SEGMENT_METRICS:
        if rows and name in rows[0]:
            out[name] = [int(bool(r[name])) for r in rows]
    return out


def _cpu_s() -> float:
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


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
    md = (f"# {report['policy']} on the {report['test_set']} test set, {report['route']} route, "
          f"{report.get('agents', 'log')} agents\n\n"
          f"Command: `{command}`  \nDataset: `{report['dataset']['dataset_id']}` ({report['n_segments']} segments; "
          f"expert = {report['expert']}); mean ± 95 % CI (normal approximation).\n\n"
          f"{TABLE_HEADER}\n{table_row(report)}\n\n"
          f"ADE {report['metrics'].get('ade', {}).get('mean')} m, "
          f"FDE {report['metrics'].get('fde', {}).get('mean')} m; "
          f"segments per map: {report['segments_per_map']}.\n")
    md_path.write_text(md)
    return json_path, md_path


LAYOUTS = ("table1", "table2", "table3")
# the report field a layout puts side by side (None: one row per report) and its columns' order
_COLUMNS = {"table1": (None, ()), "table2": ("route", ("logged", "novel")),
            "table3": ("agents", AGENT_KINDS)}
_SAME_SEGMENTS = ("test_set", "n_segments", "cases_sha256")


def comparison_table(reports: list[dict], title: str, command: str, notes: str = "",
                     layout: str = "table1") -> tuple[dict, str]:
    """One table (JSON + markdown) from several evaluation reports of the *same* segments: refuses reports
    of different test sets, datasets or segment draws (a row-by-row comparison would be wrong).

    ``table1``: one row per report (route and agents the same for all). ``table2``: one row per policy, its
    logged and novel route reports side by side (the paper's Table 2). ``table3``: one row per policy, its
    reports with log and with reactive agents side by side (the paper's Table 3)."""
    if not reports:
        raise PlannerError("no reports to tabulate")
    if layout not in LAYOUTS:
        raise PlannerError(f"unknown layout {layout!r}; known: {', '.join(LAYOUTS)}")
    column, order = _COLUMNS[layout]
    fixed = tuple(k for k in ("route", "agents") if k != column)
    ref = reports[0]
    for r in reports[1:]:
        for k in _SAME_SEGMENTS + fixed:
            if r.get(k, _DEFAULTS.get(k)) != ref.get(k, _DEFAULTS.get(k)):
                raise PlannerError(f"report {r['policy']!r} differs from {ref['policy']!r} in {k}: "
                                   f"{r.get(k)!r} != {ref.get(k)!r} (evaluate both on the same segments)")
        if r["dataset"]["dataset_id"] != ref["dataset"]["dataset_id"]:
            raise PlannerError(f"report {r['policy']!r} is on dataset {r['dataset']['dataset_id']}, "
                               f"{ref['policy']!r} on {ref['dataset']['dataset_id']}")
    if column is None:
        return _row_table(reports, title, command, notes)
    return _side_by_side(reports, column, order, fixed, title, command, notes, layout)


_DEFAULTS = {"agents": "log"}            # reports made before a field existed


def _row_table(reports: list[dict], title: str, command: str, notes: str) -> tuple[dict, str]:
    ref = reports[0]
    table = {"title": title, "command": command, **{k: ref[k] for k in ("test_set", "route", *_SAME_SEGMENTS[1:])},
             "agents": ref.get("agents", "log"), "dataset": ref["dataset"], "expert": ref["expert"],
             "rows": [{"policy": r["policy"], "metrics": r["metrics"], "command": r.get("command"),
                       "policy_run": r.get("policy_run")} for r in reports]}
    lines = [f"# {title}", "",
             f"Test set `{ref['test_set']}`, {ref['route']} route, {ref['n_segments']} segments of dataset "
             f"`{ref['dataset']['dataset_id']}` (segment draw `{ref['cases_sha256'][:12]}`, the same for every "
             f"row); expert = {ref['expert']}; other agents on {_agents_words(ref.get('agents', 'log'))}; "
             "mean ± 95 % CI.", "",
             TABLE_HEADER, *(table_row(r) for r in reports), ""]
    return table, "\n".join(_footer(lines, reports, notes, command))


def _agents_words(kind: str) -> str:
    return {"log": "log playback", "scripted": "log playback except the Interactive set's 8 chosen agents, "
            "driven by the scripted driver and reacting to the AV"}.get(kind, kind)


def _footer(lines: list[str], reports: list[dict], notes: str, command: str) -> list[str]:
    if notes:
        lines += [notes, ""]
    lines += ["Reports and the commands that made them:", ""]
    lines += [f"- {r['policy']}: `{r.get('command')}`"
              + (f" (trained by `{r['policy_run']['command']}`)" if r.get("policy_run") else "") for r in reports]
    lines += ["", f"Table: `{command}`", ""]
    return lines


def _side_by_side(reports: list[dict], column: str, order: tuple[str, ...], fixed: tuple[str, ...], title: str,
                  command: str, notes: str, layout: str) -> tuple[dict, str]:
    by_policy: dict[str, dict[str, dict]] = {}
    for r in reports:
        cells = by_policy.setdefault(r["policy"], {})
        value = str(r.get(column, _DEFAULTS.get(column)))
        if value in cells:
            raise PlannerError(f"two reports of {r['policy']!r} with {column} {value!r}")
        cells[value] = r
    columns = [c for c in order if any(c in cells for cells in by_policy.values())]
    for policy, cells in by_policy.items():
        missing = [c for c in columns if c not in cells]
        if missing:
            raise PlannerError(f"{layout}: {policy!r} has no report with {column} {', '.join(missing)} "
                               "(every row needs every column)")
    ref = reports[0]
    table = {"title": title, "command": command, "layout": layout, "columns_by": column, "columns": columns,
             **{k: ref.get(k, _DEFAULTS.get(k)) for k in _SAME_SEGMENTS + fixed}, "dataset": ref["dataset"],
             "expert": ref["expert"],
             "rows": [{"policy": p, "policy_run": next(iter(cells.values())).get("policy_run"),
                       "cells": {c: {"metrics": cells[c]["metrics"], "command": cells[c].get("command"),
                                     "seconds": cells[c].get("seconds"), "cpu_seconds": cells[c].get("cpu_seconds"),
                                     "workers": cells[c].get("workers")}
                                 for c in columns}} for p, cells in by_policy.items()]}
    # the paper's Tables 2 and 3 show these four per column (the JSON keeps every metric)
    names = [(k, REPORT_NAMES.get(k, k)) for k in ("success", "route_failure", "collision", "offroad")]
    head = "| method | " + " | ".join(f"{_LABELS[k]} ({c})" for c in columns for k, _ in names) + " |"
    rule = "|---|" + "---:|" * (len(columns) * len(names))
    body = ["| " + p + " | " + " | ".join(_cell(cells[c]["metrics"][n]) for c in columns for _, n in names) + " |"
            for p, cells in by_policy.items()]
    where = ", ".join(f"{k} {table[k]}" if k != "agents" else f"other agents on {_agents_words(table[k])}"
                      for k in fixed)
    lines = [f"# {title}", "",
             f"Test set `{ref['test_set']}`, {where}; {ref['n_segments']} segments of dataset "
             f"`{ref['dataset']['dataset_id']}` (segment draw `{ref['cases_sha256'][:12]}`, the same for every "
             f"cell); columns by {column}: {', '.join(columns)}; expert = {ref['expert']}; mean ± 95 % CI.", "",
             head, rule, *body, "", "Evaluation cost: wall and CPU seconds of each report (segment selection and map "
             "set-up included; CPU = the process and its workers). The budget column is CPU time per segment "
             "x 2,000 / 2 cores: what 2,000 segments take with `--workers 2` on an otherwise idle 2-core "
             "machine (wall time on a shared one is longer). The per-process set-up (maps, lane graphs, "
             "routers) is in every cell, so on a small run it is an upper bound.", "",
             "| method | " + column + " | segments | workers | wall s | CPU s | CPU s / segment | "
             "2,000 segments, 2 cores |", "|---|---|---:|---:|---:|---:|---:|---:|"]
    for p, cells in by_policy.items():
        for c in columns:
            r = cells[c]
            cpu = r.get("cpu_seconds")
            per = cpu / r["n_segments"] if cpu else None
            lines.append(f"| {p} | {c} | {r['n_segments']} | {r.get('workers', '?')} | {r.get('seconds')} | "
                         f"{'n/a' if cpu is None else cpu} | {'n/a' if per is None else f'{per:.3f}'} | "
                         f"{'n/a' if per is None else f'{per * 2000 / 2 / 60:.1f} min'} |")
    lines.append("")
    models = [(p, next(iter(cells.values())).get("policy_run")) for p, cells in by_policy.items()]
    lines += ["Models:", ""] + [f"- {p}: " + (f"run `{run['dir']}` ({run['checkpoint_file']}, step {run['step']}, "
                                              f"{run['actions']} actions; trained on dataset `{run['dataset_id']}`)"
                                              if run else "no trained model") for p, run in models] + [""]
    return table, "\n".join(_footer(lines, reports, notes, command))


_LABELS = {"success": "success %", "route_failure": "route failure %", "collision": "collision %",
           "offroad": "off-road %", "route_progress_ratio": "progress ratio %"}


def _cell(m: dict) -> str:
    return "n/a" if m["mean"] is None else f"{m['mean']:.2f} ± {(m['ci95'] or 0.0):.2f}"
