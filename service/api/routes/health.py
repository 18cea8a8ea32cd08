"""GET /healthz (the process answers) and GET /readyz (maps and model loaded: 200, else 503)."""

from __future__ import annotations

from fastapi import APIRouter
from fastapi.responses import JSONResponse

from service.api.deps import State
from service.api.errors import error_response

router = APIRouter(tags=["health"])


@router.get("/healthz")
def healthz() -> dict:
    return {"status": "alive"}


@router.get("/readyz")
def readyz(state: State) -> JSONResponse:
    if not state.ready:
        return error_response(503, "not_ready", f"not ready: {state.status}")
    rt = state.runtime
    return JSONResponse({"status": "ready", "maps": sorted(state.maps),
                         "model": {"name": rt.name, "version": rt.version, "sha256": rt.sha256}})
