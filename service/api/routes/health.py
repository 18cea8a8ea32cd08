"""GET /healthz (the process answers) and GET /readyz (maps and model loaded: 200, else 503).

Both are ``async`` handlers: they run on the event loop, never in the thread pool the plans wait and run
in, so they answer at once under any load. /readyz means *loaded*; it stays 200 when every admitted place
is taken (a probe failing under a burst would take every replica out of its load balancer at the same
moment); overload is answered per request (503 + Retry-After) and reported here in ``load``."""

from __future__ import annotations

from typing import Literal

from fastapi import APIRouter
from fastapi.responses import JSONResponse
from pydantic import BaseModel, Field

from service.api.deps import State
from service.api.errors import error_response
from service.api.responses import NOT_READY

router = APIRouter(tags=["health"])


class Alive(BaseModel):
    status: Literal["alive"]


class ModelId(BaseModel):
    name: str
    version: str
    sha256: str


class Load(BaseModel):
    admitted: int = Field(description="POST /plan requests admitted now (computing + waiting)")
    computing: int = Field(description="of them, computing now")
    max_admitted: int = Field(description="PLANNER_MAX_ADMITTED_PLANS: one more is answered 503 + Retry-After")
    max_concurrent: int = Field(description="PLANNER_MAX_CONCURRENT_PLANS: plans computed at once")


class Ready(BaseModel):
    status: Literal["ready"]
    maps: list[str]
    model: ModelId = Field(description="the default model")
    models: list[str] = Field(description="every served model's name (GET /models)")
    load: Load = Field(description="the admitted plans now (service.admission)")


@router.get("/healthz", response_model=Alive)
async def healthz() -> dict:
    return {"status": "alive"}


@router.get("/readyz", response_model=Ready, responses=NOT_READY)
async def readyz(state: State) -> JSONResponse:
    if not state.ready:
        return error_response(503, "not_ready", f"not ready: {state.status}")
    rt = state.runtime
    return JSONResponse({"status": "ready", "maps": sorted(state.maps),
                         "model": {"name": rt.name, "version": rt.version, "sha256": rt.sha256},
                         "models": state.models.names if state.models is not None else [],
                         "load": state.admission.load()})
