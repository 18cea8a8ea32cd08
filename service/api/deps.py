"""Dependencies of the route handlers: the app's state, readiness, the per-map bundle, the model."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Annotated, Any

from fastapi import Depends, Request

from service.api.errors import ServiceNotReady, UnknownMapHTTP, UnknownModelHTTP
from service.core.config import Settings
from service.core.metrics import Metrics
from service.core.models import ServedModels
from service.planning.pipeline import MapBundle


@dataclass
class AppState:
    """What the lifespan loads once; ``ready`` flips when every map and the model are in."""

    settings: Settings
    metrics: Metrics
    runtime: Any = None                                 # the default model's (models.runtimes[models.default])
    models: ServedModels | None = None
    map_ids: tuple[str, ...] = ()                       # what the lifespan decided to serve
    maps: dict[str, MapBundle] = field(default_factory=dict)
    ready: bool = False
    status: str = "starting"
    admission: Any = None                               # service.admission.Admission (the compute slots too)
    batcher: Any = None                                 # service.batching.Batcher (PLANNER_BATCHING) or None


def get_state(request: Request) -> AppState:
    return request.app.state.planner


def ready_state(request: Request) -> AppState:
    state: AppState = request.app.state.planner
    if not state.ready:
        raise ServiceNotReady(f"not ready: {state.status}")
    return state


def map_bundle(state: AppState, map_id: str) -> MapBundle:
    bundle = state.maps.get(map_id)
    if bundle is None:
        served = ", ".join(sorted(state.maps)) or "none"
        raise UnknownMapHTTP(f"unknown map {map_id!r}; this service serves: {served}")
    return bundle


def served_model(state: AppState, name: str | None) -> tuple[str, Any]:
    """(name, runtime) of the model ``name`` asks for (None: the default); 404 listing the served ones."""
    assert state.models is not None
    found = state.models.get(name)
    if found is None:
        raise UnknownModelHTTP(name or "", state.models.names, state.models.default)
    return found


State = Annotated[AppState, Depends(get_state)]
ReadyState = Annotated[AppState, Depends(ready_state)]
