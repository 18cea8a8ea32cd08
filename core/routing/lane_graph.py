"""The paper's routing graph: waypoints along every lane centerline, maneuvers between them as edges.

Nodes: a lane of length L gets n = max(1, round(L / spacing)) waypoints at s = i L / n, i < n (the lane
end is its successors' first waypoint, so no point is duplicated). Node ids of one lane are contiguous.

Edges (``EdgeKind``):
* STAY: waypoint i -> i+1 on the same lane.
* STRAIGHT / TURN_LEFT / TURN_RIGHT: the lane's last waypoint -> each successor lane's first waypoint,
  labelled by the successor lane's total heading change; flags mark a FORK (the lane has several
  successors) and a MERGE (the successor has several predecessors).
* LANE_CHANGE_LEFT / _RIGHT: waypoint on lane A -> the waypoint ``lane_change_length_m`` ahead on a
  parallel same-direction neighbour B. Lanelet2 finds no neighbours on the CARLA files (no shared bounds),
  so neighbours are inferred geometrically: both lanes outside intersections, headings within
  ``lane_change_max_heading_rad``, lateral offset within ``lane_change_lateral_m``, and a parallel overlap
  of at least ``lane_change_min_overlap_m``; a lane change never ends within ``lane_change_clearance_m``
  of a junction.

Edge costs come from one pluggable function of the edge table (``COST_MODELS``), so travel-time
estimates learnt from driving logs can replace the geometric model without touching the search.
"""

from __future__ import annotations

import dataclasses
import enum
import functools
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from core.errors import OffMapError, PlannerError
from core.geometry import interpolate_polyline, wrap_angle
from core.maps.types import RoadMap


class EdgeKind(enum.IntEnum):
    STAY = 0
    STRAIGHT = 1
    TURN_LEFT = 2
    TURN_RIGHT = 3
    LANE_CHANGE_LEFT = 4
    LANE_CHANGE_RIGHT = 5


FLAG_FORK = 1
FLAG_MERGE = 2
LANE_CHANGE_KINDS = (EdgeKind.LANE_CHANGE_LEFT, EdgeKind.LANE_CHANGE_RIGHT)
TURN_THRESHOLD_RAD = np.deg2rad(30.0)
OPPOSITE_MARGIN_M = 1.5   # an opposite lane this much nearer than any agreeing one: the pose faces against traffic


@dataclass(frozen=True)
class GraphConfig:
    spacing_m: float = 2.0
    lane_changes: bool = True
    lane_change_length_m: float = 12.0          # longitudinal distance a lane change takes
    lane_change_lateral_m: tuple[float, float] = (2.5, 5.0)
    lane_change_max_heading_rad: float = float(np.deg2rad(12.0))
    lane_change_min_overlap_m: float = 15.0
    lane_change_penalty_s: float = 3.0          # added to a lane change's traversal time
    lane_change_clearance_m: float = 15.0       # a lane change ends at least this far before a junction
    max_lateral_accel_mps2: float = 2.5         # speed through curves: v <= sqrt(a_lat / curvature)
    min_speed_mps: float = 2.0


@dataclass(frozen=True)
class EdgeTable:
    """Per-edge attributes, all ``(E,)``: what a cost model may use."""

    src: np.ndarray
    dst: np.ndarray
    kind: np.ndarray            # EdgeKind values
    flags: np.ndarray           # FLAG_FORK | FLAG_MERGE bits
    length_m: np.ndarray
    speed_limit_mps: np.ndarray
    curvature_1pm: np.ndarray   # |heading change| / length along the edge


CostModel = Callable[[EdgeTable, GraphConfig], np.ndarray]


def travel_time_cost(edges: EdgeTable, config: GraphConfig) -> np.ndarray:
    """Seconds: length / (speed limit, capped by the lateral-acceleration speed in curves), plus a
    flat penalty per lane change."""
    v_curve = np.sqrt(config.max_lateral_accel_mps2 / np.maximum(edges.curvature_1pm, 1e-9))
    speed = np.clip(np.minimum(edges.speed_limit_mps, v_curve), config.min_speed_mps, None)
    cost = edges.length_m / speed
    is_lc = np.isin(edges.kind, LANE_CHANGE_KINDS)
    return cost + np.where(is_lc, config.lane_change_penalty_s, 0.0)


def distance_cost(edges: EdgeTable, config: GraphConfig) -> np.ndarray:
    """Metres along the edge."""
    return edges.length_m.astype(np.float64)


COST_MODELS: dict[str, CostModel] = {"time": travel_time_cost, "distance": distance_cost}


class LaneGraph:
    """Waypoint nodes (arrays ``(N,)``) and maneuver edges (``EdgeTable``) of one map."""

    def __init__(self, road_map: RoadMap, config: GraphConfig | None = None):
        self.road_map = road_map
        self.config = config = config or GraphConfig()
        xs, hs, lanes, ss = [], [], [], []
        self.lane_first: dict[int, int] = {}
        self.lane_count: dict[int, int] = {}
        n = 0
        for lane in road_map.lanes.values():
            k = max(1, round(lane.length_m / config.spacing_m))
            s = np.arange(k) * (lane.length_m / k)
            xy, h = interpolate_polyline(lane.centerline, s)
            xs.append(xy)
            hs.append(h)
            ss.append(s)
            lanes.append(np.full(k, lane.id, dtype=np.int64))
            self.lane_first[lane.id] = n
            self.lane_count[lane.id] = k
            n += k
        self.xy = np.concatenate(xs)
        self.heading = np.concatenate(hs)
        self.lane = np.concatenate(lanes)
        self.s = np.concatenate(ss)
        self.num_nodes = n
        self._tree = cKDTree(self.xy)
        self.neighbours = self._find_neighbours()
        self.edges = self._build_edges()
        self.sections = self._road_sections()
        self.node_section = np.array([self.sections[int(l)] for l in self.lane], dtype=np.int64)

    # ------------------------------------------------------------------ construction
    def _step_m(self, lane_id: int) -> float:
        return self.road_map.lanes[lane_id].length_m / self.lane_count[lane_id]

    def _find_neighbours(self) -> dict[tuple[int, int], dict]:
        """Parallel same-direction lane pairs (A, B) with B to one side of A: {(A, B): {side, nodes}}.

        ``nodes`` are A's waypoints that have B alongside at a lane-change distance.
        """
        cfg = self.config
        lanes = self.road_map.lanes
        lo, hi = cfg.lane_change_lateral_m
        pairs: dict[tuple[int, int], dict] = {}
        inter = np.array([lanes[int(l)].is_intersection for l in self.lane])
        cand_lists = self._tree.query_ball_point(self.xy, hi + cfg.spacing_m)
        for i, cand in enumerate(cand_lists):
            if inter[i] or not cand:
                continue
            c = np.asarray(cand)
            c = c[(self.lane[c] != self.lane[i]) & ~inter[c]]
            if len(c) == 0:
                continue
            dh = np.abs(wrap_angle(self.heading[c] - self.heading[i]))
            d = self.xy[c] - self.xy[i]
            cos, sin = np.cos(self.heading[i]), np.sin(self.heading[i])
            lon = d[:, 0] * cos + d[:, 1] * sin
            lat = -d[:, 0] * sin + d[:, 1] * cos
            ok = (dh <= cfg.lane_change_max_heading_rad) & (np.abs(lat) >= lo) & (np.abs(lat) <= hi)
            ok &= np.abs(lon) <= cfg.spacing_m
            for b in set(self.lane[c[ok]].tolist()):
                sel = c[ok][self.lane[c[ok]] == b]
                side = 1 if np.median(lat[ok][self.lane[c[ok]] == b]) > 0 else -1
                key = (int(self.lane[i]), b)
                entry = pairs.setdefault(key, {"side": side, "nodes": []})
                if entry["side"] == side and len(sel):
                    entry["nodes"].append(i)
        # Keep pairs whose parallel stretch is long enough.
        out = {}
        for (a, b), e in pairs.items():
            if len(e["nodes"]) * self._step_m(a) >= cfg.lane_change_min_overlap_m:
                out[(a, b)] = {"side": e["side"], "nodes": np.array(sorted(e["nodes"]))}
        return out

    def _build_edges(self) -> EdgeTable:
        cfg = self.config
        lanes = self.road_map.lanes
        rows: list[tuple[int, int, int, int, float, float, float]] = []

        def add(u, v, k, f, L, vmax, dh):
            rows.append((int(u), int(v), int(k), int(f), float(L), float(vmax), abs(float(dh)) / max(L, 1e-6)))

        for lane in lanes.values():
            first, k = self.lane_first[lane.id], self.lane_count[lane.id]
            step = lane.length_m / k
            for i in range(k - 1):
                u = first + i
                add(u, u + 1, EdgeKind.STAY, 0, step, lane.speed_limit_mps,
                    wrap_angle(self.heading[u + 1] - self.heading[u]))
            last = first + k - 1
            for succ_id in lane.successors:
                succ = lanes[succ_id]
                turn = float(wrap_angle(succ.end_heading - succ.start_heading))
                if abs(turn) < TURN_THRESHOLD_RAD:
                    ek = EdgeKind.STRAIGHT
                else:
                    ek = EdgeKind.TURN_LEFT if turn > 0 else EdgeKind.TURN_RIGHT
                f = (FLAG_FORK if len(lane.successors) > 1 else 0) | (FLAG_MERGE if len(succ.predecessors) > 1 else 0)
                v = self.lane_first[succ_id]
                # The rest of this lane plus the (sub-tolerance) gap to the successor's start: never
                # shorter than the straight line, which keeps Euclidean heuristics admissible.
                gap = float(np.linalg.norm(succ.centerline[0] - lane.centerline[-1]))
                dh = wrap_angle(self.heading[v] - self.heading[last])
                add(last, v, ek, f, step + gap, min(lane.speed_limit_mps, succ.speed_limit_mps), dh)
        if cfg.lane_changes:
            # lanes that end at a junction (or nowhere): no lane change may finish just before their end
            before_junction = {lid for lid, l in lanes.items()
                               if not l.successors or any(lanes[s].is_intersection for s in l.successors)}
            for (_a, b), e in self.neighbours.items():
                ek = EdgeKind.LANE_CHANGE_LEFT if e["side"] > 0 else EdgeKind.LANE_CHANGE_RIGHT
                b_first, b_k = self.lane_first[b], self.lane_count[b]
                b_step = self._step_m(b)
                for u in e["nodes"]:
                    # Target: B's waypoint lane_change_length_m ahead of u's projection onto B.
                    j = int(np.argmin(np.linalg.norm(self.xy[b_first:b_first + b_k] - self.xy[u], axis=1)))
                    j += max(1, round(cfg.lane_change_length_m / b_step))
                    if j >= b_k or (j * b_step > lanes[b].length_m - cfg.lane_change_clearance_m
                                    and b in before_junction):
                        continue
                    v = b_first + j
                    L = float(np.linalg.norm(self.xy[v] - self.xy[u]))
                    add(u, v, ek, 0, L, lanes[b].speed_limit_mps, wrap_angle(self.heading[v] - self.heading[u]))
        cols = list(zip(*rows, strict=True))
        ints = [np.asarray(c, dtype=np.int64) for c in cols[:4]]
        floats = [np.asarray(c, dtype=np.float64) for c in cols[4:]]
        return EdgeTable(*ints, *floats)

    def _road_sections(self) -> dict[int, int]:
        """lane id -> road-section id. A section outside junctions is a connected group of parallel
        same-direction lanes (the neighbour relation); a junction lane belongs to the section of all
        junction lanes that join the same pair of sections."""
        lanes = self.road_map.lanes
        parent = {lid: lid for lid in lanes}

        def find(x):
            while parent[x] != x:
                parent[x] = parent[parent[x]]
                x = parent[x]
            return x

        for a, b in self.neighbours:
            parent[find(a)] = find(b)
        section = {lid: find(lid) for lid, l in lanes.items() if not l.is_intersection}
        ids = {root: i for i, root in enumerate(sorted(set(section.values())))}
        out = {lid: ids[r] for lid, r in section.items()}
        junction_groups: dict[tuple, int] = {}
        for lid, lane in lanes.items():
            if lane.is_intersection:
                key = (
                    tuple(sorted({out.get(p, -1 - p) for p in lane.predecessors})),
                    tuple(sorted({out.get(s, -1 - s) for s in lane.successors})),
                )
                out[lid] = junction_groups.setdefault(key, len(ids) + len(junction_groups))
        return out

    # ------------------------------------------------------------------ queries
    def road_route(self, lane_ids) -> tuple[tuple[int, ...], frozenset[int]]:
        """(sections passed, in order; the road-route: every lane of those sections) for a lane sequence."""
        sections: list[int] = []
        for lid in lane_ids:
            sec = self.sections[int(lid)]
            if not sections or sections[-1] != sec:
                sections.append(sec)
        wanted = set(sections)
        return tuple(sections), frozenset(l for l, sec in self.sections.items() if sec in wanted)

    def cost(self, model: str | CostModel = "time") -> np.ndarray:
        """Edge costs ``(E,)`` under a named or custom cost model."""
        if isinstance(model, str) and model not in COST_MODELS:
            raise PlannerError(f"unknown cost model {model!r}; known: {sorted(COST_MODELS)}")
        fn = COST_MODELS[model] if isinstance(model, str) else model
        c = np.asarray(fn(self.edges, self.config), dtype=np.float64)
        if c.shape != self.edges.src.shape or not np.all(np.isfinite(c)) or np.any(c < 0):
            raise ValueError("a cost model must return finite non-negative costs, one per edge")
        return c

    def travel_time_s(self) -> np.ndarray:
        return travel_time_cost(self.edges, self.config)

    def lane_nodes(self, lane_id: int) -> np.ndarray:
        if lane_id not in self.lane_first:
            raise OffMapError(f"lane {lane_id} is not in map {self.road_map.map_id}")
        return np.arange(self.lane_first[lane_id], self.lane_first[lane_id] + self.lane_count[lane_id])

    def match_pose(self, x: float, y: float, heading: float, max_distance_m: float = 5.0,
                   max_heading_diff_rad: float = float(np.deg2rad(45.0)), prefer_lanes=None) -> int:
        """Nearest waypoint whose heading agrees with the pose; OffMapError when none is near enough.
        ``prefer_lanes``: where such waypoints of these lanes exist (e.g. a route's, where lanes overlap at a
        junction), the nearest of them."""
        _check_finite(x, y, heading)
        cand = self._tree.query_ball_point([x, y], max_distance_m)
        if not cand:
            d, _ = self._tree.query([x, y])
            raise OffMapError(
                f"pose ({x:.1f}, {y:.1f}) is {d:.1f} m from the nearest lane waypoint of "
                f"{self.road_map.map_id}; the bound is {max_distance_m} m"
            )
        c = np.asarray(cand)
        dist = np.linalg.norm(self.xy[c] - [x, y], axis=1)
        dh = np.abs(wrap_angle(self.heading[c] - heading))
        ok = dh <= max_heading_diff_rad
        # A pose on a lane but facing against it must not snap to the next lane over.
        opposite = dh >= np.deg2rad(135.0)
        nearest_ok = dist[ok].min() if np.any(ok) else np.inf
        if not np.any(ok) or (np.any(opposite) and dist[opposite].min() + OPPOSITE_MARGIN_M < nearest_ok):
            raise OffMapError(
                f"no lane near ({x:.1f}, {y:.1f}) runs in heading {heading:.2f} rad "
                f"(+-{max_heading_diff_rad:.2f}) within {max_distance_m} m; is the pose against traffic?"
            )
        if prefer_lanes is not None:
            pref = ok & np.isin(self.lane[c], np.fromiter(prefer_lanes, dtype=np.int64))
            if np.any(pref):
                ok = pref
        return int(c[ok][np.argmin(dist[ok])])

    def match_goal(self, x: float, y: float, max_distance_m: float = 5.0) -> list[int]:
        """The nearest waypoint of every lane within the bound of a point (any heading). This is *not*
        what a user's goal point means (that is ``core.routing.goals``: the lane containing it); the data
        generator picks destinations this way (``Router.routes(goal_nodes=...)``)."""
        _check_finite(x, y)
        cand = self._tree.query_ball_point([x, y], max_distance_m)
        if not cand:
            d, _ = self._tree.query([x, y])
            raise OffMapError(
                f"goal ({x:.1f}, {y:.1f}) is {d:.1f} m from the nearest lane waypoint of "
                f"{self.road_map.map_id}; the bound is {max_distance_m} m"
            )
        c = np.asarray(cand)
        dist = np.linalg.norm(self.xy[c] - [x, y], axis=1)
        best: dict[int, tuple[float, int]] = {}
        for node, d in zip(c.tolist(), dist.tolist(), strict=True):
            lane = int(self.lane[node])
            if lane not in best or d < best[lane][0]:
                best[lane] = (d, node)
        return sorted(n for _, n in best.values())

    def with_config(self, **changes) -> LaneGraph:
        return LaneGraph(self.road_map, dataclasses.replace(self.config, **changes))


@functools.lru_cache(maxsize=8)
def lane_graph_for_map(map_id: str) -> LaneGraph:
    """One default lane graph per map per process, shared by evaluation, routers and the lane-follow route (it
    is read, never changed)."""
    from core.maps import load_map

    return LaneGraph(load_map(map_id))


def _check_finite(*values: float) -> None:
    if not all(np.isfinite(v) for v in values):
        raise OffMapError(f"coordinates must be finite numbers, got {values}")
