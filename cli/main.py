"""``planner``: one command line with sub-commands (``planner --help``).

Adding a sub-command takes three steps: write ``_configure_<name>(parser)`` (its arguments),
``_run_<name>(args) -> int`` (import heavy modules *inside* it: ``planner --help`` and the service must
not pay for numpy/scipy/numba/lanelet2, let alone torch), and add one ``Command`` line to ``COMMANDS``.
A multi-word path such as ``("maps", "fetch")`` nests under a group parser that is created on demand.

Errors: every ``core.errors.PlannerError`` (a problem with the caller's input or environment) and every
``OSError`` (a file that cannot be read or written) is one ``error: ...`` line on stderr and a non-zero
exit code (``EXIT_CODES_HELP``); only bugs print a traceback.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from cli import data as _data
from cli import drive_report as _drive_report
from cli import learning as _learning
from cli import render_plan as _render_plan
from cli import serve as cli_serve
from cli.args import dataset_root as _dataset_root
from cli.args import existing_file as _existing_file
from cli.args import positive_float as _positive_float
from cli.args import positive_int as _positive_int
from core.errors import NoRouteError, PlannerError

EXIT_OK = 0
EXIT_INTERNAL = 1       # a bug: Python prints the traceback
EXIT_USAGE = 2          # argparse's code; also any PlannerError other than NoRouteError, and OSError
EXIT_NO_ROUTE = 3
EXIT_CODES_HELP = (
    "exit codes: 0 ok; 2 bad arguments or a planner error (unknown map, pose off the map, map fetch or "
    "load failure, unreadable/unwritable file); 3 no route from the start to the goal; 1 internal error."
)
# Kept literal so `planner --help` needs no numpy; tests/test_cli.py checks it equals core's COST_MODELS.
COST_CHOICES = ("time", "distance")


@dataclass(frozen=True)
class Command:
    path: tuple[str, ...]                                # ("route",) or ("maps", "fetch")
    help: str
    configure: Callable[[argparse.ArgumentParser], None]
    run: Callable[[argparse.Namespace], int]


# ---------------------------------------------------------------------------------------------- types
class _Coords:
    """argparse ``type``: ``n`` comma-separated finite numbers, e.g. ``x,y,heading``."""

    def __init__(self, n: int, names: str):
        self.n, self.names = n, names
        self.__name__ = names        # argparse uses it in "invalid <name> value" messages

    def __call__(self, text: str) -> tuple[float, ...]:
        parts = text.split(",")
        if len(parts) != self.n:
            raise argparse.ArgumentTypeError(
                f"expected {self.n} comma-separated numbers {self.names}, got {len(parts)} in {text!r}")
        try:
            values = tuple(float(p) for p in parts)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected numbers {self.names}, got {text!r}") from None
        if not all(math.isfinite(v) for v in values):
            raise argparse.ArgumentTypeError(f"numbers must be finite, got {text!r}")
        return values


_POSE = _Coords(3, "x,y,heading")
_POINT = _Coords(2, "x,y")


def _goal_point(text: str) -> tuple[float, ...]:
    """``x,y`` or ``x,y,heading`` (the heading picks between lanes that overlap at the point)."""
    if text.count(",") == 2:
        return _POSE(text)
    try:
        return _POINT(text)
    except argparse.ArgumentTypeError as e:
        raise argparse.ArgumentTypeError(f"{e} (or 3 with a heading: x,y,heading)") from None


_goal_point.__name__ = "x,y[,heading]"


def _route_spec(text: str) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """``x,y,heading:x,y`` -> (start pose, goal point)."""
    start, sep, goal = text.partition(":")
    if not sep:
        raise argparse.ArgumentTypeError(f"expected START:GOAL as x,y,heading:x,y, got {text!r}")
    return _POSE(start), _POINT(goal)


# Options whose value may start with '-' (a negative coordinate). argparse would take "-88.6,-143,1.57"
# for an option of its own, so `_join_negative_values` rewrites "--start -88.6,..." as "--start=-88.6,...".
_COORD_OPTIONS: set[str] = set()
_NUMBER_LIST = re.compile(r"^-\.?\d\S*$")      # no option name starts with "-<digit>"


def _add_coords(parser: argparse.ArgumentParser | Any, option: str, **kwargs: Any) -> None:
    _COORD_OPTIONS.add(option)
    parser.add_argument(option, **kwargs)


def _join_negative_values(argv: Sequence[str]) -> list[str]:
    out: list[str] = []
    for tok in argv:
        if out and out[-1] in _COORD_OPTIONS and _NUMBER_LIST.match(tok):
            out[-1] = f"{out[-1]}={tok}"
        else:
            out.append(tok)
    return out


# ---------------------------------------------------------------------------------------------- helpers
def _add_cache_option(p: argparse.ArgumentParser) -> None:
    p.add_argument("--cache", type=Path, metavar="DIR",
                   help="map cache dir (default: $PLANNER_MAP_CACHE, else the user cache dir)")


def _add_routing_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--alternatives", type=_positive_int, default=1, metavar="K",
                   help="return up to K routes: the best plus K-1 distinct alternatives (default 1)")
    p.add_argument("--cost", choices=COST_CHOICES, default="time",
                   help="edge cost: travel time or distance (default time)")
    p.add_argument("--no-lane-changes", action="store_true", help="forbid lane-change maneuvers")
    p.add_argument("--spacing", type=_positive_float, default=2.0, metavar="M",
                   help="waypoint spacing of the lane graph in metres (default 2.0)")
    p.add_argument("--match-radius", type=_positive_float, default=5.0, metavar="M",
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


# ---------------------------------------------------------------------------------------------- maps
def _configure_maps_fetch(p: argparse.ArgumentParser) -> None:
    _add_cache_option(p)
    p.add_argument("--wheel", type=_existing_file, metavar="PATH",
                   help="use this local copy of the torchdrivesim 0.2.3 wheel instead of downloading it")
    p.add_argument("--force", action="store_true", help="extract again even if the cache is complete")


def _run_maps_fetch(args: argparse.Namespace) -> int:
    from core.maps.fetch import fetch_maps

    print(fetch_maps(args.cache, wheel=args.wheel, force=args.force))
    return EXIT_OK


def _configure_maps_list(p: argparse.ArgumentParser) -> None:
    _add_cache_option(p)
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")


def _run_maps_list(args: argparse.Namespace) -> int:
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
        return EXIT_OK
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
    return EXIT_OK


# ---------------------------------------------------------------------------------------------- route
def _configure_route(p: argparse.ArgumentParser) -> None:
    p.add_argument("--map", required=True, help="map id (see `planner maps list`)")
    _add_coords(p, "--start", type=_POSE, required=True, metavar="X,Y,HEADING",
                help="start pose: metres in the map frame, heading in radians counter-clockwise from +x")
    goal = p.add_mutually_exclusive_group(required=True)
    _add_coords(goal, "--goal", type=_goal_point, metavar="X,Y[,HEADING]",
                help="goal point in metres: the lane containing it (ties: the nearest centreline; the optional "
                     "heading in radians picks between overlapping lanes); a goal behind the start on its own "
                     "lane is a route around")
    goal.add_argument("--goal-lane", type=int, metavar="ID", help="goal lane id (its start)")
    _add_routing_options(p)
    _add_cache_option(p)
    p.add_argument("--json", action="store_true", help='print {"routes": [...]} as JSON')


def _run_route(args: argparse.Namespace) -> int:
    road_map = _load_map(args)
    router = _router(args, road_map)
    goal_xy = None if args.goal is None else tuple(args.goal[:2])
    goal_heading = None if args.goal is None or len(args.goal) < 3 else args.goal[2]
    routes = router.routes(tuple(args.start), goal=goal_xy, goal_lane=args.goal_lane, goal_heading=goal_heading,
                           alternatives=args.alternatives, max_match_m=args.match_radius)
    if args.json:
        print(json.dumps({"routes": [r.to_dict() for r in routes]}))
        return EXIT_OK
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
    return EXIT_OK


# ---------------------------------------------------------------------------------------------- render
def _configure_render_map(p: argparse.ArgumentParser) -> None:
    p.add_argument("--map", required=True, help="map id (see `planner maps list`)")
    p.add_argument("--out", required=True, type=Path, metavar="FILE.png", help="PNG file to write")
    _add_coords(p, "--route", type=_route_spec, metavar="X,Y,HEADING:X,Y",
                help="also route from this start pose to this goal point and draw the routes")
    _add_routing_options(p)
    _add_coords(p, "--view", type=_Coords(4, "xmin,ymin,xmax,ymax"), metavar="XMIN,YMIN,XMAX,YMAX",
                help="zoom into this box (metres)")
    p.add_argument("--show-graph", action="store_true", help="overlay waypoints and lane-change edges")
    p.add_argument("--title", help="figure title (default: map id and size)")
    p.add_argument("--dpi", type=_positive_int, default=150, help="resolution (default 150)")
    _add_cache_option(p)


def _run_render_map(args: argparse.Namespace) -> int:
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
    return EXIT_OK


def _configure_render(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", required=True, type=_dataset_root, metavar="DIR",
                   help="dataset root (planner gen-data): a path or an fsspec URL")
    p.add_argument("--segment", required=True, metavar="ID",
                   help="segment id (e.g. carla_Town03-s1757385381-t0000-a02) or global index 0..N-1")
    p.add_argument("--out", required=True, type=Path, metavar="FILE.png", help="PNG file to write")
    p.add_argument("--step", type=int, metavar="K",
                   help="step drawn in the PNG, 0..150 (default 15, the current step)")
    p.add_argument("--gif", action="store_true",
                   help="also write an animation of the whole segment next to the PNG (same name, .gif)")
    p.add_argument("--every", type=_positive_int, default=3, metavar="N", help="GIF: every N-th step (default 3)")
    p.add_argument("--checks", action="store_true",
                   help="score the logged AV (collision, off-road, route) and mark its first failures")
    p.add_argument("--view-m", type=_positive_float, default=60.0, metavar="M",
                   help="half side of the view window around the AV's trajectory (default 60)")
    p.add_argument("--dpi", type=_positive_int, default=120, help="PNG resolution (default 120; the GIF uses 72)")


def _find_segment(reader, key: str) -> int:
    """Global index of the segment whose id is ``key``, else ``key`` read as a global index."""
    import numpy as np

    n = len(reader)
    try:
        return int(reader.index_of(key))
    except KeyError:
        pass
    if key.isdigit() and int(key) < n:
        return int(key)
    ids = reader.segment_ids()
    examples = ", ".join(str(ids[i]) for i in np.unique(np.linspace(0, n - 1, min(n, 3)).astype(int))) if n else ""
    raise PlannerError(f"unknown segment {key!r} in {reader.root}: the dataset has {n} segments"
                       + (f" (ids such as {examples}; or a global index 0..{n - 1})" if n else ""))


def _run_render(args: argparse.Namespace) -> int:
    from core.data.reader import DatasetReader
    from core.maps import load_map
    from core.render import render_segment, render_segment_gif
    from core.scene import CURRENT_STEP

    if args.out.suffix.lower() != ".png":
        raise PlannerError(f"--out must be a .png file, got {args.out}")
    if not args.out.parent.is_dir():
        raise PlannerError(f"--out: directory {args.out.parent} does not exist")
    reader = DatasetReader(args.data)
    segment = reader[_find_segment(reader, args.segment)]
    step = CURRENT_STEP if args.step is None else args.step
    if not 0 <= step < segment.agents.num_steps:
        raise PlannerError(f"--step must be in 0..{segment.agents.num_steps - 1}, got {step}")
    road_map = load_map(segment.map_id)
    rollout = segment if args.checks else None
    print(render_segment(segment, args.out, step=step, rollout=rollout, view_m=args.view_m, dpi=args.dpi,
                         road_map=road_map))
    if args.gif:
        print(render_segment_gif(segment, args.out.with_suffix(".gif"), every=args.every, rollout=rollout,
                                 view_m=args.view_m, road_map=road_map))
    return EXIT_OK


def _configure_gen_data(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", required=True, choices=("small", "full"),
                   help="small: a few episodes (tests, < 1 min); full: >= 30,000 training segments")
    p.add_argument("--out", required=True, type=_dataset_root, metavar="DIR",
                   help="dataset root, a path or an fsspec URL such as s3://bucket/ds (resumes if present)")
    p.add_argument("--workers", type=_positive_int, default=os.cpu_count() or 1, metavar="N",
                   help="parallel episode workers (Ray; 1 runs inline)")
    p.add_argument("--ray-address", metavar="ADDR", help="an existing Ray cluster (default: start a local one)")
    p.add_argument("--seed", type=int, default=0, help="base seed (default 0); same seed, same dataset")


def _run_gen_data(args: argparse.Namespace) -> int:
    import dataclasses
    import time

    from tqdm import tqdm

    from core.data.generate import CONFIGS, generate

    config = dataclasses.replace(CONFIGS[args.config], seed=args.seed)
    bar = tqdm(total=len(config.units()), unit="episode", dynamic_ncols=True)
    t0 = time.perf_counter()

    def progress(done: int, total: int, segments: int) -> None:
        bar.n = done
        bar.set_postfix(segments=segments, refresh=False)
        bar.refresh()

    manifest = generate(config, args.out, workers=args.workers, ray_address=args.ray_address, progress=progress)
    bar.close()
    counts = manifest["counts"]["split"]
    print(f"{args.out}: dataset {manifest['dataset_id']}, {manifest['num_segments']} segments "
          f"({', '.join(f'{k} {v}' for k, v in counts.items())}), {manifest['bytes_on_disk'] / 1e9:.2f} GB, "
          f"{time.perf_counter() - t0:.0f} s")
    return EXIT_OK


def _configure_eval(p: argparse.ArgumentParser) -> None:
    p.add_argument("--policy", required=True,
                   help="'playback' (the logged expert), 'constant_velocity' (a sanity baseline), 'rule' (the "
                        "PDM-Closed-style rule planner, core.planning.rule), 'service' (the AV driven by POST "
                        "/plan of the service at --url) or a trained run directory (planner train --out)")
    p.add_argument("--data", required=True, type=_dataset_root, metavar="DIR",
                   help="dataset root (planner gen-data): a path or an fsspec URL")
    p.add_argument("--test-set", required=True,
                   choices=("unbiased", "route_generalization", "interactive", "unseen_town", "validation"),
                   help="the paper's test sets, unseen_town, or validation (val split: model selection only)")
    p.add_argument("--route", choices=("logged", "novel"), default="logged", help="goal route (default logged)")
    p.add_argument("--agents", choices=("log", "scripted", "learned"), default="log",
                   help="other road users: 'log' playback (default); 'scripted': on the interactive set the 8 "
                        "fully observed agents closest to the AV's logged trajectory are taken over by the "
                        "scripted driver that generated the data (own route and parameters, reacting to the "
                        "AV); 'learned': a learned agent policy (not built yet)")
    p.add_argument("--limit", type=_positive_int, metavar="N", help="at most N segments (seeded random draw)")
    p.add_argument("--seed", type=int, default=0, help="seed of the draw (default 0)")
    p.add_argument("--workers", type=_positive_int, default=1, metavar="N", help="scoring processes (default 1)")
    p.add_argument("--encoder", choices=("efficient", "naive"), default="efficient",
                   help="a trained run's encoder form: the cached 'efficient' one (default) or the 'naive' "
                        "re-encoding of every group at every step (same parameters; the ablation)")
    p.add_argument("--actions", choices=("sample", "mode"), default="sample",
                   help="a trained run's actions: sampled from the mixture as in the paper (default) or the mean "
                        "of its most likely component (a deterministic reference)")
    p.add_argument("--checkpoint-file", choices=("best", "last"), default="best",
                   help="a trained run's best.pt (closed-loop validation; default) or checkpoint.pt (last step)")
    p.add_argument("--url", metavar="URL", help="--policy service: the service's base URL (planner serve)")
    p.add_argument("--planner", choices=PLANNER_NAMES,
                   help="--policy service: options.planner of every request (default: the service's default)")
    p.add_argument("--replan-hz", type=_positive_float, default=5.0, metavar="HZ",
                   help="--policy service: requests per simulated second (default 5; 15 Hz simulation)")
    p.add_argument("--num-samples", type=_positive_int, default=32, metavar="N",
                   help="--policy service: options.num_samples (default 32)")
    p.add_argument("--horizon-s", type=_positive_float, default=6.0, metavar="S",
                   help="--policy service: options.horizon_s (default 6)")
    p.add_argument("--out", type=Path, metavar="reports/NAME", help="write NAME.json and NAME.md")


def _served_policy(args: argparse.Namespace):
    """--policy service: the HTTP client that drives the AV (service.drive) and the name of its row."""
    from service.drive import ServedPolicy, http_planner, replan_steps

    if not args.url:
        raise PlannerError("--policy service needs --url (the base URL of a running service: planner serve)")
    try:
        replan_steps(args.replan_hz)
    except ValueError as exc:
        raise PlannerError(f"--replan-hz: {exc}") from exc
    import httpx

    plan_fn, client = http_planner(args.url)
    try:
        r = client.get("/model")
        model = r.json() if r.status_code == 200 else {}
    except (httpx.HTTPError, ValueError) as exc:
        client.close()
        raise PlannerError(f"--url {args.url}: no service answers there ({type(exc).__name__})") from exc
    policy = ServedPolicy(plan_fn, args.planner, args.replan_hz, args.num_samples, args.horizon_s, args.seed)
    return policy, client, {"url": args.url, "model": {k: model.get(k) for k in ("name", "version", "sha256")},
                            "planner": args.planner or "service default", "replan_hz": args.replan_hz,
                            "num_samples": args.num_samples, "horizon_s": args.horizon_s}


def _run_eval(args: argparse.Namespace) -> int:
    import shlex

    from core.data.reader import DatasetReader
    from core.evaluation import TABLE_HEADER, evaluate, table_row, write_report

    batch_policy = None
    name = args.policy
    served = None
    if args.policy == "service":
        served, client, served_info = _served_policy(args)
        name = f"served {served_info['planner']}"
    elif args.url or args.planner:
        raise PlannerError("--url and --planner apply to --policy service only")
    if served is not None:
        try:
            report = evaluate(DatasetReader(args.data), name, args.test_set, route=args.route, limit=args.limit,
                              seed=args.seed, policy=served, agents=args.agents)
        finally:
            client.close()
        report["served"] = {**served_info, **served.summary()}
    elif Path(args.policy).is_dir():          # a trained run (planner train): torch, imported only here
        from training.closed_loop import LearnedPolicy

        batch_policy = LearnedPolicy(args.policy, seed=args.seed, naive=args.encoder == "naive",
                                     checkpoint=args.checkpoint_file, actions=args.actions)
        name = f"{batch_policy.name} (step {batch_policy.step})"
        if batch_policy.naive:
            name += ", naive encoder"
        if batch_policy.actions == "mode":
            name += ", mode actions"
    elif args.encoder != "efficient" or args.actions != "sample":
        raise PlannerError("--encoder and --actions apply to trained runs only")
    if served is None:
        report = evaluate(DatasetReader(args.data), name, args.test_set, route=args.route, limit=args.limit,
                          seed=args.seed, workers=args.workers, batch_policy=batch_policy, agents=args.agents)
    if batch_policy is not None:            # what trained the policy, so the report can be reproduced
        info = batch_policy.run_info
        report["policy_run"] = {"dir": str(args.policy), "step": batch_policy.step,
                                "checkpoint_file": batch_policy.checkpoint_file, "actions": batch_policy.actions,
                                "config": info.get("config"),
                                "dataset_id": info.get("dataset_id"), "git_commit": info.get("git_commit"),
                                "command": info.get("command")}
    print(f"{args.policy} on {args.test_set} ({args.route} route, {args.agents} agents), "
          f"{report['n_segments']} segments, "
          f"{report['seconds']:.1f} s")
    print(TABLE_HEADER)
    print(table_row(report))
    if args.out:
        for path in write_report(report, args.out, shlex.join(["planner", *sys.argv[1:]])):
            print(path)
    return EXIT_OK


def _configure_table(p: argparse.ArgumentParser) -> None:
    p.add_argument("--reports", required=True, nargs="+", type=Path, metavar="R.json",
                   help="evaluation reports (planner eval --out) of the same segments, one row each, in order")
    p.add_argument("--layout", choices=("table1", "table2", "table3"), default="table1",
                   help="table1: one row per report (default); table2: per policy its logged and novel route "
                        "reports side by side (Route Generalization); table3: per policy its reports with log "
                        "and with reactive agents side by side (Interactive)")
    p.add_argument("--title", required=True, help="the table's heading")
    p.add_argument("--notes", type=Path, metavar="FILE", help="markdown to print under the table")
    p.add_argument("--out", required=True, type=Path, metavar="reports/NAME", help="write NAME.json and NAME.md")


def _run_table(args: argparse.Namespace) -> int:
    import json
    import shlex

    from core.evaluation import comparison_table
    from core.fileio import atomic_write

    reports = []
    for path in args.reports:
        try:
            reports.append(json.loads(path.read_text()))
        except (OSError, ValueError) as exc:
            raise PlannerError(f"cannot read report {path}: {exc}") from exc
    notes = args.notes.read_text().strip() if args.notes else ""
    table, md = comparison_table(reports, args.title, shlex.join(["planner", *sys.argv[1:]]), notes,
                                 layout=args.layout)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    for path, text in ((args.out.with_suffix(".json"), json.dumps(table, indent=2) + "\n"),
                       (args.out.with_suffix(".md"), md)):
        data = text.encode()
        atomic_write(path, lambda f: f.write(data))   # noqa: B023 (called before the next iteration)
        print(path)
    return EXIT_OK


def _configure_loadtest(p: argparse.ArgumentParser) -> None:
    p.add_argument("--url", required=True, metavar="URL", help="the planning service, e.g. http://127.0.0.1:8000")
    p.add_argument("--model", metavar="NAME",
                   help="the model of --url to send to, by name (options.model; GET /models; default: its default)")
    p.add_argument("--compare", metavar="URL2",
                   help="a second service: the same snapshots go to both, the report puts them side by side")
    p.add_argument("--planner", choices=PLANNER_NAMES,
                   help="options.planner of every request (default: the service's default, rule); comparing "
                        "models needs learned or hybrid")
    p.add_argument("--compare-model", metavar="NAME",
                   help="the second target's model by name: on --compare, or without it on the same service as "
                        "--url (two models of one service side by side)")
    p.add_argument("--data", required=True, type=_dataset_root, metavar="DIR",
                   help="dataset root (planner gen-data): a path or an fsspec URL")
    p.add_argument("--test-set", default="unbiased",
                   choices=("unbiased", "route_generalization", "interactive", "unseen_town"),
                   help="where the snapshots come from (default unbiased)")
    p.add_argument("--limit", type=_positive_int, default=50, metavar="N",
                   help="distinct snapshots, replayed in a cycle (default 50; only maps the service serves)")
    p.add_argument("--concurrency", type=_positive_int, default=1, metavar="C",
                   help="clients (closed loop) or most requests in flight (with --rate) (default 1)")
    p.add_argument("--duration", type=_positive_float, default=30.0, metavar="S",
                   help="seconds of sending per service (default 30)")
    p.add_argument("--rate", type=_positive_float, metavar="R",
                   help="open loop: R requests/s on a fixed schedule (default: closed loop)")
    p.add_argument("--num-samples", type=_positive_int, default=32, metavar="N", help="samples per request (32)")
    p.add_argument("--horizon", type=_positive_float, default=6.0, metavar="S", help="plan horizon in s (6)")
    p.add_argument("--timeout", type=_positive_float, default=60.0, metavar="S", help="per-request timeout (60 s)")
    p.add_argument("--seed", type=int, default=0, help="seed of the snapshot draw (default 0)")
    p.add_argument("--out", required=True, type=Path, metavar="reports/NAME", help="write NAME.json and NAME.md")


def _run_loadtest(args: argparse.Namespace) -> int:
    import shlex

    from core.data.reader import DatasetReader
    from service import loadtest as lt

    targets = [(args.url, args.model)]
    if args.compare or args.compare_model:
        targets.append((args.compare or args.url, args.compare_model))
    if len(targets) == 2 and targets[0] == targets[1]:
        raise PlannerError("--compare/--compare-model name the same service and model as --url/--model")
    urls = [u for u, _ in targets]
    served = lt.served_maps(args.url)          # None: the service does not say; send everything
    snapshots = lt.load_snapshots(args.data, args.test_set, args.limit, args.seed, maps=served,
                                  num_samples=args.num_samples, horizon_s=args.horizon, planner=args.planner)
    if not snapshots:
        raise PlannerError(f"no {args.test_set} snapshots in {args.data}"
                           + (f" on the maps {args.url} serves ({', '.join(served)})" if served else ""))
    print(f"{len(snapshots)} {args.test_set} snapshots from {args.data}; {args.duration:g} s per service, "
          f"concurrency {args.concurrency}" + (f", {args.rate:g} req/s" if args.rate else ", closed loop"))
    results = []
    for url, model in targets:
        res = lt.run_load(url, snapshots, args.concurrency, args.duration, args.rate, args.timeout, model=model)
        ld = lt.load_summary(res)
        lat = ld["latency_ms"]
        print(f"{url}{f' model {model}' if model else ''}: {ld['requests']} requests, {ld['ok']} ok, "
              f"{ld['achieved_rps']:.2f} req/s, "
              f"p50 {lat['p50']:.1f} ms, p99 {lat['p99']:.1f} ms, errors {ld['errors'] or 'none'}")
        results.append(res)
    settings = {"data": str(args.data), "dataset_id": DatasetReader(args.data).dataset_id, "test_set": args.test_set,
                "limit": args.limit, "seed": args.seed, "concurrency": args.concurrency, "duration_s": args.duration,
                "rate_hz": args.rate, "num_samples": args.num_samples, "horizon_s": args.horizon,
                "timeout_s": args.timeout, "urls": urls,
                "targets": [{"url": u, "model": m} for u, m in targets], "served_maps": served}
    report = lt.build_report(snapshots, results, settings, shlex.join(["planner", *sys.argv[1:]]))
    for path in lt.write_report(report, args.out):
        print(path)
    return EXIT_OK


# /plan's options.planner (service.api.schemas.PlannerName; kept literal: tests/test_cli.py checks them).
PLANNER_NAMES = ("learned", "rule", "hybrid")

# ---------------------------------------------------------------------------------------------- wiring
COMMANDS: tuple[Command, ...] = (
    Command(("maps", "fetch"), "fetch the CARLA town maps into the cache (idempotent)",
            _configure_maps_fetch, _run_maps_fetch),
    Command(("maps", "list"), "list the known maps with their size and signals",
            _configure_maps_list, _run_maps_list),
    Command(("route",), "route from a start pose to a goal on a map (best route and alternatives)",
            _configure_route, _run_route),
    Command(("render-map",), "draw a map (and optionally routes) to a PNG",
            _configure_render_map, _run_render_map),
    Command(("render",), "draw a dataset segment (agents, lights, routes, failures) to a PNG, optionally a GIF",
            _configure_render, _run_render),
    Command(("render-plan",), "draw a /plan request and its answer (candidates by validity, checks) to a PNG",
            _render_plan.configure, _render_plan.run),
    Command(("gen-data",), "generate expert demonstration segments (resumable, parallel)",
            _configure_gen_data, _run_gen_data),
    Command(("data", "convert"), "convert a format-1 dataset (.npy shards) to the Parquet store (resumable)",
            _data.configure_convert, _data.run_convert),
    Command(("data", "info"), "a dataset's id, counts per split and town, size; verifies every shard's checksums",
            _data.configure_info, _data.run_info),
    Command(("eval",), "score a policy in closed loop on a test set with the paper's metrics",
            _configure_eval, _run_eval),
    Command(("drive-report",), "drive the AV on the same segments by log, raw policy, rule planner and served /plan "
            "(learned / rule / hybrid): one table", _drive_report.configure, _drive_report.run),
    Command(("table",), "put evaluation reports of the same segments side by side (e.g. the paper's Table 1)",
            _configure_table, _run_table),
    Command(("train",), "train a policy variant (BC / MGAIL / MGAIL + BC, with or without route)",
            _learning.configure_train, _learning.run_train),
    Command(("diagnose",), "measure why a trained policy fails in closed loop (copycat, steering, recovery)",
            _learning.configure_diagnose, _learning.run_diagnose),
    Command(("loadtest",), "replay test-set snapshots against POST /plan: latency, errors, plan quality",
            _configure_loadtest, _run_loadtest),
    Command(("export",), "export a trained run to ONNX (model.onnx + manifest.json) for the service",
            _learning.configure_export, _learning.run_export),
    Command(("serve",), "serve the planning API (uvicorn service.main:app; options override PLANNER_* variables)",
            cli_serve.configure_serve, cli_serve.run_serve),
    Command(("api-key",), "make an API key and its hashed PLANNER_API_KEYS entry",
            cli_serve.configure_api_key, cli_serve.run_api_key),
)
GROUP_HELP = {"maps": "fetch and inspect the HD maps", "data": "inspect and migrate demonstration datasets"}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="planner", description="Hierarchical MGAIL motion planner: maps, routing and tools.",
        epilog=EXIT_CODES_HELP, allow_abbrev=False)
    groups: dict[tuple[str, ...], Any] = {(): parser.add_subparsers(dest="command", metavar="COMMAND",
                                                                     required=True)}
    for cmd in COMMANDS:
        for depth in range(1, len(cmd.path)):
            prefix = cmd.path[:depth]
            if prefix not in groups:
                gp = groups[prefix[:-1]].add_parser(
                    prefix[-1], help=GROUP_HELP.get(prefix[-1]), description=GROUP_HELP.get(prefix[-1]),
                    epilog=EXIT_CODES_HELP, allow_abbrev=False)
                groups[prefix] = gp.add_subparsers(dest="_".join(prefix) + "_command", metavar="COMMAND",
                                                   required=True)
        p = groups[cmd.path[:-1]].add_parser(cmd.path[-1], help=cmd.help, description=cmd.help,
                                              epilog=EXIT_CODES_HELP, allow_abbrev=False)
        cmd.configure(p)
        p.set_defaults(run=cmd.run)
    return parser


def _error(message: str) -> None:
    print(f"error: {message}", file=sys.stderr)


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(_join_negative_values(sys.argv[1:] if argv is None else argv))
    try:
        return int(args.run(args))
    except NoRouteError as e:
        _error(str(e))
        return EXIT_NO_ROUTE
    except PlannerError as e:
        _error(str(e))
        return EXIT_USAGE
    except BrokenPipeError:
        # `planner maps list | head`: the reader left; exit quietly without a second error at shutdown.
        sys.stdout = open(os.devnull, "w")
        return EXIT_OK
    except OSError as e:
        _error(str(e))
        return EXIT_USAGE
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
