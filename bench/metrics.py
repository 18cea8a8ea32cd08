"""Benchmark ``core.metrics.evaluate_segment`` on synthetic but realistic segments of a CARLA town.

    PLANNER_MAP_CACHE=/tmp/mapcache python bench/metrics.py --out bench/results/metrics.json \
        [--map carla_Town03] [--segments 48] [--agents 32] [--repeats 3]

Segments: ``--agents`` boxes (4.6 x 2.0 m) x 151 steps (dt = 1/15 s), all valid, every one driving along a
random chain of successor lanes at a constant speed on the lane centerline (5-12 m/s). The AV's chain
is its logged route (lanes and centerline polyline); a few agents drive on the AV's chain ahead of and
behind it, the rest on random chains anywhere in the town. The rollout replaces the AV's future from the
current step: its speed scaled by 0.6-1.4 and a lateral drift ramping to +-3.5 m, so that collisions,
off-road and route failures all occur and no check can short-circuit.

Timed (``time.perf_counter``, best of ``--repeats`` passes over all segments, LaneGraph and LaneIndex
built once beforehand and not timed):
* ``evaluate_segment``: every registered metric, from the Segment pair to the dict -> segments/s;
* its parts: the collision check alone (SAT, ``ego_overlaps``) and the lane queries alone;
* baseline for the collision check, same run: shapely 2 (vectorized GEOS ``intersects`` on the box
  polygons, polygons built from ``box_corners`` inside the timing); results must agree exactly.

Also written: a tolerance sweep (how often the *playback*, i.e. the logged AV on lane centerlines, fails
off-road / route at several tolerances): the evidence behind the chosen defaults.

Writes the JSON to ``--out`` and a markdown table next to it (same stem, ``.md``); prints the table.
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

from core.geometry import box_corners, interpolate_polyline
from core.maps import load_map
from core.maps.lane_index import LaneIndex
from core.metrics import aggregate, evaluate_checks, evaluate_segment, segment_checks
from core.metrics.checks import ego_overlaps
from core.routing import LaneGraph
from core.scene import CURRENT_STEP, DT_S, SEGMENT_STEPS, AgentTrajectories, RouteRef, Segment

CAR_LENGTH_M, CAR_WIDTH_M = 4.6, 2.0


def machine_info() -> dict:
    return _machine.machine_info("scipy", "shapely")


def lane_chain(road_map, rng: np.random.Generator, min_length_m: float,
               start_lane: int | None = None) -> tuple[list[int], np.ndarray]:
    """A random walk over successor lanes from a non-junction lane: (lane ids, centerline polyline (P, 2))."""
    lanes = road_map.lanes
    if start_lane is None:
        starts = [lid for lid, lane in lanes.items() if not lane.is_intersection and lane.length_m > 10.0]
        start_lane = int(rng.choice(starts))
    chain, pts, length = [start_lane], [lanes[start_lane].centerline], lanes[start_lane].length_m
    while length < min_length_m and lanes[chain[-1]].successors:
        nxt = int(rng.choice(lanes[chain[-1]].successors))
        chain.append(nxt)
        pts.append(lanes[nxt].centerline[1:])           # successors start where their predecessor ends
        length += lanes[nxt].length_m
    return chain, np.concatenate(pts)


def drive(polyline: np.ndarray, s_m: np.ndarray, lateral_m: np.ndarray | float = 0.0) -> tuple[np.ndarray, ...]:
    """x, y, heading along a polyline at arc lengths ``s_m``, shifted ``lateral_m`` to the left."""
    xy, h = interpolate_polyline(polyline, s_m)
    lat = np.broadcast_to(np.asarray(lateral_m, dtype=np.float64), h.shape)
    return xy[:, 0] - lat * np.sin(h), xy[:, 1] + lat * np.cos(h), h


def build_pair(road_map, rng: np.random.Generator, num_agents: int, index: int) -> tuple[Segment, Segment]:
    """(logged, rollout) segments as described in the module docstring."""
    t_s = np.arange(SEGMENT_STEPS) * DT_S
    horizon_m = 17.0 * t_s[-1] + 100.0
    cols = {k: np.zeros((num_agents, SEGMENT_STEPS)) for k in ("x", "y", "heading", "speed")}
    ego_chain, ego_line = lane_chain(road_map, rng, horizon_m)
    ego_speed = rng.uniform(5.0, 12.0)
    ego_s0 = 45.0
    for a in range(num_agents):
        if a == 0:
            line, s0, v = ego_line, ego_s0, ego_speed
        elif a <= 4:      # on the AV's chain, ahead or behind at 12-40 m, the AV's speed (no logged collision)
            line, v = ego_line, ego_speed
            s0 = ego_s0 + rng.choice([-1, 1]) * rng.uniform(12.0, 40.0)
        else:
            _, line = lane_chain(road_map, rng, horizon_m)
            s0, v = 5.0, rng.uniform(5.0, 12.0)
        s = s0 + v * t_s
        cols["x"][a], cols["y"][a], cols["heading"][a] = drive(line, s)
        cols["speed"][a] = v
    shape = (num_agents, SEGMENT_STEPS)
    logged_agents = AgentTrajectories(**cols, length=np.full(shape, CAR_LENGTH_M), width=np.full(shape, CAR_WIDTH_M),
                                      valid=np.ones(shape, dtype=bool))
    route = RouteRef(lane_ids=np.asarray(ego_chain, dtype=np.int64), polyline=ego_line.astype(np.float32))
    logged = Segment(
        segment_id=f"bench-{index:04d}", map_id=road_map.map_id, run_id="bench", seed=index, start_step=0,
        agents=logged_agents, agent_ids=np.arange(num_agents, dtype=np.int64),
        agent_type=np.zeros(num_agents, dtype=np.int8), fully_observed=np.ones(num_agents, dtype=bool),
        ego_index=0, light_ids=np.zeros(0, dtype=np.int64), light_states=np.zeros((0, SEGMENT_STEPS), dtype=np.int8),
        logged_route=route,
    )
    # Rollout: the AV's future at a scaled speed with a lateral drift.
    fut = t_s[CURRENT_STEP:] - t_s[CURRENT_STEP]
    s_now = ego_s0 + ego_speed * t_s[CURRENT_STEP]
    s = s_now + rng.uniform(0.6, 1.4) * ego_speed * fut
    lat = rng.uniform(-3.5, 3.5) * fut / fut[-1]
    x, y, h = (c.copy() for c in (cols["x"], cols["y"], cols["heading"]))
    x[0, CURRENT_STEP:], y[0, CURRENT_STEP:], h[0, CURRENT_STEP:] = drive(ego_line, s, lat)
    rollout_agents = AgentTrajectories(x=x, y=y, heading=h, speed=cols["speed"], length=logged_agents.length,
                                       width=logged_agents.width, valid=logged_agents.valid)
    rollout = dataclasses.replace(logged, agents=rollout_agents)
    logged.validate()
    rollout.validate()
    return logged, rollout


def best_of(repeats: int, fn) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def shapely_overlaps(ego_boxes: np.ndarray, other_boxes: np.ndarray, other_valid: np.ndarray) -> np.ndarray:
    import shapely

    ego = shapely.polygons(box_corners(ego_boxes))            # (T,)
    others = shapely.polygons(box_corners(other_boxes))       # (A, T)
    return shapely.intersects(ego[None], others) & other_valid


def surface_check(road_map, index, checks) -> dict:
    """The exact lane test (``LaneIndex.lane_flags``) against shapely on every point the metrics query (AV
    corners and centres), at the off-road tolerance; plus the holes of the lane union."""
    import shapely

    tol = checks[0].offroad_tolerance_m
    pts = np.concatenate([np.concatenate([box_corners(c.ego_boxes).reshape(-1, 2), c.ego_boxes[:, :2],
                                          c.logged_ego_boxes[:, :2]]) for c in checks])
    union = shapely.union_all([shapely.Polygon(lane.polygon) for lane in road_map.lanes.values()])
    geoms = shapely.points(pts)
    outside = shapely.distance(union, geoms)
    signed = np.where(outside > 0, outside, -shapely.distance(union.boundary, geoms))
    ref, clear = signed <= tol, np.abs(signed - tol) > 1e-6
    ours, _ = index.lane_flags(pts, tol)
    parts = getattr(union, "geoms", [union])
    holes = [shapely.Polygon(r) for p in parts for r in p.interiors]
    radius = np.array([shapely.maximum_inscribed_circle(h, 0.01).length for h in holes])
    return {
        "tolerance_m": tol,
        "points": int(clear.sum()),
        "on_road_per_shapely": int(ref[clear].sum()),
        "lane_flags_disagreements": int((ours != ref)[clear].sum()),
        "lane_union_holes": len(holes),
        "holes_inscribed_radius_le_m": {str(r): int((radius <= r).sum()) for r in (0.1, 0.25, 0.5, 1.0, 2.0)},
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--map", default="carla_Town03")
    ap.add_argument("--segments", type=int, default=48)
    ap.add_argument("--agents", type=int, default=32)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=Path("bench/results/metrics.json"))
    args = ap.parse_args(argv)

    road_map = load_map(args.map)
    t0 = time.perf_counter()
    graph, index = LaneGraph(road_map), LaneIndex(road_map)
    setup_s = time.perf_counter() - t0
    rng = np.random.default_rng(args.seed)
    pairs = [build_pair(road_map, rng, args.agents, i) for i in range(args.segments)]

    # Whole evaluation.
    results: list[dict] = []

    def run_all():
        results.clear()
        results.extend(evaluate_segment(r, g, graph, index) for g, r in pairs)

    eval_s = best_of(args.repeats, run_all)
    checks = [segment_checks(r, g, graph, index) for g, r in pairs]

    # Parts: collision (SAT vs shapely) and the lane queries.
    sat_s = best_of(args.repeats, lambda: [ego_overlaps(c.ego_boxes, c.other_boxes, c.other_valid) for c in checks])
    shp_s = best_of(args.repeats, lambda: [shapely_overlaps(c.ego_boxes, c.other_boxes, c.other_valid) for c in checks])
    disagree = sum(int((ego_overlaps(c.ego_boxes, c.other_boxes, c.other_valid)
                        != shapely_overlaps(c.ego_boxes, c.other_boxes, c.other_valid)).sum()) for c in checks)
    pairs_checked = sum(c.other_valid.size for c in checks)

    def lanes_all():
        for c in checks:
            pts = np.concatenate([box_corners(c.ego_boxes).reshape(-1, 2), c.ego_boxes[:, :2],
                                  c.logged_ego_boxes[:, :2]])
            index.lane_flags(pts, c.offroad_tolerance_m, c.road_lanes)

    lanes_s = best_of(args.repeats, lanes_all)
    surface = surface_check(road_map, index, checks)

    # Tolerance sweep on the playback (logged vs logged) and the perturbed rollouts.
    sweep = []
    for tol in (0.0, 0.1, 0.25, 0.5, 1.0):
        play = aggregate(evaluate_checks(segment_checks(g, g, graph, index, route_tolerance_m=tol,
                                                        offroad_tolerance_m=tol),
                                         ["offroad", "route_failure"]) for g, _ in pairs)
        roll = aggregate(evaluate_checks(segment_checks(r, g, graph, index, route_tolerance_m=tol,
                                                        offroad_tolerance_m=tol),
                                         ["offroad", "route_failure"]) for g, r in pairs)
        sweep.append({"tolerance_m": tol, "playback_offroad_pct": play["offroad"]["mean"],
                      "playback_route_failure_pct": play["route_failure"]["mean"],
                      "rollout_offroad_pct": roll["offroad"]["mean"],
                      "rollout_route_failure_pct": roll["route_failure"]["mean"]})

    n = len(pairs)
    out = {
        "command": shlex.join([Path(sys.executable).name, *sys.argv]),
        "created": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
        "machine": machine_info(),
        "config": {"map": args.map, "segments": n, "agents": args.agents, "steps": SEGMENT_STEPS,
                   "evaluated_steps": SEGMENT_STEPS - CURRENT_STEP, "repeats": args.repeats, "seed": args.seed},
        "setup_s": setup_s,
        "evaluate_segment": {"total_s": eval_s, "segments_per_s": n / eval_s, "ms_per_segment": 1e3 * eval_s / n},
        "parts_ms_per_segment": {"collision_sat": 1e3 * sat_s / n, "lane_queries": 1e3 * lanes_s / n},
        "surface_check": surface,
        "collision_baseline": {
            "sat_ms_per_segment": 1e3 * sat_s / n,
            "shapely_ms_per_segment": 1e3 * shp_s / n,
            "speedup_sat_over_shapely": shp_s / sat_s,
            "box_pairs_checked": pairs_checked,
            "disagreements": disagree,
        },
        "rollout_metrics": aggregate(results),
        "tolerance_sweep": sweep,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=2) + "\n")
    md = render_md(out)
    args.out.with_suffix(".md").write_text(md)
    print(md)
    return 0 if disagree == 0 and surface["lane_flags_disagreements"] == 0 else 1


def render_md(r: dict) -> str:
    c, e, b, m = r["config"], r["evaluate_segment"], r["collision_baseline"], r["machine"]
    sc = r["surface_check"]
    lines = [
        "# Metrics benchmark",
        "",
        f"Command: `{r['command']}` ({r['created']})  ",
        f"Machine: {m['platform']}, {m['cpu_affinity']} of {m['cpu_count']} CPUs usable, Python {m['python']}, "
        f"numpy {m['numpy']}, shapely {m['shapely']}, commit {m['git_commit']}{' (dirty)' if m['git_dirty'] else ''}",
        "",
        f"{c['segments']} synthetic segments on {c['map']}: {c['agents']} agents x {c['steps']} steps, "
        f"{c['evaluated_steps']} evaluated steps; best of {c['repeats']} passes.",
        "",
        "| what | ms / segment | segments / s |",
        "|---|---:|---:|",
        f"| `evaluate_segment` (all metrics) | {e['ms_per_segment']:.2f} | {e['segments_per_s']:.1f} |",
        f"| part: collision, SAT (`ego_overlaps`) | {r['parts_ms_per_segment']['collision_sat']:.3f} | |",
        f"| part: lane tests, exact polygons (`LaneIndex.lane_flags`, 6 points / step) | "
        f"{r['parts_ms_per_segment']['lane_queries']:.2f} | |",
        f"| baseline: collision, shapely 2 vectorized `intersects` | {b['shapely_ms_per_segment']:.3f} | |",
        "",
        f"Collision check, SAT over shapely: **{b['speedup_sat_over_shapely']:.1f}x** faster on "
        f"{b['box_pairs_checked']} box pairs, {b['disagreements']} disagreements.",
        "",
        f"Lane tests against shapely (distance to the union of lane polygons <= {sc['tolerance_m']} m) on the "
        f"{sc['points']} AV corner/centre points queried ({sc['on_road_per_shapely']} on the road): "
        f"`LaneIndex.lane_flags` {sc['lane_flags_disagreements']} disagreements.  ",
        f"{r['config']['map']} lane union: {sc['lane_union_holes']} holes; with inscribed radius <= "
        + ", ".join(f"{k} m: {v}" for k, v in sc["holes_inscribed_radius_le_m"].items()) + ".",
        "",
        "Rollout metrics on these segments (sanity, not a result):",
        "",
        "| metric | mean | ci95 | n |",
        "|---|---:|---:|---:|",
    ]
    for name, v in r["rollout_metrics"].items():
        lines.append(f"| {name} | {v['mean']:.2f} {v['unit']} | {v['ci95']:.2f} | {v['n']} |")
    lines += [
        "",
        "Tolerance sweep (failure rates in %, same tolerance for off-road corners and route centre):",
        "",
        "| tolerance (m) | playback off-road | playback route failure | rollout off-road | rollout route failure |",
        "|---:|---:|---:|---:|---:|",
    ]
    for s in r["tolerance_sweep"]:
        lines.append(f"| {s['tolerance_m']:.2f} | {s['playback_offroad_pct']:.1f} | "
                     f"{s['playback_route_failure_pct']:.1f} | {s['rollout_offroad_pct']:.1f} | "
                     f"{s['rollout_route_failure_pct']:.1f} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    raise SystemExit(main())
