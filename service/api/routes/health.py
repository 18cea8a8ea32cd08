"""GET /healthz (the process answers) and GET /readyz (maps and model loaded: 200, else 503)."""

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


class Ready(BaseModel):
    status: Literal["ready"]
    maps: list[str]
    model: ModelId = Field(description="the default model")
    models: list[str] = Field(description="every served model's name (GET /models)")


@router.get("/healthz", response_model=Alive)
def healthz() -> dict:
    return {"status": "alive"}


@router.get("/readyz", response_model=Ready, responses=NOT_READY)
def readyz(state: State) -> JSONResponse:
    if not state.ready:
        return error_response(503, "not_ready", f"not ready: {state.status}")
    rt = state.runtime
    return JSONResponse({"status": "ready", "maps": sorted(state.maps),
                         "model": {"name": rt.name, "version": rt.version, "sha256": rt.sha256},
                         "models": state.models.names if state.models is not None else []})
