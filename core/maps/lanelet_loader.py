"""Load a CARLA town (Lanelet2 .osm + stop lines + light controllers) into a RoadMap.

Facts about these files (checked in tests/test_maps_real.py):
* ``left_handed_coordinates``: we flip y and headings to get a right-handed frame.
* Each lanelet's explicit centerline runs in the true traffic direction, its bounds the other way, so
  Lanelet2's own routing graph is reversed. We orient everything by the centerline and build the topology
  ourselves (``core.maps.topology``).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from core.errors import MapLoadError
from core.geometry import dedupe_polyline, project_to_polyline
from core.maps.topology import assign_stop_lines, link_lanes
from core.maps.types import Lane, LightPhase, RoadMap, StopLine, TrafficLightController

DEFAULT_SPEED_LIMIT_MPS = 50 / 3.6  # the files carry no speed limits; CARLA's urban default is 50 km/h
_STOP_KIND = {"traffic_light": "traffic_light", "stop_sign": "stop_sign", "yield_sign": "yield_sign"}


def load_lanelet2_osm(path: Path, flip_y: bool = True) -> list[dict]:
    """Read lanelets from an .osm file: raw geometry dicts in our frame (y flipped when ``flip_y``)."""
    import lanelet2
    from lanelet2.projection import UtmProjector

    # The lat/lon fields hold local coordinates; a UTM projector at (0, 0) turns them back into metres.
    projector = UtmProjector(lanelet2.io.Origin(0.0, 0.0))
    try:
        lmap = lanelet2.io.load(str(path), projector)
    except Exception as e:  # lanelet2 raises its own C++ exception types
        raise MapLoadError(f"Lanelet2 could not load {path}: {e}") from e
    sign = -1.0 if flip_y else 1.0
    raw = []
    for ll in lmap.laneletLayer:
        def pts(ls, sign=sign):
            return np.array([(p.x, sign * p.y) for p in ls], dtype=np.float64)

        speed = ll.attributes["speed_limit"] if "speed_limit" in ll.attributes else None
        raw.append(
            {
                "id": int(ll.id),
                "centerline": pts(ll.centerline),
                "bound_a": pts(ll.leftBound),
                "bound_b": pts(ll.rightBound),
                "is_intersection": ll.attributes["is_intersection"] == "yes"
                if "is_intersection" in ll.attributes
                else False,
                "speed_limit_mps": float(speed) / 3.6 if speed else DEFAULT_SPEED_LIMIT_MPS,
            }
        )
    return raw


def _orient_bounds(center: np.ndarray, a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Order both bounds along the centerline and tell left from right by the sign of their offset."""
    def along(bound: np.ndarray) -> np.ndarray:
        nearer_start = np.linalg.norm(bound[0] - center[0]) <= np.linalg.norm(bound[-1] - center[0])
        return bound if nearer_start else bound[::-1]

    a, b = along(a), along(b)
    _, da = project_to_polyline(a[len(a) // 2][None], center)
    return (a, b) if da[0] > 0 else (b, a)


def lane_from_raw(r: dict) -> Lane:
    center = dedupe_polyline(r["centerline"])
    left, right = _orient_bounds(center, dedupe_polyline(r["bound_a"]), dedupe_polyline(r["bound_b"]))
    return Lane(
        id=r["id"],
        centerline=center,
        left_bound=left,
        right_bound=right,
        is_intersection=bool(r["is_intersection"]),
        speed_limit_mps=float(r["speed_limit_mps"]),
    )


def load_carla_town(town_dir: Path) -> RoadMap:
    """Load ``town_dir/{metadata.json, <name>.osm, <name>_stoplines.json,
    <name>_traffic_light_controller.json}``."""
    try:
        meta = json.loads((town_dir / "metadata.json").read_text())
    except (OSError, ValueError) as e:
        raise MapLoadError(f"cannot read {town_dir / 'metadata.json'}: {e}") from e
    flip = bool(meta.get("left_handed_coordinates", False))
    sign = -1.0 if flip else 1.0
    lanes = link_lanes([lane_from_raw(r) for r in load_lanelet2_osm(town_dir / meta["lanelet_path"], flip)])

    stop_lines = []
    for s in _read_json(town_dir / meta["stoplines_path"]) if meta.get("stoplines_path") else []:
        stop_lines.append(
            StopLine(
                id=int(s["actor_id"]),
                kind=_STOP_KIND.get(s["agent_type"], s["agent_type"]),
                x=float(s["x"]),
                y=sign * float(s["y"]),
                heading=sign * float(s["orientation"]),
                length_m=float(s["length"]),
                width_m=float(s["width"]),
            )
        )
    controllers = []
    for group in _read_json(town_dir / meta["traffic_light_controller_path"]) if meta.get(
        "traffic_light_controller_path"
    ) else []:
        # Phases chain by next_state; start from state 0 and follow the chain once round.
        by_state = {int(p["state"]): p for p in group}
        order, cur = [], min(by_state)
        while cur not in order:
            order.append(cur)
            cur = int(by_state[cur]["next_state"])
        controllers.append(
            TrafficLightController(
                phases=tuple(
                    LightPhase(
                        duration_s=float(by_state[i]["duration"]),
                        states={int(k): str(v) for k, v in by_state[i]["actor_states"].items()},
                    )
                    for i in order
                )
            )
        )
    road_map = RoadMap(
        map_id=meta["name"],
        lanes=lanes,
        stop_lines=assign_stop_lines(stop_lines, lanes),
        light_controllers=tuple(controllers),
        source=str(town_dir),
        meta=meta,
    )
    road_map.validate()
    return road_map


def _read_json(path: Path):
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise MapLoadError(f"cannot read {path}: {e}") from e


# --------------------------------------------------------------------------- Lanelet2 as a reference router
# Tests and benchmarks compare our router with Lanelet2's own. These helpers keep the two facts that make
# that comparison honest in one place: Lanelet2's topology is reversed on these files, and its distance
# cost is not the centerline length.


def lanelet2_routing_graph(town_dir: Path):
    """Load ``town_dir``'s .osm with Lanelet2 and build its ``RoutingGraph`` (German vehicle rules).

    Returns ``(lanelet_map, routing_graph)``. Coordinates stay in the file's (left-handed) frame: only
    lengths and topology are meant to be read from these objects, and both are unchanged by our y flip.

    On the CARLA files the lanelet bounds run against traffic, so this graph is **reversed**:
    ``graph.following(l)`` returns the lanelets that really precede ``l``. Route with
    ``lanelet2_route_lane_ids`` / ``lanelet2_route_length_m``, which undo the reversal.
    """
    import lanelet2
    from lanelet2.projection import UtmProjector

    try:
        meta = json.loads((town_dir / "metadata.json").read_text())
        osm = town_dir / meta["lanelet_path"]
    except (OSError, ValueError, KeyError):
        osm = town_dir / f"{town_dir.name}.osm"
    try:
        lmap = lanelet2.io.load(str(osm), UtmProjector(lanelet2.io.Origin(0.0, 0.0)))
    except Exception as e:  # lanelet2 raises its own C++ exception types
        raise MapLoadError(f"Lanelet2 could not load {osm}: {e}") from e
    rules = lanelet2.traffic_rules.create(
        lanelet2.traffic_rules.Locations.Germany, lanelet2.traffic_rules.Participants.Vehicle
    )
    return lmap, lanelet2.routing.RoutingGraph(lmap, rules)


def lanelet2_route_lane_ids(lmap, graph, from_lane_id: int, to_lane_id: int,
                            routing_cost_id: int = 0) -> list[int] | None:
    """Lanelet2's shortest lane sequence from lane ``from`` to lane ``to`` in the TRUE traffic direction
    (``from`` first), or None when Lanelet2 finds no path. No lane changes (Lanelet2 finds no neighbours
    on these files anyway).

    Because the graph is reversed (see ``lanelet2_routing_graph``), this asks Lanelet2 for
    ``shortestPath(to, from)`` and reverses the answer.

    What Lanelet2 minimises (checked on the CARLA files, not just read): with ``routing_cost_id=0``
    (``RoutingCostDistance``) an edge ``u -> v`` costs ``(a(u) + a(v)) / 2`` where ``a`` is
    ``lanelet2.geometry.approximatedLength2d``: the length of the lanelet's *left bound* sampled at about
    every tenth vertex, not the centerline length (on a curve the two differ by metres: Town03 lanelet
    47874 has a = 16.69 m, centerline 14.96 m). With the two end lanelets fixed this ranks paths by the
    summed bound lengths of the lanelets in between, so where two lane sequences are nearly equally long
    Lanelet2 may pick one whose centerline is not the shortest. ``routing_cost_id=1`` is travel time.
    """
    layer = lmap.laneletLayer
    path = graph.shortestPath(layer[int(to_lane_id)], layer[int(from_lane_id)], routing_cost_id, False)
    if path is None or len(path) == 0:
        return None
    return [int(ll.id) for ll in path][::-1]


def lanelet2_route_length_m(lmap, graph, from_lane_id: int, to_lane_id: int) -> float | None:
    """Length (m) of Lanelet2's shortest lane sequence from the START of lane ``from`` to the END of
    lane ``to`` in the true traffic direction; None when Lanelet2 finds no path.

    The length is the sum of the 2D *centerline* lengths (``lanelet2.geometry.length2d``, the explicit
    centerline, which runs in the traffic direction and is what our ``Lane.length_m`` measures) of every
    lanelet on the path, both end lanelets included in full. Note that the path itself is chosen by
    Lanelet2's distance cost, which sums sampled left-bound lengths (see ``lanelet2_route_lane_ids``), so
    this is the centerline length of Lanelet2's choice, not necessarily the shortest centerline route.
    The reversal (Lanelet2 is asked for ``shortestPath(to, from)``) is undone inside.
    """
    import lanelet2

    lane_ids = lanelet2_route_lane_ids(lmap, graph, from_lane_id, to_lane_id)
    if lane_ids is None:
        return None
    layer = lmap.laneletLayer
    return float(sum(lanelet2.geometry.length2d(layer[i]) for i in lane_ids))
