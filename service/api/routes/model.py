"""GET /model: the default model's manifest (name, version, sha256, I/O spec, limits, evaluation);
GET /models: every served model (``PLANNER_MODELS``) with its manifest."""

from __future__ import annotations

from fastapi import APIRouter
from fastapi.responses import JSONResponse

from service.api.deps import ReadyState
from service.api.responses import READ
from service.api.schemas import ModelsOut

router = APIRouter(tags=["model"])


@router.get("/model", responses=READ)
def get_model(state: ReadyState) -> JSONResponse:
    """The default model's manifest (the model a /plan without ``options.model`` gets)."""
    return JSONResponse(state.runtime.manifest)


@router.get("/models", response_model=ModelsOut, responses=READ)
def list_models(state: ReadyState) -> JSONResponse:
    """Every served model, in serving order: the name ``options.model`` takes, its manifest, the default."""
    assert state.models is not None
    default = state.models.default
    return JSONResponse({"default": default, "models": [
        {"id": name, "name": rt.name, "version": rt.version, "sha256": rt.sha256, "default": name == default,
         "manifest": rt.manifest} for name, rt in state.models.runtimes.items()]})
