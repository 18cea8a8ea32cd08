"""``planner render-plan``: a ``/plan`` request and its response as a PNG (``core.render_plan``), the same
picture and colours as the browser viewer (``GET /viewer``)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from core.errors import PlannerError

RESPONSE_KEYS = ("map_id", "route", "alternatives", "candidates", "selected_index", "num_valid", "num_samples")


def configure(p: argparse.ArgumentParser) -> None:
    p.add_argument("--request", required=True, type=Path, metavar="R.json", help="the /plan request body")
    p.add_argument("--response", required=True, type=Path, metavar="P.json", help="the /plan answer to it")
    p.add_argument("--out", required=True, type=Path, metavar="FILE.png", help="PNG file to write")
    p.add_argument("--view-m", type=float, default=45.0, metavar="M",
                   help="half side of the view around the AV and its candidates (default 45)")
    p.add_argument("--dpi", type=int, default=120, help="resolution (default 120)")
    p.add_argument("--cache", type=Path, metavar="DIR",
                   help="map cache dir (default: $PLANNER_MAP_CACHE, else the user cache dir)")


def _read_json(path: Path, what: str) -> dict[str, Any]:
    try:
        body = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise PlannerError(f"--{what} {path}: not JSON ({e})") from None
    if not isinstance(body, dict):
        raise PlannerError(f"--{what} {path}: expected a JSON object, got {type(body).__name__}")
    return body


def run(args: argparse.Namespace) -> int:
    from core.maps import load_map
    from core.render_plan import render_plan

    if args.out.suffix.lower() != ".png":
        raise PlannerError(f"--out must be a .png file, got {args.out}")
    if not args.out.parent.is_dir():
        raise PlannerError(f"--out: directory {args.out.parent} does not exist")
    if not (args.view_m > 0 and args.dpi > 0):
        raise PlannerError("--view-m and --dpi must be positive")
    request = _read_json(args.request, "request")
    response = _read_json(args.response, "response")
    if "error" in response:
        raise PlannerError(f"--response {args.response} is an error answer: {response['error']}")
    missing = [k for k in RESPONSE_KEYS if k not in response]
    if missing:
        raise PlannerError(f"--response {args.response} is not a /plan answer: no {', '.join(missing)}")
    for k in ("map_id", "ego"):
        if k not in request:
            raise PlannerError(f"--request {args.request} is not a /plan request: no {k}")
    if request["map_id"] != response["map_id"]:
        raise PlannerError(f"the request is for {request['map_id']}, the response for {response['map_id']}")
    road_map = load_map(response["map_id"], args.cache)
    print(render_plan(request, response, args.out, road_map=road_map, view_m=args.view_m, dpi=args.dpi))
    return 0
