"""Does the route the service plans on match the goal route a segment is judged on?

    python bench/served_route.py --data data/full --test-set unbiased --limit 500 \\
        --out bench/results/served_route.json

A served drive (``planner eval --policy service``) sends a goal (the end of the segment's goal route) and
the service routes to it from the AV's pose (``service.planning.pipeline.routes_for``, the service's own
router); the evaluation judges the AV against the segment's goal road-route (``core.metrics``). Where the two
differ, an AV that follows the service's route perfectly fails on route. For each segment of the seeded draw
(the same draw as ``planner eval`` / ``drive-report`` for the same ``--limit`` and ``--seed``), at t0, for each
goal form the client can send (``point``: (x, y) of the route's end; ``lane``: its last lane id; ``route``: its
lanes, which the service plans along): the share of
the service route's polyline, over the first ``--ahead-m`` metres ahead (the 9 s of the segment at most), that
lies off the goal road-route (``core.metrics.checks.points_on_road_route``, the metric's own test and
tolerance). A segment counts as diverging when any such point is off.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import shlex
import sys
from pathlib import Path

import _machine  # bench/_machine.py: shared by every benchmark
import numpy as np
from _report import write_markdown

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))   # the repo's export/, not bench/export.py


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--data", required=True)
    p.add_argument("--test-set", default="unbiased")
    p.add_argument("--limit", type=int, default=500)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--ahead-m", type=float, default=150.0,
                   help="route length checked (default 150 m: more than 9 s at the fastest speed limit)")
    p.add_argument("--out", type=Path, required=True)
    args = p.parse_args(argv)

    from core.data.reader import DatasetReader
    from core.data.test_sets import goal_route, select
    from core.errors import PlannerError
    from core.evaluation import _map_context
    from core.maps import load_map
    from core.metrics.checks import points_on_road_route
    from core.scene import CURRENT_STEP
    from service.api.schemas import GoalLane, GoalPoint, GoalRoute
    from service.planning.pipeline import MapBundle, routes_for

    reader = DatasetReader(args.data)
    cases = select(reader, args.test_set, limit=args.limit, seed=args.seed)
    bundles: dict[str, MapBundle] = {}
    rows = []
    for case in cases:
        seg = reader[case.index]
        route = goal_route(seg, "logged")
        if seg.map_id not in bundles:
            bundles[seg.map_id] = MapBundle.build(load_map(seg.map_id))
        b = bundles[seg.map_id]
        graph, index = _map_context(seg.map_id)          # the metric's own graph and lane index
        _, road = graph.road_route(route.lane_ids.tolist())
        tr, e = seg.agents, seg.ego_index
        pose = (float(tr.x[e, CURRENT_STEP]), float(tr.y[e, CURRENT_STEP]), float(tr.heading[e, CURRENT_STEP]))
        end = route.polyline[-1]
        row = {"segment_id": seg.segment_id, "map_id": seg.map_id}
        for form, goal in (("point", GoalPoint(x=float(end[0]), y=float(end[1]))),
                           ("lane", GoalLane(lane_id=int(route.lane_ids[-1]))),
                           ("route", GoalRoute(route_lane_ids=[int(x) for x in route.lane_ids]))):
            try:
                served = routes_for(b.router, pose, goal, 1)[0]
            except PlannerError as exc:
                row[form] = {"error": type(exc).__name__}
                continue
            poly = np.asarray(served.polyline, np.float64)
            arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(poly, axis=0), axis=1))])
            ahead = poly[arc <= args.ahead_m]
            on = points_on_road_route(ahead, road, index)
            row[form] = {"off_share": float(1.0 - on.mean()), "diverges": bool((~on).any()),
                         "same_lanes": [int(x) for x in served.lane_ids] == route.lane_ids.tolist(),
                         "served_length_m": float(arc[-1])}
        rows.append(row)

    def summary(form: str) -> dict:
        ok = [r[form] for r in rows if "error" not in r[form]]
        div = [r for r in rows if "error" not in r[form] and r[form]["diverges"]]
        return {"segments": len(rows), "routed": len(ok), "errors": len(rows) - len(ok),
                "diverging": len(div), "diverging_pct": 100.0 * len(div) / max(1, len(ok)),
                "same_lane_sequence_pct": 100.0 * sum(x["same_lanes"] for x in ok) / max(1, len(ok)),
                "diverging_segments": [r["segment_id"] for r in div]}

    out = {"command": shlex.join(["python", *sys.argv]),
           "created": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"), "machine": _machine.machine_info(),
           "dataset_id": reader.dataset_id, "test_set": args.test_set, "limit": args.limit, "seed": args.seed,
           "ahead_m": args.ahead_m, "summary": {f: summary(f) for f in ("point", "lane", "route")}, "rows": rows}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=2) + "\n")
    intro = [f"# The service's route against the goal route\n\nCommand: `{out['command']}` ({out['created']}); "
             f"dataset `{reader.dataset_id}`, {len(rows)} `{args.test_set}` segments, first {args.ahead_m:.0f} m "
             "of the service's route checked against the goal road-route.\n"]
    text = write_markdown(args.out, intro, ("goal sent", "routed", "diverging", "diverging %", "same lane sequence %"),
                          [(f, s["routed"], s["diverging"], f"{s['diverging_pct']:.1f}",
                            f"{s['same_lane_sequence_pct']:.1f}") for f, s in out["summary"].items()])
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
