"""The high-level router: bidirectional A* with ALT over the lane waypoint graph, plus alternatives.

``Router(graph, cost="time")`` preprocesses landmarks once; ``route(start_pose, goal)`` returns the
lowest-cost ``Route``; ``routes(..., alternatives=k)`` adds up to k-1 distinct alternatives found with the
penalty method and accepted under ``AlternativeBounds``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from core.errors import NoRouteError, PlannerError
from core.geometry import project_to_polyline
from core.maps.lane_index import LaneIndex
from core.routing import search
from core.routing.goals import GoalMatch, match_goal_lane, match_goal_point
from core.routing.landmarks import csr_layout, select_landmarks
from core.routing.lane_graph import LANE_CHANGE_KINDS, CostModel, EdgeKind, LaneGraph


@dataclass(frozen=True)
class AlternativeBounds:
    """An alternative is admissible if its cost <= max_stretch * best cost and at most max_shared of
    its length lies on road sections of an already accepted route."""

    max_stretch: float = 1.25
    max_shared: float = 0.8
    penalty_factor: float = 1.6     # multiplies the cost of edges on road sections already used
    max_iterations: int = 12


@dataclass(frozen=True)
class Route:
    """A route through the lane graph.

    nodes: (M,) waypoint ids, start to goal. lane_ids: lanes in driving order (consecutive unique).
    polyline: (M, 2) m. road_lanes: the road-route, every lane of every road section passed (parallel
    same-direction lanes included). edge_kinds: (M-1,) EdgeKind values.
    """

    map_id: str
    nodes: np.ndarray
    lane_ids: tuple[int, ...]
    polyline: np.ndarray
    edge_kinds: np.ndarray
    length_m: float
    eta_s: float
    cost: float
    cost_model: str
    road_lanes: frozenset[int]
    sections: tuple[int, ...]
    settled_nodes: int = 0
    meta: dict = field(default_factory=dict)

    @property
    def num_lane_changes(self) -> int:
        return int(np.isin(self.edge_kinds, LANE_CHANGE_KINDS).sum())

    def to_dict(self) -> dict:
        return {
            "map_id": self.map_id,
            "lane_ids": list(self.lane_ids),
            "road_lane_ids": sorted(self.road_lanes),
            "polyline": np.round(self.polyline, 3).tolist(),
            "length_m": round(self.length_m, 3),
            "eta_s": round(self.eta_s, 3),
            "cost": round(self.cost, 6),
            "cost_model": self.cost_model,
            "num_lane_changes": self.num_lane_changes,
            "maneuvers": [EdgeKind(k).name.lower() for k in self.edge_kinds if k != EdgeKind.STAY],
            **({"goal": self.meta["goal"]} if "goal" in self.meta else {}),
        }


class Router:
    def __init__(self, graph: LaneGraph, cost: str | CostModel = "time", lane_changes: bool = True,
                 num_landmarks: int = 16, seed: int = 0, lane_index: LaneIndex | None = None):
        self.graph = graph
        self.cost_name = cost if isinstance(cost, str) else getattr(cost, "__name__", "custom")
        e = graph.edges
        w = graph.cost(cost)
        keep = np.ones(len(w), dtype=bool) if lane_changes else ~np.isin(e.kind, LANE_CHANGE_KINDS)
        self.lane_changes = lane_changes
        self._edge_src, self._edge_dst, self._edge_w = e.src[keep], e.dst[keep], w[keep]
        self._edge_kind = e.kind[keep]
        self._edge_time = graph.travel_time_s()[keep]
        self._edge_len = e.length_m[keep]
        n = graph.num_nodes
        self._fwd_layout = csr_layout(n, self._edge_src, self._edge_dst)
        self._rev_layout = csr_layout(n, self._edge_dst, self._edge_src)
        self.fwd = self._fwd_layout.with_weights(self._edge_w)
        self.rev = self._rev_layout.with_weights(self._edge_w)
        self.landmarks, self.d_from, self.d_to = select_landmarks(n, *self.fwd, count=num_landmarks, seed=seed)
        # Admissible Euclidean scale: metres -> cost units never overestimating any edge.
        chord = np.linalg.norm(graph.xy[self._edge_dst] - graph.xy[self._edge_src], axis=1)
        ratio = np.where(chord > 1e-9, self._edge_w / np.maximum(chord, 1e-9), np.inf)
        self.euclid_scale = float(min(ratio.min(), 1.0 if self.cost_name == "distance" else np.inf))
        self._lane_index = lane_index        # built on first use unless the caller shares one

    # ------------------------------------------------------------------ node-level search
    def shortest_path(self, s: int, t: int, method: str = "bidirectional_alt",
                      weights: np.ndarray | None = None) -> tuple[float, np.ndarray, int]:
        """(cost, node path, settled nodes) between waypoints; ``method`` in
        dijkstra | astar (Euclidean) | alt (unidirectional) | bidirectional_alt."""
        fwd, rev = self.fwd, self.rev
        if weights is not None:
            fwd = self._fwd_layout.with_weights(weights)
            rev = self._rev_layout.with_weights(weights)
        xy, df, dt = self.graph.xy, self.d_from, self.d_to
        if method == "bidirectional_alt":
            return search.bidirectional_alt(*fwd, *rev, s, t, df, dt)
        mode = {"dijkstra": 0, "astar": 1, "alt": 2}.get(method)
        if mode is None:
            raise PlannerError(f"unknown search method {method!r}")
        return search.unidirectional(*fwd, s, t, mode, xy, self.euclid_scale, df, dt)

    # ------------------------------------------------------------------ routes
    def route(self, start: tuple[float, float, float], goal: tuple[float, float] | None = None,
              goal_lane: int | None = None, max_match_m: float = 5.0, goal_heading: float | None = None) -> Route:
        """Lowest-cost route from a pose (x, y, heading) to a goal point or lane."""
        return self.routes(start, goal, goal_lane, alternatives=1, max_match_m=max_match_m,
                           goal_heading=goal_heading)[0]

    def routes(self, start: tuple[float, float, float], goal: tuple[float, float] | None = None,
               goal_lane: int | None = None, alternatives: int = 1, bounds: AlternativeBounds | None = None,
               max_match_m: float = 5.0, goal_node: int | None = None, goal_heading: float | None = None,
               goal_nodes: Sequence[int] | None = None) -> list[Route]:
        """The best route first, then up to ``alternatives - 1`` admissible alternatives.

        The goal is one of: a point ``goal`` (x, y) with an optional ``goal_heading``, or a lane
        ``goal_lane`` (its start), both resolved by ``core.routing.goals`` (the lane containing the point;
        the match radius only when none does) -- a goal behind the start on the start's own lane is a
        route around the block, never a 0 m one; or, for callers that already have them, a waypoint id
        ``goal_node`` or several ``goal_nodes`` (the cheapest is taken; used exactly as given). Each route's
        ``meta["goal"]`` says how a point or lane goal was matched."""
        s = self.graph.match_pose(float(start[0]), float(start[1]), float(start[2]), max_distance_m=max_match_m)
        match: GoalMatch | None = None
        if goal_node is not None or goal_nodes is not None:
            if (goal_node is not None) == (goal_nodes is not None) or goal is not None or goal_lane is not None:
                raise PlannerError("give exactly one goal: a point, a lane, a waypoint or waypoints")
            nodes = [int(goal_node)] if goal_node is not None else [int(n) for n in goal_nodes or ()]
            if not nodes or not all(0 <= n < self.graph.num_nodes for n in nodes):
                raise PlannerError(f"goal waypoints {nodes} are not in the graph")
            targets = [(n, False) for n in nodes]
        else:
            match = self.match_goal(goal, goal_lane, goal_heading, max_match_m)
            targets = [self._target(s, start, match)]
        best = self._best_to_targets(s, targets, None)
        if best is None:
            raise NoRouteError(self._no_route_reason(s, [t for t, _ in targets]))
        routes = [self._make_route(*best)]
        if alternatives > 1:
            routes += self._alternatives(s, targets, routes[0], alternatives - 1, bounds or AlternativeBounds())
        if match is not None:
            routes = [dataclasses.replace(r, meta={**r.meta, "goal": match.to_dict()}) for r in routes]
        return routes

    def route_along(self, start: tuple[float, float, float], lane_ids: Sequence[int],
                    max_match_m: float = 5.0) -> Route:
        """The lowest-cost route from a pose to the end of the last of ``lane_ids`` (a lane sequence in driving
        order, e.g. a client's own mission plan) that never leaves that sequence's road-route (every lane of
        every road section it passes; ``LaneGraph.road_route``): lane changes within those sections are
        allowed, other roads are not. The start must be matched to a lane of the road-route."""
        g = self.graph
        lanes = [int(x) for x in lane_ids]
        if not lanes:
            raise PlannerError("a route needs at least one lane")
        unknown = [lid for lid in lanes if lid not in g.sections]
        if unknown:
            raise PlannerError(f"lane(s) {unknown[:5]} are not lanes of {g.road_map.map_id}")
        _, road = g.road_route(lanes)
        s = g.match_pose(float(start[0]), float(start[1]), float(start[2]), max_distance_m=max_match_m,
                         prefer_lanes=road)
        if int(g.lane[s]) not in road:
            raise NoRouteError(f"the start is on lane {int(g.lane[s])}, which is not on the given route's road "
                               f"sections (lanes {sorted(road)[:8]}{'...' if len(road) > 8 else ''})")
        on_road = np.isin(g.lane, np.fromiter(road, dtype=np.int64))
        weights = np.where(on_road[self._edge_dst] & on_road[self._edge_src], self._edge_w, np.inf)
        goal = int(g.lane_nodes(lanes[-1])[-1])
        best = self._best_to_targets(s, [(goal, False)], weights)
        if best is None:
            raise NoRouteError(f"no path on {g.road_map.map_id} from lane {int(g.lane[s])} to the end of lane "
                               f"{lanes[-1]} within the given route's road sections (are the lanes in driving "
                               "order and connected?)")
        # on route means on the given lanes' road-route, as the evaluation judges it: the path's own road
        # lanes begin where the start was matched, which at a lane's end can be the next lane's first
        # waypoint, leaving out the lane the AV is still on (every candidate then fails the route check)
        return dataclasses.replace(self._make_route(*best), meta={"along": lanes}, road_lanes=road)

    def match_goal(self, goal: tuple[float, float] | None = None, goal_lane: int | None = None,
                   goal_heading: float | None = None, max_match_m: float = 5.0) -> GoalMatch:
        """The goal's lane and place on it (``core.routing.goals``)."""
        if (goal is None) == (goal_lane is None):
            raise PlannerError("give exactly one of a goal point or a goal lane")
        if goal_lane is not None:
            if goal_heading is not None:
                raise PlannerError("a goal heading goes with a goal point, not a goal lane")
            return match_goal_lane(self.graph, int(goal_lane))
        assert goal is not None
        return match_goal_point(self.graph, self.lane_index, float(goal[0]), float(goal[1]),
                                None if goal_heading is None else float(goal_heading), max_distance_m=max_match_m)

    def _target(self, s: int, start: tuple[float, float, float], match: GoalMatch) -> tuple[int, bool]:
        """(target waypoint, must leave the start first). On the start's own lane a goal behind the start
        must be reached by going round (the search alone would answer 0 m when both share a waypoint); one
        ahead never targets a waypoint behind the start."""
        if int(self.graph.lane[s]) != match.lane_id:
            return match.node, False
        lane = self.graph.road_map.lanes[match.lane_id]
        s_start, _ = project_to_polyline(np.array([[float(start[0]), float(start[1])]]), lane.centerline)
        if match.s_m < float(s_start[0]):
            return match.node, True
        return max(match.node, s), False

    def _best_to_targets(self, s, targets, weights):
        best = None
        w = self._edge_w if weights is None else weights
        for t, around in targets:
            if around:
                # leave s by each of its out-edges, then the shortest path back to t
                for e in np.flatnonzero(self._edge_src == s).tolist():
                    cost, path, settled = self.shortest_path(int(self._edge_dst[e]), t, weights=weights)
                    cost += float(w[e])
                    if np.isfinite(cost) and (best is None or cost < best[0]):
                        best = (cost, np.concatenate([[s], path]).astype(path.dtype), settled)
                continue
            cost, path, settled = self.shortest_path(s, t, weights=weights)
            if np.isfinite(cost) and (best is None or cost < best[0]):
                best = (cost, path, settled)
        return best

    def _no_route_reason(self, s: int, targets: list[int]) -> str:
        g = self.graph
        lane = int(g.lane[s])
        reasons = []
        for t in targets:
            if search.alt_lower_bound(self.d_from, self.d_to, s, t) == np.inf:
                reasons.append(f"lane {int(g.lane[t])} cannot be reached from lane {lane} (the landmarks "
                               f"prove it: they lie in different strongly connected parts of the road network)")
            else:
                reasons.append(f"no path from lane {lane} to lane {int(g.lane[t])}")
        extra = "" if self.lane_changes else " with lane changes disabled"
        return f"no route{extra} on {g.road_map.map_id}: " + "; ".join(reasons)

    def _edge_index(self, path: np.ndarray) -> np.ndarray:
        """Edge ids along a node path. The search collapses parallel edges to the cheapest, so look edges
        up by (src, dst) among the cheapest of each pair."""
        keys, edge_of = self._pair_keys()
        want = path[:-1].astype(np.int64) * self.graph.num_nodes + path[1:]
        pos = np.searchsorted(keys, want)
        if np.any(pos >= len(keys)) or np.any(keys[np.minimum(pos, len(keys) - 1)] != want):
            raise PlannerError("path uses an edge that is not in the graph")
        return edge_of[pos]

    def _pair_keys(self) -> tuple[np.ndarray, np.ndarray]:
        if not hasattr(self, "_pairs"):
            key = self._edge_src * self.graph.num_nodes + self._edge_dst
            order = np.lexsort((self._edge_w, key))                  # by pair, cheapest first
            first = np.ones(len(order), dtype=bool)
            first[1:] = key[order][1:] != key[order][:-1]
            self._pairs = (key[order][first], order[first])
        return self._pairs

    def _make_route(self, cost: float, path: np.ndarray, settled: int) -> Route:
        g = self.graph
        idx = self._edge_index(path) if len(path) > 1 else np.zeros(0, dtype=np.int64)
        lanes: list[int] = []
        for lid in g.lane[path].tolist():
            if not lanes or lanes[-1] != lid:
                lanes.append(lid)
        sections, road_lanes = g.road_route(lanes)
        return Route(
            map_id=g.road_map.map_id,
            nodes=path,
            lane_ids=tuple(lanes),
            polyline=g.xy[path],
            edge_kinds=self._edge_kind[idx],
            length_m=float(self._edge_len[idx].sum()),
            eta_s=float(self._edge_time[idx].sum()),
            cost=float(cost),
            cost_model=self.cost_name,
            road_lanes=road_lanes,
            sections=tuple(sections),
            settled_nodes=int(settled),
        )

    def _alternatives(self, s, targets, best: Route, k: int, bounds: AlternativeBounds) -> list[Route]:
        """Penalty method: inflate the cost of every edge on road sections already used, search again,
        accept a candidate if, under the *original* costs, it meets ``bounds``."""
        g = self.graph
        edge_section = g.node_section[self._edge_src]
        weights = self._edge_w.copy()
        accepted = [best]
        last = best
        for _ in range(bounds.max_iterations):
            if len(accepted) > k:
                break
            # Penalise the sections of the last candidate, accepted or not, so a rejected one
            # cannot come back round after round.
            used = np.isin(edge_section, list(last.sections))
            weights = np.where(used, weights * bounds.penalty_factor, weights)
            found = self._best_to_targets(s, targets, weights)
            if found is None:
                break
            path = found[1]
            idx = self._edge_index(path) if len(path) > 1 else np.zeros(0, dtype=np.int64)
            last = self._make_route(float(self._edge_w[idx].sum()), path, found[2])
            if last.cost <= bounds.max_stretch * best.cost and all(
                shared_fraction(g, last, r) <= bounds.max_shared for r in accepted
            ):
                accepted.append(last)
        return accepted[1:]

    # ------------------------------------------------------------------ road-route membership
    @property
    def lane_index(self) -> LaneIndex:
        if self._lane_index is None:
            self._lane_index = LaneIndex(self.graph.road_map)
        return self._lane_index

    def on_route(self, route: Route, points: np.ndarray, tolerance_m: float = 0.0) -> np.ndarray:
        """Boolean per point ``(N, 2)``: inside some lane of the route's road-route."""
        return self.lane_index.in_lanes(points, route.road_lanes, tolerance_m)

    def box_on_route(self, route: Route, boxes: np.ndarray, tolerance_m: float = 0.0) -> np.ndarray:
        """Boolean per box ``(N, 5)`` [x, y, length, width, heading]: all four corners on the road-route."""
        from core.geometry import box_corners

        corners = box_corners(np.atleast_2d(boxes))            # (N, 4, 2)
        inside = self.on_route(route, corners.reshape(-1, 2), tolerance_m)
        return np.asarray(inside.reshape(-1, 4).all(axis=1))


def shared_fraction(graph: LaneGraph, a: Route, b: Route) -> float:
    """Fraction of ``a``'s length that lies on road sections ``b`` also passes."""
    if len(a.nodes) < 2 or a.length_m <= 0:
        return 1.0
    seg = np.linalg.norm(np.diff(a.polyline, axis=0), axis=1)
    secs = graph.node_section[a.nodes[:-1]]
    return float(seg[np.isin(secs, list(b.sections))].sum() / max(seg.sum(), 1e-9))
