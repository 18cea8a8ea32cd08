"""Static map and route figures (PNG), and segment figures (PNG, animated GIF), with matplotlib's Agg renderer.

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
from core.scene import CURRENT_STEP, DT_S

if TYPE_CHECKING:
    from core.maps.types import RoadMap
    from core.metrics.closed_loop import SegmentChecks
    from core.routing.lane_graph import LaneGraph
    from core.routing.router import Route
    from core.scene import Segment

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


# ---------------------------------------------------------------------------------------------- segments
# Colours of the segment figure (tests/test_render_segment.py looks for the AV's colour).
AV_COLOR = "#ff6f00"
AV_EDGE = "#7a2e00"
AGENT_TYPE_COLORS = {0: "#5b84b1", 1: "#8e6c2f", 2: "#7b3294"}       # AGENT_VEHICLE, _CYCLIST, _PEDESTRIAN
AGENT_TYPE_LABELS = {0: "vehicle", 1: "cyclist", 2: "pedestrian"}
AGENT_EDGE = "#1f2f40"
LIGHT_STATE_COLORS = {0: "#9e9e9e", 1: "#e31a1c", 2: "#ffc400", 3: "#1fa83a"}  # LIGHT_UNKNOWN, _RED, ...
LIGHT_STATE_LABELS = {0: "light unknown", 1: "light red", 2: "light yellow", 3: "light green"}
FAILURE_COLOR = "#d00000"
FAILURE_KINDS = (("collision", "collision_steps"), ("off-road", "offroad_steps"),
                 ("route failure", "route_failure_steps"))
SEGMENT_VIEW_M = 60.0                # half the side of the auto view window
SEGMENT_VIEW_MARGIN_M = 15.0         # around the AV's whole trajectory when it is longer than the window
SEGMENT_FIGSIZE_IN = (8.0, 8.8)
SEGMENT_AXES_RECT = (0.08, 0.13, 0.9, 0.79)      # figure fraction; the legend lives below, the title above


def render_segment(
    segment: Segment,
    out_path: str | Path,
    step: int = CURRENT_STEP,
    rollout: Segment | None = None,
    checks: SegmentChecks | None = None,
    view_m: float = SEGMENT_VIEW_M,
    view: tuple[float, float, float, float] | None = None,
    dpi: int = 120,
    road_map: RoadMap | None = None,
) -> Path:
    """Draw one segment at ``step`` (0..T-1, default ``CURRENT_STEP``) to a PNG; returns the path written.

    Static layers: the lanes in view (``draw_map``), every agent's past (steps ``0..CURRENT_STEP``, faded)
    and logged future (dashed), the rollout's futures where they differ from the log (solid), the AV's
    logged route and the alternatives (legend), and the first failure of each kind (red X, listed in the
    title). Dynamic layers (what ``render_segment_gif`` updates per frame): every valid agent's box at
    ``step`` with a heading tick and its id (the AV in ``AV_COLOR``, labelled "AV"), the traffic lights'
    states at ``step`` on their stop lines, the step/time text.

    rollout: ``segment`` with simulated futures (see ``core.metrics.closed_loop.segment_checks``); its
    states are the ones drawn, the segment's are the log. checks: per-step failures; computed from
    ``rollout`` against ``segment`` when not given (none without a rollout; pass ``rollout=segment`` to
    check the log itself). view: ``(xmin, ymin, xmax, ymax)`` m; default a square of half side ``view_m``
    (at least the AV's whole trajectory plus a margin) centred on the AV's trajectory.
    road_map: the segment's map (default ``load_map(segment.map_id)``).
    """
    fig = _SegmentFigure(segment, rollout=rollout, checks=checks, view_m=view_m, view=view, road_map=road_map)
    fig.set_step(step)
    out_path = Path(out_path)
    fig.figure.savefig(out_path, dpi=dpi, format="png")
    return out_path


def render_segment_gif(
    segment: Segment,
    out_path: str | Path,
    every: int = 3,
    rollout: Segment | None = None,
    checks: SegmentChecks | None = None,
    view_m: float = SEGMENT_VIEW_M,
    view: tuple[float, float, float, float] | None = None,
    dpi: int = 72,
    fps: int | None = None,
    road_map: RoadMap | None = None,
) -> Path:
    """An animated GIF of steps ``0, every, 2 every, ..`` of the segment (same layers as ``render_segment``).

    The figure and its static layers are built once and rendered once: the first frame caches the
    rendered background without the dynamic artists, and every frame restores it and draws only the boxes,
    heading ticks, id labels, light markers, time text (and the failure marks, to keep them on top) with
    ``matplotlib.animation.PillowWriter`` writing the GIF. fps: default about real time
    (``round(1 / (every * DT_S))``, at least 1). Returns the path written.
    """
    if every < 1:
        raise ValueError(f"every must be >= 1, got {every}")
    fig = _SegmentFigure(segment, rollout=rollout, checks=checks, view_m=view_m, view=view, road_map=road_map)
    fig.figure.set_dpi(dpi)          # the blitted canvas renders at the figure's own dpi
    out_path = Path(out_path)
    writer = _blit_writer(fig, fps if fps is not None else max(1, round(1.0 / (every * DT_S))))
    with writer.saving(fig.figure, str(out_path), dpi):
        for k in range(0, segment.agents.num_steps, every):
            fig.set_step(k)
            writer.grab_frame()
    return out_path


def _blit_writer(scene: _SegmentFigure, fps: int) -> Any:
    """A ``PillowWriter`` whose frames are the cached static background plus ``scene``'s dynamic artists
    (instead of a full ``savefig`` per frame)."""
    from matplotlib.animation import PillowWriter
    from PIL import Image

    class BlitPillowWriter(PillowWriter):
        _frames: list[Any]

        def setup(self, fig: Any, outfile: Any, dpi: float | None = None) -> None:
            super().setup(fig, outfile, dpi=dpi)
            self._background: Any = None

        def grab_frame(self, **savefig_kwargs: Any) -> None:
            canvas = scene.canvas
            if self._background is None:
                for a in scene.overlay:
                    a.set_visible(False)
                canvas.draw()
                self._background = canvas.copy_from_bbox(self.fig.bbox)
                for a in scene.overlay:
                    a.set_visible(True)
                scene.set_step(scene.step)               # label visibility back to the current step's
            else:
                canvas.restore_region(self._background)
            for a in scene.overlay:
                if a.get_visible():
                    self.fig.draw_artist(a)
            w, h = canvas.get_width_height()
            self._frames.append(Image.frombuffer("RGBA", (w, h), canvas.buffer_rgba(), "raw", "RGBA", 0, 1)
                                .convert("RGB"))

    return BlitPillowWriter(fps=fps)


def first_failures(checks: SegmentChecks, num_steps: int) -> list[tuple[str, int, np.ndarray]]:
    """``(kind, segment step, AV position (2,))`` of the first failing step of each kind in ``checks``
    (its arrays start at ``num_steps - len(checks.ego_boxes)``)."""
    start = num_steps - len(checks.ego_boxes)
    out = []
    for kind, attr in FAILURE_KINDS:
        failing = np.flatnonzero(getattr(checks, attr))
        if len(failing):
            k = int(failing[0])
            out.append((kind, start + k, np.asarray(checks.ego_boxes[k, :2], dtype=np.float64)))
    return out


def segment_view(segment: Segment, view_m: float = SEGMENT_VIEW_M,
                 rollout: Segment | None = None) -> tuple[float, float, float, float]:
    """The auto view: a square of half side ``view_m`` centred on the AV's trajectory (log and rollout),
    grown to hold all of it plus ``SEGMENT_VIEW_MARGIN_M``."""
    pts = [seg.agents.xy[seg.ego_index][seg.agents.valid[seg.ego_index]]
           for seg in (segment, rollout) if seg is not None]
    xy = np.concatenate(pts)
    lo, hi = xy.min(axis=0), xy.max(axis=0)
    c = (lo + hi) / 2
    half = max(view_m, float(np.max(hi - lo)) / 2 + SEGMENT_VIEW_MARGIN_M)
    return float(c[0] - half), float(c[1] - half), float(c[0] + half), float(c[1] + half)


def _valid_runs(xy: np.ndarray, valid: np.ndarray) -> list[np.ndarray]:
    """The stretches of consecutive valid steps of one agent with at least two points."""
    idx = np.flatnonzero(valid)
    if len(idx) < 2:
        return []
    breaks = np.flatnonzero(np.diff(idx) > 1) + 1
    return [xy[r] for r in np.split(idx, breaks) if len(r) >= 2]


def _map_in_view(road_map: RoadMap, view: tuple[float, float, float, float], margin_m: float = 10.0) -> RoadMap:
    """The lanes (and stop lines) whose bounds reach into ``view``: a town has hundreds, a view a few dozen."""
    from dataclasses import replace

    xmin, ymin, xmax, ymax = view[0] - margin_m, view[1] - margin_m, view[2] + margin_m, view[3] + margin_m
    lanes = {}
    for lid, lane in road_map.lanes.items():
        pts = lane.polygon
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        if lo[0] <= xmax and hi[0] >= xmin and lo[1] <= ymax and hi[1] >= ymin:
            lanes[lid] = lane
    stops = tuple(s for s in road_map.stop_lines if xmin <= s.x <= xmax and ymin <= s.y <= ymax)
    return replace(road_map, lanes=lanes, stop_lines=stops)


class _SegmentFigure:
    """One figure for one segment: static layers built once, ``set_step`` moves the dynamic artists."""

    def __init__(self, segment: Segment, rollout: Segment | None, checks: SegmentChecks | None,
                 view_m: float, view: tuple[float, float, float, float] | None, road_map: RoadMap | None):
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.collections import LineCollection, PolyCollection
        from matplotlib.figure import Figure

        from core.maps import load_map

        segment.validate()
        if rollout is not None and rollout.agents.x.shape != segment.agents.x.shape:
            raise ValueError(f"rollout {rollout.agents.x.shape} and segment {segment.agents.x.shape} differ in shape")
        if road_map is None:
            road_map = load_map(segment.map_id)
        if road_map.map_id != segment.map_id:
            raise ValueError(f"road map {road_map.map_id!r} is not the segment's map {segment.map_id!r}")
        if checks is None and rollout is not None:
            from core.evaluation import _map_context
            from core.metrics.closed_loop import segment_checks

            graph, index = _map_context(segment.map_id)
            checks = segment_checks(rollout, segment, graph, index)
        if view is None:
            view = segment_view(segment, view_m, rollout)
        if not (view[0] < view[2] and view[1] < view[3]):
            raise ValueError(f"view needs xmin < xmax and ymin < ymax, got {view}")
        self.segment = segment
        self.scene = rollout if rollout is not None else segment            # the states drawn
        agents = self.scene.agents
        ego = self.scene.ego_index
        self.num_steps = agents.num_steps

        self.figure = fig = Figure(figsize=SEGMENT_FIGSIZE_IN, facecolor="white")
        self.canvas = FigureCanvasAgg(fig)
        ax = fig.add_axes(SEGMENT_AXES_RECT)
        ax.set_facecolor(BACKGROUND)
        ax.set_xlim(view[0], view[2])
        ax.set_ylim(view[1], view[3])
        ax.set_aspect("equal", adjustable="box")
        ax.set_xlabel("x [m]", fontsize=8)
        ax.set_ylabel("y [m]", fontsize=8)
        ax.tick_params(labelsize=7)
        local_map = _map_in_view(road_map, view)
        draw_map(ax, local_map)

        # Routes: the logged one on top of the alternatives.
        routes = [("logged route", segment.logged_route, BEST_ROUTE_COLOR)]
        routes += [(f"alternative {i + 1}", r, ALTERNATIVE_COLORS[i % len(ALTERNATIVE_COLORS)])
                   for i, r in enumerate(segment.alternative_routes)]
        self.route_handles = [
            ax.plot(r.polyline[:, 0], r.polyline[:, 1], color=color, linewidth=2.6 if i == 0 else 1.8,
                    alpha=0.55, solid_capstyle="round", zorder=2.0 - 0.01 * i, label=label)[0]
            for i, (label, r, color) in enumerate(routes)]

        # Trajectories: one LineCollection per style for all agents.
        colors = [AV_COLOR if a == ego else AGENT_TYPE_COLORS.get(int(t), AGENT_TYPE_COLORS[0])
                  for a, t in enumerate(self.scene.agent_type)]
        self.colors = colors
        log = segment.agents
        xy_log, xy_scene = log.xy, agents.xy
        hist = slice(0, CURRENT_STEP + 1)
        fut = slice(CURRENT_STEP, self.num_steps)
        layers: list[tuple[np.ndarray, np.ndarray, dict[str, Any]]] = [
            (xy_scene[:, hist], agents.valid[:, hist], {"alpha": 0.35, "linestyles": "solid", "zorder": 2.2}),
            (xy_log[:, fut], log.valid[:, fut], {"alpha": 0.75, "linestyles": (0, (3, 2)), "zorder": 2.3}),
        ]
        if rollout is not None:
            changed = np.any((np.abs(xy_scene - xy_log).max(axis=-1) > 1e-3) | (agents.valid != log.valid), axis=1)
            mask = agents.valid[:, fut] & changed[:, None]
            layers.append((xy_scene[:, fut], mask, {"alpha": 0.9, "linestyles": "solid", "zorder": 2.4}))
        for xy, valid, style in layers:
            segs, cols, widths = [], [], []
            for a in range(agents.num_agents):
                runs = _valid_runs(xy[a], valid[a])
                segs += runs
                cols += [colors[a]] * len(runs)
                widths += [(2.0 if a == ego else 1.0)] * len(runs)
            if segs:
                ax.add_collection(LineCollection(segs, colors=cols, linewidths=widths, capstyle="round", **style))

        # Dynamic: boxes, heading ticks, labels, lights, time.
        self.boxes = PolyCollection([], linewidths=0.6, zorder=5)
        self.ticks = LineCollection([], colors="#111111", linewidths=0.9, zorder=5.1)
        ax.add_collection(self.boxes)
        ax.add_collection(self.ticks)
        self.labels = [ax.text(0.0, 0.0, "AV" if a == ego else str(int(i)), fontsize=7 if a == ego else 6,
                               fontweight="bold" if a == ego else "normal", ha="center", va="bottom",
                               color="#000000", zorder=6, clip_on=True, visible=False)
                       for a, i in enumerate(self.scene.agent_ids)]
        lights = road_map.lights
        shown = [k for k, lid in enumerate(segment.light_ids) if int(lid) in lights]
        self.light_rows = np.array(shown, dtype=np.int64)
        stops = [lights[int(segment.light_ids[k])] for k in shown]
        light_segs = []
        for sl in stops:
            across = np.array([-np.sin(sl.heading), np.cos(sl.heading)]) * sl.width_m / 2
            c = np.array([sl.x, sl.y])
            light_segs.append(np.stack([c - across, c + across]))
        self.light_lines = LineCollection(light_segs, linewidths=3.0, capstyle="butt", zorder=4.0)
        ax.add_collection(self.light_lines)
        centres = np.array([[s.x, s.y] for s in stops]).reshape(-1, 2)
        self.light_dots = ax.scatter(centres[:, 0], centres[:, 1], s=22, edgecolors="#222222", linewidths=0.6,
                                     zorder=4.1)
        self.time_text = ax.text(0.01, 0.99, "", transform=ax.transAxes, ha="left", va="top", fontsize=8,
                                 zorder=7, bbox={"boxstyle": "round,pad=0.3", "facecolor": "white", "alpha": 0.85,
                                                 "edgecolor": "#999999"})

        # Failures: the first step of each kind, at the AV's position then.
        self.failures = first_failures(checks, self.num_steps) if checks is not None else []
        failure_artists: list[Any] = []
        for kind, k, p in self.failures:
            failure_artists += ax.plot(p[0], p[1], marker="X", markersize=13, markerfacecolor=FAILURE_COLOR,
                                       markeredgecolor="white", markeredgewidth=1.0, linestyle="none", zorder=8)
            failure_artists.append(ax.annotate(f"{kind} @ {k}", (p[0], p[1]), xytext=(7, -9),
                                               textcoords="offset points", fontsize=7, color=FAILURE_COLOR,
                                               fontweight="bold", zorder=8, annotation_clip=True))
        # What changes per frame, in drawing order (the failure marks stay on top of the boxes).
        self.overlay: list[Any] = [self.light_lines, self.light_dots, self.boxes, self.ticks, *self.labels,
                                   *failure_artists, self.time_text]
        self.step = CURRENT_STEP

        title = f"{segment.segment_id}  ({segment.map_id}, {agents.num_agents} agents)"
        if checks is not None:
            listed = "; ".join(f"{kind} @ step {k} ({(k - CURRENT_STEP) * DT_S:+.2f} s)"
                               for kind, k, _ in self.failures)
            title += "\n" + (f"failures: {listed}" if listed else "checks: no collision, off-road or route failure")
        ax.set_title(title, fontsize=9, color=FAILURE_COLOR if self.failures else "#000000")
        fig.legend(handles=self._legend_handles(rollout is not None), loc="lower center", ncol=4, fontsize=7,
                   frameon=False, bbox_to_anchor=(0.5, 0.0))

    def _legend_handles(self, with_rollout: bool) -> list:
        from matplotlib.lines import Line2D
        from matplotlib.patches import Patch

        handles: list[Any] = list(self.route_handles)
        handles.append(Patch(facecolor=AV_COLOR, edgecolor=AV_EDGE, label="AV"))
        types = {int(t) for a, t in enumerate(self.scene.agent_type) if a != self.scene.ego_index}
        handles += [Patch(facecolor=AGENT_TYPE_COLORS[t], edgecolor=AGENT_EDGE, label=AGENT_TYPE_LABELS[t])
                    for t in sorted(types) if t in AGENT_TYPE_COLORS]
        handles.append(Line2D([], [], color="#555555", alpha=0.45, linewidth=1.5, label="past"))
        handles.append(Line2D([], [], color="#555555", linestyle=(0, (3, 2)), linewidth=1.2, label="logged future"))
        if with_rollout:
            handles.append(Line2D([], [], color="#555555", linewidth=1.5, label="rollout future"))
        states = {int(s) for s in np.unique(self.segment.light_states[self.light_rows])}
        handles += [Line2D([], [], color=LIGHT_STATE_COLORS[s], marker="o", markeredgecolor="#222222", linewidth=3,
                           label=LIGHT_STATE_LABELS[s]) for s in sorted(states) if s in LIGHT_STATE_COLORS]
        if self.failures:
            handles.append(Line2D([], [], marker="X", markersize=9, markerfacecolor=FAILURE_COLOR,
                                  markeredgecolor="white", linestyle="none", label="first failure"))
        return handles

    def set_step(self, step: int) -> None:
        """Move the boxes, ticks, labels, light colours and time text to ``step``."""
        from core.geometry import box_corners

        if not 0 <= step < self.num_steps:
            raise ValueError(f"step must be in [0, {self.num_steps - 1}], got {step}")
        self.step = step
        agents = self.scene.agents
        ego = self.scene.ego_index
        valid = np.flatnonzero(agents.valid[:, step])
        # The AV last, so it is drawn on top of anything it overlaps.
        valid = np.concatenate([valid[valid != ego], valid[valid == ego]])
        boxes = agents.boxes()[valid, step].astype(np.float64)                    # (V, 5)
        self.boxes.set_verts(list(box_corners(boxes)))
        self.boxes.set_facecolor([self.colors[a] for a in valid])
        self.boxes.set_edgecolor([AV_EDGE if a == ego else AGENT_EDGE for a in valid])
        length, h = boxes[:, 2], boxes[:, 4]
        u = np.stack([np.cos(h), np.sin(h)], axis=1)
        centre = boxes[:, :2]
        self.ticks.set_segments(list(np.stack([centre, centre + u * (length / 2)[:, None]], axis=1)))
        shown = set(valid.tolist())
        for a, label in enumerate(self.labels):
            label.set_visible(a in shown)
            if a in shown:
                label.set_position((float(agents.x[a, step]),
                                    float(agents.y[a, step] + 0.5 * max(agents.length[a, step], agents.width[a, step])
                                          + 0.4)))
        if len(self.light_rows):
            states = self.segment.light_states[self.light_rows, step]
            cols = [LIGHT_STATE_COLORS.get(int(s), LIGHT_STATE_COLORS[0]) for s in states]
            self.light_lines.set_colors(cols)
            self.light_dots.set_facecolor(cols)
        self.time_text.set_text(f"step {step}/{self.num_steps - 1}   t = {(step - CURRENT_STEP) * DT_S:+.2f} s")
