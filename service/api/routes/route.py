"""POST /route: the router alone (best route and alternatives)."""

from __future__ import annotations

from fastapi import APIRouter
from fastapi.responses import JSONResponse
from pydantic import BaseModel

from service.api.deps import ReadyState, map_bundle
from service.api.responses import BODY
from service.api.schemas import RouteOut, RouteRequest
from service.planning.pipeline import Timer, route_dict, routes_for

router = APIRouter(tags=["planning"])


class RouteResponse(BaseModel):
    map_id: str
    routes: list[RouteOut]
    timing_ms: dict[str, float]


@router.post("/route", response_model=RouteResponse, responses=BODY)
def route_endpoint(req: RouteRequest, state: ReadyState) -> JSONResponse:
    """Lowest-ETA route from a pose to a goal point or lane, then up to ``alternatives - 1`` others."""
    bundle = map_bundle(state, req.map_id)
    timer = Timer()
    with timer.stage("route"):
        routes = routes_for(bundle.router, (req.start.x, req.start.y, req.start.heading), req.goal, req.alternatives)
    return JSONResponse({"map_id": req.map_id, "routes": [route_dict(r) for r in routes],
                         "timing_ms": {k: round(v, 3) for k, v in timer.ms.items()}})
