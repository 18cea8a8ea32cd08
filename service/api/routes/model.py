"""GET /model: the served model's manifest (name, version, sha256, I/O spec, limits, evaluation)."""

from __future__ import annotations

from fastapi import APIRouter
from fastapi.responses import JSONResponse

from service.api.deps import ReadyState
from service.api.responses import READ

router = APIRouter(tags=["model"])


@router.get("/model", responses=READ)
def get_model(state: ReadyState) -> JSONResponse:
    return JSONResponse(state.runtime.manifest)
