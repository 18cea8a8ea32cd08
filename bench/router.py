"""Benchmark the router's search kernels on every map, with Lanelet2's C++ router as an outside baseline.

    python bench/router.py --out bench/results/router.json [--pairs 500] [--towns carla_Town04 ...]

Per map: build the lane graph and a ``Router(cost="time")`` (timed: that is the preprocessing, landmarks
included), draw ``--pairs`` random waypoint pairs that are connected (seeded; a pair is redrawn when the
search finds no route), warm the numba kernels up, then time every query of dijkstra, astar, alt and
bidirectional_alt with ``time.perf_counter`` around ``Router.shortest_path`` (so the Python call and the
kernel's per-query array set-up are included). All four must return the same cost; mismatches are
counted and must be 0.

Lanelet2 baseline: the same pairs mapped to their lanes, ``RoutingGraph.shortestPath(to_lane, from_lane)``
(reversed: the CARLA files' bounds run against traffic), travel-time cost (routing cost id 1), no lane
changes. It is NOT like-for-like: it searches a lane-level graph (hundreds of nodes, not thousands of
waypoints) and cannot change lanes (Lanelet2 finds no neighbours on these files), so its times are a
reference point, not a ratio to quote.

Writes the JSON to ``--out`` and the markdown table next to it (same stem, ``.md``); prints the table.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime as dt
import json
import shlex
import sys
import time
from pathlib import Path

import _machine  # bench/_machine.py: shared by every benchmark
import numpy as np

METHODS = ("dijkstra", "astar", "alt", "bidirectional_alt")
DEFAULT_MAPS = (
    "carla_Town01", "carla_Town02", "carla_Town03", "carla_Town04", "carla_Town06", "carla_Town07",
    "carla_Town10HD", "synthetic_grid",
)
PURE_PYTHON_PAIRS = 30         # uncompiled kernel on this many pairs per map (it is ~20x slower)
LANELET2_COST_ID = 1            # RoutingCostTravelTime, to match cost="time"
GOAL = {"map": "carla_Town04", "method": "bidirectional_alt", "max_p50_ms": 1.0, "max_settled_ratio": 0.2}


def machine_info() -> dict:
    return _machine.machine_info("numba", "scipy", "lanelet2")


def draw_pairs(router, num_nodes: int, count: int, rng: np.random.Generator) -> tuple[list, int]:
    """``count`` (s, t) pairs with s != t and a finite route; returns (pairs, rejected draws)."""
    pairs, rejected = [], 0
    while len(pairs) < count:
        s, t = (int(x) for x in rng.integers(num_nodes, size=2))
        if s == t:
            continue
        cost, _, _ = router.shortest_path(s, t, "bidirectional_alt")
        if np.isfinite(cost):
            pairs.append((s, t))
        else:
            rejected += 1
        if rejected > 50 * count:
            raise RuntimeError(f"could not draw {count} connected pairs ({rejected} rejected)")
    return pairs, rejected


def time_queries(fn, pairs) -> tuple[np.ndarray, list]:
    times = np.empty(len(pairs))
    out = []
    for i, (s, t) in enumerate(pairs):
        t0 = time.perf_counter()
        res = fn(s, t)
        times[i] = time.perf_counter() - t0
        out.append(res)
    return times, out


def bench_map(map_id: str, n_pairs: int, seed: int, config) -> dict:
    from core.maps import load_map
    from core.routing import LaneGraph, Router

    t0 = time.perf_counter()
    road_map = load_map(map_id)
    t1 = time.perf_counter()
    graph = LaneGraph(road_map, config)
    t2 = time.perf_counter()
    router = Router(graph, cost="time")
    t3 = time.perf_counter()

    rng = np.random.default_rng(seed)
    pairs, rejected = draw_pairs(router, graph.num_nodes, n_pairs, rng)
    for m in METHODS:      # warm-up: numba compilation / cache load, first-touch of the graph arrays
        for s, t in pairs[:3]:
            router.shortest_path(s, t, m)

    results: dict[str, dict] = {}
    costs: dict[str, np.ndarray] = {}
    settled: dict[str, np.ndarray] = {}
    times_ms: dict[str, np.ndarray] = {}
    for m in METHODS:
        times, outs = time_queries(lambda s, t, m=m: router.shortest_path(s, t, m), pairs)
        times_ms[m] = times * 1e3
        costs[m] = np.array([o[0] for o in outs])
        settled[m] = np.array([o[2] for o in outs], dtype=np.float64)
    ref_ms, ref_settled = np.median(times_ms["dijkstra"]), settled["dijkstra"]
    for m in METHODS:
        mismatch = ~np.isclose(costs[m], costs["dijkstra"], rtol=1e-9, atol=1e-9)
        results[m] = {
            "p50_ms": float(np.median(times_ms[m])),
            "p99_ms": float(np.percentile(times_ms[m], 99)),
            "mean_ms": float(np.mean(times_ms[m])),
            "settled_p50": float(np.median(settled[m])),
            "settled_mean": float(np.mean(settled[m])),
            # mean settled over mean Dijkstra settled, and the median of the per-query ratios
            "settled_ratio_vs_dijkstra": float(settled[m].mean() / ref_settled.mean()),
            "settled_ratio_vs_dijkstra_p50_per_query": float(np.median(settled[m] / np.maximum(ref_settled, 1))),
            "p50_time_ratio_vs_dijkstra": float(np.median(times_ms[m]) / ref_ms),
            "cost_mismatches_vs_dijkstra": int(mismatch.sum()),
        }

    # The same bidirectional ALT uncompiled (numba's .py_func) on the first pairs: the reason core uses numba.
    from core.routing.search import bidirectional_alt

    sub = pairs[:PURE_PYTHON_PAIRS]
    py_times, py_outs = time_queries(
        lambda s, t: bidirectional_alt.py_func(*router.fwd, *router.rev, s, t, router.d_from, router.d_to), sub)
    nb_times, _ = time_queries(
        lambda s, t: bidirectional_alt(*router.fwd, *router.rev, s, t, router.d_from, router.d_to), sub)
    pure_python = {"pairs": len(sub), "p50_ms": float(np.median(py_times) * 1e3),
                   "numba_p50_ms": float(np.median(nb_times) * 1e3),
                   "numba_speedup": float(np.median(py_times) / np.median(nb_times)),
                   "cost_mismatches": int(sum(not np.isclose(o[0], c) for o, c in
                                              zip(py_outs, costs["bidirectional_alt"][:len(sub)], strict=True)))}

    out = {
        "map_id": map_id,
        "pure_python_bidirectional_alt": pure_python,
        "graph": {
            "lanes": len(road_map.lanes),
            "nodes": int(graph.num_nodes),
            "edges": len(graph.edges.src),
            "csr_edges": len(router.fwd[1]),     # parallel edges collapsed to the cheapest
            "landmarks": len(router.landmarks),
        },
        "preprocessing_s": {
            "map_load": t1 - t0,
            "lane_graph": t2 - t1,
            "router_landmarks": t3 - t2,
            "total_graph_and_router": t3 - t1,
        },
        "pairs": {"count": len(pairs), "rejected_unreachable_draws": rejected, "seed": seed},
        "methods": results,
        "lanelet2": bench_lanelet2(map_id, graph, pairs),
    }
    return out


def bench_lanelet2(map_id: str, graph, pairs) -> dict | None:
    from core.maps.fetch import TOWNS, default_cache_dir
    from core.maps.lanelet_loader import lanelet2_routing_graph

    if map_id not in TOWNS:
        return None
    t0 = time.perf_counter()
    lmap, lgraph = lanelet2_routing_graph(Path(default_cache_dir()) / map_id)
    build_s = time.perf_counter() - t0
    layer = lmap.laneletLayer
    lanelets = {lid: layer[int(lid)] for lid in set(graph.lane.tolist())}
    lane_pairs = [(lanelets[int(graph.lane[s])], lanelets[int(graph.lane[t])]) for s, t in pairs]
    for a, b in lane_pairs[:3]:
        lgraph.shortestPath(b, a, LANELET2_COST_ID, False)
    # Reversed graph: the true route a -> b is Lanelet2's b -> a.
    times, outs = time_queries(lambda a, b: lgraph.shortestPath(b, a, LANELET2_COST_ID, False), lane_pairs)
    ms = times * 1e3
    return {
        "note": "lane-level graph (a coarser graph than our waypoints) and no lane changes: not like-for-like",
        "routing_cost_id": LANELET2_COST_ID,
        "graph_build_s": build_s,
        "lanelets": len(layer),
        "p50_ms": float(np.median(ms)),
        "p99_ms": float(np.percentile(ms, 99)),
        "mean_ms": float(np.mean(ms)),
        "no_path": int(sum(o is None or len(o) == 0 for o in outs)),
        "same_lane_pairs": int(sum(a.id == b.id for a, b in lane_pairs)),
    }


def markdown(report: dict) -> str:
    lines = [
        f"Command: `{report['command']}`  ",
        f"Date: {report['date']}; machine: {report['machine']['platform']}, "
        f"{report['machine']['cpu_count']} CPUs, Python {report['machine']['python']}, "
        f"numpy {report['machine']['numpy']}, numba {report['machine']['numba']}; "
        f"{report['config']['pairs']} random connected waypoint pairs per map, cost=time.",
        "",
        "| map | nodes | edges | prep s | method | p50 ms | p99 ms | settled p50 | settled mean "
        "| settled vs Dijkstra | p50 time vs Dijkstra | cost mismatches |",
        "|---|---:|---:|---:|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in report["maps"]:
        g, prep = r["graph"], r["preprocessing_s"]["total_graph_and_router"]
        for i, m in enumerate(METHODS):
            x = r["methods"][m]
            head = f"| {r['map_id']} | {g['nodes']} | {g['edges']} | {prep:.2f} |" if i == 0 else "| | | | |"
            lines.append(
                f"{head} {m} | {x['p50_ms']:.3f} | {x['p99_ms']:.3f} | {x['settled_p50']:.0f} | "
                f"{x['settled_mean']:.0f} | {x['settled_ratio_vs_dijkstra']:.3f} | "
                f"{x['p50_time_ratio_vs_dijkstra']:.3f} | {x['cost_mismatches_vs_dijkstra']} |"
            )
        ll = r["lanelet2"]
        if ll is not None:
            lines.append(
                f"| | {ll['lanelets']} lanelets | | {ll['graph_build_s']:.2f} | Lanelet2 shortestPath (lane "
                f"level) | {ll['p50_ms']:.3f} | {ll['p99_ms']:.3f} | | | | | no path: {ll['no_path']} |"
            )
    lines += ["", "| map | bidirectional ALT, pure Python p50 ms | numba p50 ms | numba speed-up |",
              "|---|---:|---:|---:|"]
    for r in report["maps"]:
        q = r["pure_python_bidirectional_alt"]
        lines.append(f"| {r['map_id']} | {q['p50_ms']:.2f} | {q['numba_p50_ms']:.3f} | {q['numba_speedup']:.0f}x |")
    goal = report["goal"]
    lines += [
        "",
        "Lanelet2 rows: its C++ `shortestPath` on the same pairs mapped to lanes (reversed from/to, travel-time "
        "cost, no lane changes). A lane-level graph is far coarser than our waypoint graph, so these times are "
        "a reference, not like-for-like; 'no path' counts pairs our router connects (often via a lane change) "
        "that lane-level routing without lane changes cannot.",
        "",
    ]
    if "p50_ms" in goal:
        lines.append(
            f"Goal ({goal['map']}, {goal['method']}): p50 {goal['p50_ms']:.3f} ms (target <= "
            f"{goal['max_p50_ms']} ms: {'met' if goal['p50_met'] else 'NOT met'}); settled nodes "
            f"{goal['settled_ratio']:.3f} of Dijkstra's (target <= {goal['max_settled_ratio']}: "
            f"{'met' if goal['settled_met'] else 'NOT met'})."
        )
    else:
        lines.append(f"Goal ({goal['map']}, {goal['method']}): not measured ({goal['map']} not benchmarked).")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=Path("bench/results/router.json"))
    ap.add_argument("--pairs", type=int, default=500)
    ap.add_argument("--towns", nargs="+", default=list(DEFAULT_MAPS), help="map ids (default: all)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)

    from core.routing import GraphConfig

    config = GraphConfig(spacing_m=2.0, lane_changes=True)
    started = time.perf_counter()
    maps = []
    for i, map_id in enumerate(args.towns):
        t0 = time.perf_counter()
        maps.append(bench_map(map_id, args.pairs, args.seed + i, config))
        print(f"{map_id}: {time.perf_counter() - t0:.1f} s", file=sys.stderr, flush=True)

    goal_row = next((r for r in maps if r["map_id"] == GOAL["map"]), None)
    goal = dict(GOAL)
    if goal_row is not None:
        x = goal_row["methods"][GOAL["method"]]
        goal.update(p50_ms=x["p50_ms"], settled_ratio=x["settled_ratio_vs_dijkstra"],
                    p50_met=x["p50_ms"] <= GOAL["max_p50_ms"],
                    settled_met=x["settled_ratio_vs_dijkstra"] <= GOAL["max_settled_ratio"])
    report = {
        "command": " ".join(shlex.quote(a) for a in [sys.executable.rsplit("/", 1)[-1], *sys.argv]),
        "date": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
        "machine": machine_info(),
        "config": {
            "pairs": args.pairs,
            "seed": args.seed,
            "maps": args.towns,
            "graph_config": dataclasses.asdict(config),
            "router": {"cost": "time", "lane_changes": True, "num_landmarks": 16, "landmark_seed": 0},
            "methods": list(METHODS),
            "timer": "time.perf_counter around Router.shortest_path, per query",
            "lanelet2_routing_cost_id": LANELET2_COST_ID,
        },
        "maps": maps,
        "goal": goal,
        "total_wall_s": time.perf_counter() - started,
        "total_cost_mismatches": int(sum(r["methods"][m]["cost_mismatches_vs_dijkstra"] for r in maps
                                         for m in METHODS)),
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2) + "\n")
    md = markdown(report)
    args.out.with_suffix(".md").write_text(md)
    print(md)
    return 1 if report["total_cost_mismatches"] else 0


if __name__ == "__main__":
    sys.exit(main())
