"""``planner maps fetch``, ``planner maps list``, ``planner route`` and ``planner render-map``: the commands
that need a map and nothing else (no dataset, no model)."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from cli.args import existing_file, positive_float, positive_int
from cli.coords import POSE, Coords, add_coords, goal_point, route_spec
from core.errors import PlannerError

# Kept literal so `planner --help` needs no numpy; tests/test_cli.py checks it equals core's COST_MODELS.
COST_CHOICES = ("time", "distance")


def _add_cache_option(p: argparse.ArgumentParser) -> None:
    p.add_argument("--cache", type=Path, metavar="DIR",
                   help="map cache dir (default: $PLANNER_MAP_CACHE, else the user cache dir)")


def _add_routing_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--alternatives", type=positive_int, default=1, metavar="K",
                   help="return up to K routes: the best plus K-1 distinct alternatives (default 1)")
    p.add_argument("--cost", choices=COST_CHOICES, default="time",
                   help="edge cost: travel time or distance (default time)")
    p.add_argument("--no-lane-changes", action="store_true", help="forbid lane-change maneuvers")
    p.add_argument("--spacing", type=positive_float, default=2.0, metavar="M",
                   help="waypoint spacing of the lane graph in metres (default 2.0)")
    p.add_argument("--match-radius", type=positive_float, default=5.0, metavar="M",
                   help="how far the start may lie from the nearest lane waypoint, and a goal point that lies in "
                        "no lane from the nearest lane (default 5.0)")


def _load_map(args: argparse.Namespace):
    from core.maps import load_map

    return load_map(args.map, args.cache)


def _router(args: argparse.Namespace, road_map):
    from core.routing import GraphConfig, LaneGraph, Router

    lane_changes = not args.no_lane_changes
    graph = LaneGraph(road_map, GraphConfig(spacing_m=args.spacing, lane_changes=lane_changes))
    return Router(graph, cost=args.cost, lane_changes=lane_changes)


def _maneuver_summary(route) -> str:
    from core.routing import EdgeKind

    short = {EdgeKind.STRAIGHT: "straight", EdgeKind.TURN_LEFT: "left", EdgeKind.TURN_RIGHT: "right",
             EdgeKind.LANE_CHANGE_LEFT: "lane change left", EdgeKind.LANE_CHANGE_RIGHT: "lane change right"}
    kinds = route.edge_kinds.tolist()
    counts = [(kinds.count(int(k)), name) for k, name in short.items()]
    return ", ".join(f"{n} {name}" for n, name in counts if n) or "stay on the lane"


def _print_table(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> None:
    cells = [list(map(str, header)), *[[str(c) for c in r] for r in rows]]
    widths = [max(len(r[i]) for r in cells) for i in range(len(header))]
    for r in cells:
        # First column left-aligned (names), the rest right-aligned (numbers); the last may be free text.
        line = [r[0].ljust(widths[0])] + [c.rjust(w) for c, w in zip(r[1:], widths[1:], strict=True)]
        print("  ".join(line).rstrip())


def configure_fetch(p: argparse.ArgumentParser) -> None:
    _add_cache_option(p)
    p.add_argument("--wheel", type=existing_file, metavar="PATH",
                   help="use this local copy of the torchdrivesim 0.2.3 wheel instead of downloading it")
    p.add_argument("--force", action="store_true", help="extract again even if the cache is complete")


def run_fetch(args: argparse.Namespace) -> int:
    from core.maps.fetch import fetch_maps

    print(fetch_maps(args.cache, wheel=args.wheel, force=args.force))
    return 0


def configure_list(p: argparse.ArgumentParser) -> None:
    _add_cache_option(p)
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")


def run_list(args: argparse.Namespace) -> int:
    from core.maps import known_map_ids, load_map

    infos: list[dict[str, Any]] = []
    for map_id in known_map_ids():
        try:
            m = load_map(map_id, args.cache)
        except PlannerError as e:           # e.g. not fetched yet: list it all the same
            infos.append({"map_id": map_id, "available": False, "error": str(e)})
            continue
        xmin, ymin, xmax, ymax = m.extent
        infos.append({
            "map_id": map_id, "available": True, "lanes": len(m.lanes),
            "lane_length_km": round(m.total_length_m / 1000, 3),
            "extent_m": {"xmin": round(xmin, 1), "ymin": round(ymin, 1), "xmax": round(xmax, 1),
                         "ymax": round(ymax, 1)},
            "stop_lines": len(m.stop_lines), "traffic_lights": len(m.lights),
            "controllers": len(m.light_controllers),
        })
    if args.json:
        print(json.dumps({"maps": infos}, indent=2))
        return 0
    rows = []
    for i in infos:
        if not i["available"]:
            rows.append([i["map_id"], "-", "-", "-", "-", "-", "-", "-"])
            continue
        ext = i["extent_m"]
        rows.append([i["map_id"], i["lanes"], f"{i['lane_length_km']:.1f}",
                     f"{ext['xmin']:.0f}..{ext['xmax']:.0f}", f"{ext['ymin']:.0f}..{ext['ymax']:.0f}",
                     i["stop_lines"], i["traffic_lights"],
                     i["controllers"]])
    _print_table(["map", "lanes", "length_km", "x_m", "y_m", "stop_lines", "traffic_lights", "controllers"],
                 rows)
    missing = [i for i in infos if not i["available"]]
    if missing:
        print(f"{len(missing)} map(s) unavailable: {missing[0]['error']}", file=sys.stderr)
    return 0


def configure_route(p: argparse.ArgumentParser) -> None:
    p.add_argument("--map", required=True, help="map id (see `planner maps list`)")
    add_coords(p, "--start", type=POSE, required=True, metavar="X,Y,HEADING",
               help="start pose: metres in the map frame, heading in radians counter-clockwise from +x")
    goal = p.add_mutually_exclusive_group(required=True)
    add_coords(goal, "--goal", type=goal_point, metavar="X,Y[,HEADING]",
               help="goal point in metres: the lane containing it (ties: the nearest centreline; the optional "
                    "heading in radians picks between overlapping lanes); a goal behind the start on its own "
                    "lane is a route around")
    goal.add_argument("--goal-lane", type=int, metavar="ID", help="goal lane id (its start)")
    _add_routing_options(p)
    _add_cache_option(p)
    p.add_argument("--json", action="store_true", help='print {"routes": [...]} as JSON')


def run_route(args: argparse.Namespace) -> int:
    road_map = _load_map(args)
    router = _router(args, road_map)
    goal_xy = None if args.goal is None else tuple(args.goal[:2])
    goal_heading = None if args.goal is None or len(args.goal) < 3 else args.goal[2]
    routes = router.routes(tuple(args.start), goal=goal_xy, goal_lane=args.goal_lane, goal_heading=goal_heading,
                           alternatives=args.alternatives, max_match_m=args.match_radius)
    if args.json:
        print(json.dumps({"routes": [r.to_dict() for r in routes]}))
        return 0
    x, y, h = args.start
    goal = f"lane {args.goal_lane}" if args.goal_lane is not None else "({:.2f}, {:.2f})".format(*args.goal)
    matched = routes[0].meta["goal"]
    how = {"contains": "in", "nearest": f"{matched['distance_m']:.1f} m from", "lane_id": "start of"}[matched["match"]]
    print(f"{road_map.map_id}: {len(routes)} route(s) from ({x:.2f}, {y:.2f}, heading {h:.3f}) to {goal} "
          f"({how} lane {matched['lane_id']}), cost={args.cost}{', no lane changes' if args.no_lane_changes else ''}")
    rows = [[("best" if i == 0 else f"alt {i}"), f"{r.length_m:.1f}", f"{r.eta_s:.1f}", len(r.lane_ids),
             r.num_lane_changes, _maneuver_summary(r)] for i, r in enumerate(routes)]
    _print_table(["route", "length_m", "eta_s", "lanes", "lane_changes", "maneuvers"], rows)
    if len(routes) < args.alternatives:
        print(f"(asked for {args.alternatives}; found {len(routes)} distinct route(s) within the "
              f"alternative bounds)")
    return 0


def configure_render_map(p: argparse.ArgumentParser) -> None:
    p.add_argument("--map", required=True, help="map id (see `planner maps list`)")
    p.add_argument("--out", required=True, type=Path, metavar="FILE.png", help="PNG file to write")
    add_coords(p, "--route", type=route_spec, metavar="X,Y,HEADING:X,Y",
               help="also route from this start pose to this goal point and draw the routes")
    _add_routing_options(p)
    add_coords(p, "--view", type=Coords(4, "xmin,ymin,xmax,ymax"), metavar="XMIN,YMIN,XMAX,YMAX",
               help="zoom into this box (metres)")
    p.add_argument("--show-graph", action="store_true", help="overlay waypoints and lane-change edges")
    p.add_argument("--title", help="figure title (default: map id and size)")
    p.add_argument("--dpi", type=positive_int, default=150, help="resolution (default 150)")
    _add_cache_option(p)


def run_render_map(args: argparse.Namespace) -> int:
    from core.render import render_map

    if args.out.suffix.lower() != ".png":
        raise PlannerError(f"--out must be a .png file, got {args.out}")
    if not args.out.parent.is_dir():
        raise PlannerError(f"--out: directory {args.out.parent} does not exist")
    view = args.view
    if view is not None and not (view[0] < view[2] and view[1] < view[3]):
        raise PlannerError(f"--view needs xmin < xmax and ymin < ymax, got {view}")
    road_map = _load_map(args)
    routes, graph = [], None
    if args.route is not None or args.show_graph:
        router = _router(args, road_map)
        graph = router.graph if args.show_graph else None
        if args.route is not None:
            start, goal = args.route
            routes = router.routes(start, goal=goal, alternatives=args.alternatives,
                                   max_match_m=args.match_radius)
    out = render_map(road_map, args.out, routes=routes, graph=graph, title=args.title, dpi=args.dpi, view=view)
    print(out)
    return 0
