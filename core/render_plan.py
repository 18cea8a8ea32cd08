"""A ``/plan`` answer as a PNG (``planner render-plan``): the same picture as the browser viewer (``GET /viewer``).

Works on the plain JSON of a request and its response (dicts), so ``core`` needs nothing from ``service``.
Colours come from ``core/plan_colors.json``, the one table the viewer's page reads too (served as
``/viewer/colors.json``). The map layers are ``core.render.draw_map``'s.

Layers, bottom up: lanes in view, stop lines (traffic lights in their request state), the route (wide,
translucent) and the alternatives, every sampled candidate coloured by its status (``candidate_status``),
the first failure of each invalid candidate (a small x), the selected plan bold with a dark edge (the
fallback dashed and labelled), agents' histories (faded) and futures (given, else constant velocity,
dashed), every box at the current state with its id and a heading tick, the goal (star).

Frame: our right-handed map frame (x east, y north, metres), equal aspect.
"""

from __future__ import annotations

import functools
import json
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from core.scene import DT_S

if TYPE_CHECKING:
    from core.maps.types import RoadMap

COLORS_PATH = Path(__file__).with_name("plan_colors.json")
CHECK_KINDS = ("collision", "offroad", "route", "kinematics")      # ties in first-failure time: this order
PLAN_VIEW_M = 45.0                   # half side of the auto view around the AV and its candidates
PLAN_VIEW_MARGIN_M = 8.0


@functools.cache
def plan_colors() -> dict[str, Any]:
    """The colour table (``core/plan_colors.json``)."""
    return json.loads(COLORS_PATH.read_text())


def candidate_status(candidate: Mapping[str, Any]) -> str:
    """``'valid'``, or the check of ``candidate`` (a ``/plan`` candidate) that failed first: the earliest
    ``first_failure_s`` among collision, off-road, route and kinematics, ties in that order."""
    if candidate["valid"]:
        return "valid"
    failed = [(c["first_failure_s"] if c.get("first_failure_s") is not None else float("inf"), i, kind)
              for i, kind in enumerate(CHECK_KINDS) if not (c := candidate["checks"][kind])["ok"]]
    if not failed:
        raise ValueError("an invalid candidate without a failed check")
    return min(failed)[2]


def status_counts(candidates: Iterable[Mapping[str, Any]]) -> dict[str, int]:
    """Sampled candidates (the fallback left out) per status, every status present (zeros included)."""
    counts = dict.fromkeys(plan_colors()["status_order"], 0)
    for c in candidates:
        if not c["fallback"]:
            counts[candidate_status(c)] += 1
    return counts


def _track(track: Mapping[str, Any]) -> tuple[np.ndarray, np.ndarray]:
    states = np.stack([np.asarray(track[k], dtype=np.float64) for k in ("x", "y", "heading", "speed_mps")], axis=-1)
    valid = np.ones(len(states), bool) if track.get("valid") is None else np.asarray(track["valid"], bool)
    return states, valid


def agent_future(agent: Mapping[str, Any], horizon_steps: int) -> tuple[np.ndarray, np.ndarray]:
    """An agent's states (T, 4) [x, y, heading, speed] and valid (T,) over the next ``horizon_steps``: the
    given future where valid, after its end constant velocity from the last valid state (the service's rule,
    ``service.planning.scene``)."""
    hist, hist_valid = _track(agent["history"])
    out = np.zeros((horizon_steps, 4))
    ok = np.zeros(horizon_steps, bool)
    last, last_step, given = hist[np.flatnonzero(hist_valid)[-1]], 0, 0
    if agent.get("future") is not None:
        fut, fval = _track(agent["future"])
        given = min(len(fval), horizon_steps)
        out[:given], ok[:given] = fut[:given], fval[:given]
        seen = np.flatnonzero(fval[:given])
        if len(seen):
            last, last_step = fut[seen[-1]], int(seen[-1]) + 1
    rest = np.arange(given, horizon_steps)
    dt = (rest + 1 - last_step) * DT_S
    out[rest, 0] = last[0] + last[3] * np.cos(last[2]) * dt
    out[rest, 1] = last[1] + last[3] * np.sin(last[2]) * dt
    out[rest, 2], out[rest, 3] = last[2], last[3]
    ok[rest] = True
    return out, ok


def plan_view(request: Mapping[str, Any], response: Mapping[str, Any],
              view_m: float = PLAN_VIEW_M) -> tuple[float, float, float, float]:
    """A square around the AV's current position holding every candidate (plus a margin), at least
    ``view_m`` half side."""
    h = request["ego"]["history"]
    pts = [np.array([[h["x"][-1], h["y"][-1]]])]
    pts += [np.stack([c["trajectory"]["x"], c["trajectory"]["y"]], axis=1) for c in response["candidates"]]
    xy = np.concatenate(pts)
    lo, hi = xy.min(axis=0), xy.max(axis=0)
    c = (lo + hi) / 2
    half = max(view_m, float(np.max(hi - lo)) / 2 + PLAN_VIEW_MARGIN_M)
    return float(c[0] - half), float(c[1] - half), float(c[0] + half), float(c[1] + half)


def render_plan(request: Mapping[str, Any], response: Mapping[str, Any], out_path: str | Path,
                road_map: RoadMap | None = None, view: tuple[float, float, float, float] | None = None,
                view_m: float = PLAN_VIEW_M, dpi: int = 120) -> Path:
    """Draw a ``/plan`` request and its response to a PNG; returns the path written.

    road_map: the response's map (default ``load_map(response['map_id'])``). view: ``(xmin, ymin, xmax,
    ymax)`` m; default ``plan_view``."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from core.maps import load_map
    from core.render import _map_in_view, draw_map

    map_id = response["map_id"]
    if request.get("map_id", map_id) != map_id:
        raise ValueError(f"the request is for map {request['map_id']!r}, the response for {map_id!r}")
    if road_map is None:
        road_map = load_map(map_id)
    if road_map.map_id != map_id:
        raise ValueError(f"road map {road_map.map_id!r} is not the response's map {map_id!r}")
    view = view if view is not None else plan_view(request, response, view_m)
    if not (view[0] < view[2] and view[1] < view[3]):
        raise ValueError(f"view needs xmin < xmax and ymin < ymax, got {view}")
    colors = plan_colors()
    fig = Figure(figsize=(8.0, 8.8), facecolor="white")
    FigureCanvasAgg(fig)
    ax = fig.add_axes((0.08, 0.15, 0.9, 0.77))
    ax.set_facecolor(colors["map"]["background"])
    ax.set_xlim(view[0], view[2])
    ax.set_ylim(view[1], view[3])
    ax.set_aspect("equal", adjustable="box")
    in_view = _map_in_view(road_map, view)
    draw_map(ax, in_view)
    _draw_lights(ax, in_view, request.get("traffic_lights", {}), colors)
    _draw_routes(ax, response, colors)
    _draw_candidates(ax, response, colors)
    _draw_scene(ax, request, response, colors)
    counts = status_counts(response["candidates"])
    ax.legend(handles=_legend(counts, response, colors), loc="upper center", bbox_to_anchor=(0.5, -0.07), ncol=3,
              fontsize=8, frameon=False)
    ax.tick_params(labelsize=7)
    model = response.get("model", {})
    total = response.get("timing_ms", {}).get("total")
    title = (f"{map_id} - {model.get('name', '?')} {model.get('version', '')}\n"
             f"{response['num_valid']}/{response['num_samples']} candidates valid"
             + (", FALLBACK selected" if response.get("fallback") else "")
             + (f", {total:.0f} ms" if total is not None else ""))
    ax.set_title(title, fontsize=9)
    out_path = Path(out_path)
    fig.savefig(out_path, dpi=dpi, format="png")
    return out_path


def _draw_lights(ax: Any, road_map: RoadMap, states: Mapping[Any, str], colors: Mapping[str, Any]) -> None:
    """Traffic-light stop lines in their request state (thicker, over ``draw_map``'s kind colour)."""
    from matplotlib.collections import LineCollection

    by_id = {int(k): v for k, v in states.items()}
    segs, cols = [], []
    for sl in road_map.stop_lines:
        if sl.kind == "traffic_light" and sl.id in by_id:
            across = np.array([-np.sin(sl.heading), np.cos(sl.heading)]) * sl.width_m / 2
            c = np.array([sl.x, sl.y])
            segs.append(np.stack([c - across, c + across]))
            cols.append(colors["lights"][by_id[sl.id]])
    if segs:
        ax.add_collection(LineCollection(segs, colors=cols, linewidths=4.0, zorder=1.6, capstyle="butt"))


def _draw_routes(ax: Any, response: Mapping[str, Any], colors: Mapping[str, Any]) -> None:
    alts = colors["alternatives"]
    for i, r in enumerate(response.get("alternatives", [])):
        p = np.asarray(r["polyline"])
        ax.plot(p[:, 0], p[:, 1], color=alts[i % len(alts)], linewidth=5, alpha=0.3, zorder=2.0,
                solid_capstyle="round")
    p = np.asarray(response["route"]["polyline"])
    ax.plot(p[:, 0], p[:, 1], color=colors["route"], linewidth=9, alpha=0.3, zorder=2.1, solid_capstyle="round")


def _draw_candidates(ax: Any, response: Mapping[str, Any], colors: Mapping[str, Any]) -> None:
    from matplotlib import patheffects
    from matplotlib.collections import LineCollection

    cands = response["candidates"]
    selected = response.get("selected_index")
    by_status: dict[str, list[np.ndarray]] = {}
    marks: dict[str, list[np.ndarray]] = {}
    for i, c in enumerate(cands):
        tr = c["trajectory"]
        xy = np.stack([tr["x"], tr["y"]], axis=1)
        st = candidate_status(c)
        if i != selected and not c["fallback"]:
            by_status.setdefault(st, []).append(xy)
        if st != "valid":
            t = c["checks"][st]["first_failure_s"]
            k = min(len(xy) - 1, round(t / DT_S)) if t is not None else len(xy) - 1
            marks.setdefault(st, []).append(xy[k])
    for st, lines in by_status.items():
        ax.add_collection(LineCollection(lines, colors=colors["status"][st], linewidths=1.0, alpha=0.8, zorder=3.0))
    for st, pts in marks.items():
        p = np.asarray(pts)
        ax.plot(p[:, 0], p[:, 1], "x", color=colors["status"][st], markersize=4, mew=1.0, zorder=3.1)
    if selected is not None:
        c = cands[selected]
        tr = c["trajectory"]
        stroke = [patheffects.Stroke(linewidth=5.0, foreground=colors["selected_edge"]), patheffects.Normal()]
        color = colors["fallback"] if c["fallback"] else colors["status"][candidate_status(c)]
        ax.plot(tr["x"], tr["y"], color=color, linewidth=3.0, zorder=3.5, path_effects=stroke,
                linestyle=(0, (3, 1.5)) if c["fallback"] else "-", solid_capstyle="round")
        if c["fallback"]:
            ax.annotate("FALLBACK", (tr["x"][-1], tr["y"][-1]), xytext=(6, 6), textcoords="offset points",
                        fontsize=8, fontweight="bold", color=colors["fallback"], zorder=5)


def _box_artists(ax: Any, boxes: np.ndarray, faces: list[str], edges: list[str], labels: list[str]) -> None:
    from matplotlib.collections import LineCollection, PolyCollection

    from core.geometry import box_corners

    ax.add_collection(PolyCollection(list(box_corners(boxes)), facecolors=faces, edgecolors=edges, linewidths=0.8,
                                     zorder=4.0))
    tip = boxes[:, :2] + 0.5 * boxes[:, 2:3] * np.stack([np.cos(boxes[:, 4]), np.sin(boxes[:, 4])], axis=1)
    ax.add_collection(LineCollection(list(np.stack([boxes[:, :2], tip], axis=1)), colors=edges, linewidths=1.0,
                                     zorder=4.1))
    for b, text in zip(boxes, labels, strict=True):
        ax.annotate(text, (b[0], b[1]), xytext=(0, 7), textcoords="offset points", ha="center", fontsize=6,
                    zorder=4.2, clip_on=True)


def _draw_scene(ax: Any, request: Mapping[str, Any], response: Mapping[str, Any], colors: Mapping[str, Any]) -> None:
    """Histories, futures, boxes at the current state, the agent hit by the selected plan, the goal."""
    cands = response["candidates"]
    horizon = max((len(c["trajectory"]["t_s"]) - 1 for c in cands), default=1)
    sel = cands[response["selected_index"]] if response.get("selected_index") is not None else None
    hit = sel["checks"]["collision"].get("agent_id") if sel is not None else None
    ego = request["ego"]
    eh, _ = _track(ego["history"])
    ax.plot(eh[:, 0], eh[:, 1], color=colors["av"], linewidth=1.5, alpha=0.5, zorder=3.8)
    boxes = [[eh[-1, 0], eh[-1, 1], ego.get("length_m", 4.5), ego.get("width_m", 2.0), eh[-1, 2]]]
    faces, edges, labels = [colors["av"]], [colors["av_edge"]], ["AV"]
    for a in request.get("agents", []):
        hist, hv = _track(a["history"])
        fut, fv = agent_future(a, horizon)
        color = colors["agents"].get(a.get("type", "vehicle"), colors["agents"]["vehicle"])
        ax.plot(hist[hv, 0], hist[hv, 1], color=color, linewidth=1.2, alpha=0.45, zorder=3.7)
        ax.plot(fut[fv, 0], fut[fv, 1], color=color, linewidth=1.0, linestyle="--", alpha=0.8, zorder=3.7)
        cur = hist[np.flatnonzero(hv)[-1]]
        boxes.append([cur[0], cur[1], a["length_m"], a["width_m"], cur[2]])
        faces.append(color)
        edges.append(colors["agent_hit"] if a["id"] == hit else colors["agent_edge"])
        labels.append(str(a["id"]))
    _box_artists(ax, np.asarray(boxes, dtype=np.float64), faces, edges, labels)
    goal = request.get("goal", {})
    gxy = ((goal["x"], goal["y"]) if goal.get("x") is not None
           else tuple(response["route"]["polyline"][-1]))
    ax.plot(*gxy, marker="*", markersize=14, markerfacecolor=colors["goal"], markeredgecolor="white",
            linestyle="none", zorder=5)


def _legend(counts: Mapping[str, int], response: Mapping[str, Any], colors: Mapping[str, Any]) -> list:
    from matplotlib.lines import Line2D

    handles = [Line2D([], [], color=colors["status"][s], linewidth=2,
                      label=f"{colors['status_labels'][s]}: {counts[s]}") for s in colors["status_order"]]
    handles.append(Line2D([], [], color=colors["route"], linewidth=6, alpha=0.3, label="route"))
    if response.get("fallback"):
        handles.append(Line2D([], [], color=colors["fallback"], linewidth=3, linestyle="--",
                              label="fallback (selected)"))
    else:
        handles.append(Line2D([], [], color=colors["selected_edge"], linewidth=3, label="selected plan"))
    return handles
