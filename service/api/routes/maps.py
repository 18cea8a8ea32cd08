"""GET /maps, GET /maps/{map_id}: what is served, and one map's lanes as GeoJSON.

GeoJSON coordinates are the map's local right-handed frame in metres (not WGS84 longitude/latitude).
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from fastapi import APIRouter, Query
from fastapi.responses import JSONResponse

from service.api.deps import ReadyState, map_bundle
from service.api.routes.plan import ERRORS

router = APIRouter(tags=["maps"])


def summary(bundle) -> dict:
    m = bundle.road_map
    kinds: dict[str, int] = {}
    for s in m.stop_lines:
        kinds[s.kind] = kinds.get(s.kind, 0) + 1
    return {"map_id": m.map_id, "num_lanes": len(m.lanes), "total_lane_length_m": round(m.total_length_m, 1),
            "extent_m": [round(v, 3) for v in m.extent], "stop_lines": kinds,
            "traffic_light_ids": sorted(m.lights), "num_waypoints": int(bundle.graph.num_nodes),
            "frame": "right-handed map frame, metres, radians"}


def _coords(a: np.ndarray) -> list:
    return np.round(a, 3).tolist()


@router.get("/maps", responses=ERRORS)
def list_maps(state: ReadyState) -> JSONResponse:
    return JSONResponse({"maps": [summary(b) for _, b in sorted(state.maps.items())]})


@router.get("/maps/{map_id}", responses=ERRORS)
def get_map(map_id: str, state: ReadyState,
            geometry: Literal["centerlines", "outlines", "both"] = Query("centerlines")) -> JSONResponse:
    """Summary plus a GeoJSON FeatureCollection: lane centerlines (LineString, in the direction of travel)
    and/or lane outlines (Polygon), and stop lines (Point; ``heading`` of the traffic they control, ``width_m``
    across it)."""
    bundle = map_bundle(state, map_id)
    feats = []
    for lane in bundle.road_map.lanes.values():
        props = {"lane_id": lane.id, "is_intersection": lane.is_intersection,
                 "speed_limit_mps": round(lane.speed_limit_mps, 3), "length_m": round(lane.length_m, 3),
                 "successors": list(lane.successors), "predecessors": list(lane.predecessors)}
        if geometry in ("centerlines", "both"):
            line = {"type": "LineString", "coordinates": _coords(lane.centerline)}
            feats.append({"type": "Feature", "geometry": line, "properties": {**props, "kind": "centerline"}})
        if geometry in ("outlines", "both"):
            ring = np.concatenate([lane.polygon, lane.polygon[:1]])
            feats.append({"type": "Feature", "geometry": {"type": "Polygon", "coordinates": [_coords(ring)]},
                          "properties": {**props, "kind": "outline"}})
    for s in bundle.road_map.stop_lines:
        feats.append({"type": "Feature", "geometry": {"type": "Point", "coordinates": [round(s.x, 3), round(s.y, 3)]},
                      "properties": {"stop_line_id": s.id, "kind": s.kind, "heading": round(s.heading, 4),
                                     "width_m": round(s.width_m, 3), "lane_ids": list(s.lane_ids)}})
    return JSONResponse({**summary(bundle), "geojson": {"type": "FeatureCollection", "features": feats}})
