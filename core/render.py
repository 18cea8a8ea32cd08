"""Static map and route figures (PNG) with matplotlib's Agg renderer.

Everything is drawn with a handful of collections (one PolyCollection for the lane areas, one
LineCollection per line style, one PolyCollection for all direction arrows), never one artist per lane,
so a CARLA town renders in well under a second. matplotlib is imported inside the functions: importing
``core`` (and the service) must stay light, and no global pyplot state or backend is touched.

Frame: our right-handed map frame (x east, y north, metres), equal aspect.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from core.geometry import interpolate_polyline

if TYPE_CHECKING:
    from core.maps.types import RoadMap
    from core.routing.lane_graph import LaneGraph
    from core.routing.router import Route

# Colours are part of the contract with tests/test_render.py (it looks for the best route's colour).
LANE_FACE = "#d2d2d2"
INTERSECTION_FACE = "#dcdce6"        # junction lanes: a faint blue tint
LANE_EDGE = "#ffffff"                # lane bounds, drawn like lane markings
CENTERLINE = "#a6a6a6"
ARROW = "#6e6e6e"
STOP_LINE_COLORS = {"traffic_light": "#d7191c", "stop_sign": "#ff8c00", "yield_sign": "#e6c700"}
STOP_LINE_LABELS = {"traffic_light": "traffic light", "stop_sign": "stop sign", "yield_sign": "yield sign"}
BEST_ROUTE_COLOR = "#1a3cff"
ALTERNATIVE_COLORS = ("#00a65a", "#9b30d9", "#e0218a", "#8c564b", "#17becf")
GRAPH_COLOR = "#4d9da6"

ARROW_SPACING_M = 20.0
ARROW_LENGTH_M = 2.6
ARROW_HALF_WIDTH_M = 0.8
BACKGROUND = "#f7f7f4"


def render_map(
    road_map: RoadMap,
    out_path: str | Path,
    routes: Sequence[Route] = (),
    graph: LaneGraph | None = None,
    title: str | None = None,
    dpi: int = 150,
    max_size_in: float = 10.0,
    arrow_spacing_m: float = ARROW_SPACING_M,
    view: tuple[float, float, float, float] | None = None,
    legend: bool = True,
) -> Path:
    """Draw ``road_map`` (and ``routes``: the first is the best, the others alternatives) to a PNG.

    graph: when given, its waypoints and lane-change edges are overlaid (to inspect the routing graph).
    max_size_in: the longer side of the figure in inches (pixels = inches * dpi).
    view: ``(xmin, ymin, xmax, ymax)`` m to zoom into; default the whole map.
    legend: routes (length, ETA) and stop-line kinds, below the map.
    Returns the path written.
    """
    from matplotlib.figure import Figure

    out_path = Path(out_path)
    xmin, ymin, xmax, ymax = view if view is not None else road_map.extent
    margin = 0.0 if view is not None else 0.03 * max(xmax - xmin, ymax - ymin, 1.0)
    xmin, ymin, xmax, ymax = xmin - margin, ymin - margin, xmax + margin, ymax + margin
    w, h = xmax - xmin, ymax - ymin
    scale = max_size_in / max(w, h)
    fig = Figure(figsize=(max(w * scale, 3.0), max(h * scale, 3.0)), dpi=dpi, facecolor="white")
    ax = fig.add_axes((0.0, 0.0, 1.0, 1.0))
    ax.set_facecolor(BACKGROUND)
    draw_map(ax, road_map, arrow_spacing_m=arrow_spacing_m)
    if graph is not None:
        draw_graph(ax, graph)
    if routes:
        draw_routes(ax, routes)
    handles = _stop_line_legend(road_map)
    if legend and (routes or handles):
        # Below the map, so it never hides part of it.
        ax.legend(handles=[*ax.get_legend_handles_labels()[0], *handles], loc="upper center",
                  bbox_to_anchor=(0.5, -0.06), ncol=2, fontsize=8, frameon=False)
    ax.set_xlim(xmin, xmax)
    ax.set_ylim(ymin, ymax)
    ax.set_aspect("equal", adjustable="box")
    ax.set_xlabel("x [m]", fontsize=8)
    ax.set_ylabel("y [m]", fontsize=8)
    ax.tick_params(labelsize=7)
    if title is None:
        title = f"{road_map.map_id}: {len(road_map.lanes)} lanes, {road_map.total_length_m / 1000:.1f} km"
    ax.set_title(title, fontsize=10)
    fig.savefig(out_path, dpi=dpi, format="png", bbox_inches="tight", pad_inches=0.15)
    return out_path


def draw_map(ax: Any, road_map: RoadMap, arrow_spacing_m: float = ARROW_SPACING_M) -> None:
    """Lane areas, bounds, centerlines, direction arrows and stop lines onto a matplotlib Axes."""
    from matplotlib.collections import LineCollection, PolyCollection

    lanes = list(road_map.lanes.values())
    inter = [l for l in lanes if l.is_intersection]
    road = [l for l in lanes if not l.is_intersection]
    # Junction lanes overlap each other; drawing them first keeps the approach roads crisp on top.
    ax.add_collection(PolyCollection([l.polygon for l in inter], facecolors=INTERSECTION_FACE,
                                     edgecolors="none", zorder=1))
    ax.add_collection(PolyCollection([l.polygon for l in road], facecolors=LANE_FACE,
                                     edgecolors="none", zorder=1.1))
    bounds = [b for l in road for b in (l.left_bound, l.right_bound)]
    ax.add_collection(LineCollection(bounds, colors=LANE_EDGE, linewidths=0.5, zorder=1.2))
    ax.add_collection(LineCollection([l.centerline for l in lanes], colors=CENTERLINE, linewidths=0.3,
                                     zorder=1.3))
    arrows = direction_arrows(road_map, arrow_spacing_m)
    if len(arrows):
        ax.add_collection(PolyCollection(list(arrows), facecolors=ARROW, edgecolors="none", zorder=1.4))
    segs, colors = [], []
    for sl in road_map.stop_lines:
        across = np.array([-np.sin(sl.heading), np.cos(sl.heading)]) * sl.width_m / 2
        c = np.array([sl.x, sl.y])
        segs.append(np.stack([c - across, c + across]))
        colors.append(STOP_LINE_COLORS.get(sl.kind, "#000000"))
    if segs:
        ax.add_collection(LineCollection(segs, colors=colors, linewidths=1.6, zorder=1.5,
                                         capstyle="butt"))


def direction_arrows(road_map: RoadMap, spacing_m: float = ARROW_SPACING_M) -> np.ndarray:
    """Triangles ``(A, 3, 2)`` pointing along traffic, every ``spacing_m`` on non-intersection lanes
    (one at the middle of a lane shorter than that)."""
    tris = []
    for lane in road_map.lanes.values():
        if lane.is_intersection or lane.length_m < 2 * ARROW_LENGTH_M:
            continue
        n = max(1, int(lane.length_m // spacing_m))
        s = (np.arange(n) + 0.5) * (lane.length_m / n)
        xy, h = interpolate_polyline(lane.centerline, s)
        u = np.stack([np.cos(h), np.sin(h)], axis=1)
        left = np.stack([-u[:, 1], u[:, 0]], axis=1)
        tip = xy + u * (ARROW_LENGTH_M / 2)
        back = xy - u * (ARROW_LENGTH_M / 2)
        tris.append(np.stack([tip, back + left * ARROW_HALF_WIDTH_M, back - left * ARROW_HALF_WIDTH_M], axis=1))
    return np.concatenate(tris) if tris else np.zeros((0, 3, 2))


def draw_graph(ax: Any, graph: LaneGraph) -> None:
    """Waypoints as dots and lane-change edges as thin lines."""
    from matplotlib.collections import LineCollection

    from core.routing.lane_graph import LANE_CHANGE_KINDS

    e = graph.edges
    lc = np.isin(e.kind, LANE_CHANGE_KINDS)
    segs = np.stack([graph.xy[e.src[lc]], graph.xy[e.dst[lc]]], axis=1)
    if len(segs):
        ax.add_collection(LineCollection(list(segs), colors=GRAPH_COLOR, linewidths=0.3, alpha=0.6, zorder=1.6))
    ax.scatter(graph.xy[:, 0], graph.xy[:, 1], s=0.3, c=GRAPH_COLOR, linewidths=0, zorder=1.7)


def draw_routes(ax: Any, routes: Sequence[Route]) -> None:
    """The best route (first) thick on top, alternatives thinner underneath; start and goal markers.
    Each route gets a legend entry with its length and ETA."""
    for i, r in enumerate(routes):
        best = i == 0
        color = BEST_ROUTE_COLOR if best else ALTERNATIVE_COLORS[(i - 1) % len(ALTERNATIVE_COLORS)]
        name = "best route" if best else f"alternative {i}"
        label = f"{name}: {r.length_m:.0f} m, ETA {r.eta_s:.0f} s"
        if r.num_lane_changes:
            label += f", {r.num_lane_changes} lane change{'s' if r.num_lane_changes > 1 else ''}"
        ax.plot(r.polyline[:, 0], r.polyline[:, 1], color=color, linewidth=3.2 if best else 2.0,
                solid_capstyle="round", solid_joinstyle="round", zorder=3.0 if best else 2.9 - 0.01 * i,
                label=label)
    start, goal = routes[0].polyline[0], routes[0].polyline[-1]
    ax.plot(*start, marker="o", markersize=9, markerfacecolor="white", markeredgecolor="black",
            markeredgewidth=1.8, linestyle="none", zorder=4, label="start")
    ax.plot(*goal, marker="*", markersize=14, markerfacecolor="black", markeredgecolor="white",
            markeredgewidth=0.8, linestyle="none", zorder=4, label="goal")


def _stop_line_legend(road_map: RoadMap) -> list:
    from matplotlib.lines import Line2D

    present = {s.kind for s in road_map.stop_lines}
    return [Line2D([], [], color=c, linewidth=2, label=STOP_LINE_LABELS[k])
            for k, c in STOP_LINE_COLORS.items() if k in present]
