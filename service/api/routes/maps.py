"""GET /maps, GET /maps/{map_id}: what is served, and one map's lanes as GeoJSON.

GeoJSON coordinates are the map's local right-handed frame in metres (not WGS84 longitude/latitude).
``GET /maps`` links each listed ``map_id`` to ``GET /maps/{map_id}`` (an OpenAPI link), so clients and
stateful fuzzers can walk from the list to a map.
"""

from __future__ import annotations

import json
from typing import Annotated, Any, Literal

import numpy as np
from fastapi import APIRouter, Path, Query
from fastapi.responses import JSONResponse, Response
from pydantic import BaseModel, Field

from service.api.deps import ReadyState, map_bundle
from service.api.responses import READ
from service.api.schemas import ErrorResponse, MapId

router = APIRouter(tags=["maps"])


class MapSummary(BaseModel):
    map_id: str
    num_lanes: int
    total_lane_length_m: float
    extent_m: list[float] = Field(description="[x_min, y_min, x_max, y_max], m")
    stop_lines: dict[str, int] = Field(description="stop lines per kind")
    traffic_light_ids: list[int]
    num_waypoints: int
    frame: str


class MapList(BaseModel):
    maps: list[MapSummary]


class MapDetail(MapSummary):
    geojson: dict[str, Any] = Field(description="a GeoJSON FeatureCollection in the map frame (metres)")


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


MAP_LINK = {"GetMap": {"operationId": "get_map", "parameters": {"map_id": "$response.body#/maps/0/map_id"},
                       "description": "the first listed map (any listed map_id works)"}}


@router.get("/maps", operation_id="list_maps", response_model=MapList,
            responses={**READ, 200: {"description": "the maps served", "links": MAP_LINK}})
def list_maps(state: ReadyState) -> JSONResponse:
    return JSONResponse({"maps": [summary(b) for _, b in sorted(state.maps.items())]})


@router.get("/maps/{map_id}", operation_id="get_map", response_model=MapDetail,
            responses={**READ, 404: {"model": ErrorResponse, "description": "unknown map"},
                       422: {"model": ErrorResponse, "description": "invalid map_id or geometry"}})
def get_map(state: ReadyState, map_id: Annotated[MapId, Path(description="a map_id listed by GET /maps")],
            geometry: Literal["centerlines", "outlines", "both"] = Query("centerlines")) -> Response:
    """Summary plus a GeoJSON FeatureCollection: lane centerlines (LineString, in the direction of travel)
    and/or lane outlines (Polygon), and stop lines (Point; ``heading`` of the traffic they control, ``width_m``
    across it)."""
    bundle = map_bundle(state, map_id)
    # the map never changes while served: build each answer once (~1 MB of JSON for a town)
    cache = bundle.__dict__.setdefault("_geojson_cache", {})
    if geometry not in cache:
        cache[geometry] = json.dumps(_detail(bundle, geometry), separators=(",", ":")).encode()
    return Response(cache[geometry], media_type="application/json")


def _detail(bundle, geometry: str) -> dict:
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
    return {**summary(bundle), "geojson": {"type": "FeatureCollection", "features": feats}}
