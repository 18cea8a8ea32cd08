"""The planning service: ``uvicorn service.main:app`` (settings from ``PLANNER_*`` environment variables).

Start-up (``lifespan``), never at import:
1. in the foreground, before the server accepts connections: the models (``service.core.models``: one,
   ``PLANNER_MODEL_DIR``, or every model directory of ``PLANNER_MODELS``; ``export.runtime.PolicyRuntime``
   checks each ONNX file's sha256 and I/O spec against its manifest), the settings' limits against each
   model's, and that every map to serve is in the cache. Any failure refuses to start: one clear
   ``refusing to start: ...`` line on stderr and exit code 3 (``EXIT_REFUSED``);
2. in a background thread: per map the lane graph, the router's landmarks, the lane index and the
   feature packer's roadgraph samples, then one warm-up plan per model through the whole pipeline. Meanwhile
   ``/healthz`` answers 200 and ``/readyz`` 503 with the progress; when every map is in, ``/readyz``
   turns 200. A failure here also stops the process
   with exit code 3 (a half-loaded service must not look healthy).

Nothing under ``service/`` imports torch.
"""

from __future__ import annotations

import asyncio
import logging
import os
import sys
import threading
import time
from contextlib import asynccontextmanager
from pathlib import Path

from fastapi import FastAPI
from fastapi.middleware.cors import CORSMiddleware
from fastapi.routing import APIRoute

from core.errors import MapLoadError, PlannerError
from service.admission import Admission, AdmissionMiddleware
from service.api import errors
from service.api.access import OPEN_PATHS, AccessControlMiddleware
from service.api.deps import AppState
from service.api.middleware import BodyLimitMiddleware, MetricsMiddleware, RequestContextMiddleware
from service.api.routes import health, maps, metrics, model, plan, route, viewer
from service.core.config import Settings, get_settings
from service.core.logging import configure_logging
from service.core.metrics import Metrics
from service.core.models import load_models

log = logging.getLogger("service")
EXIT_REFUSED = 3


def maps_to_serve(settings: Settings) -> tuple[str, ...]:
    """PLANNER_MAPS, each checked to be in the cache; unset: every town the cache holds (at least one)."""
    from core.maps.fetch import TOWNS, default_cache_dir

    cache = Path(settings.map_cache or default_cache_dir())
    fetched = tuple(t for t in TOWNS if (cache / t / "metadata.json").exists())
    if settings.maps is None:
        if not fetched:
            raise MapLoadError(f"no map is in the cache {cache}; run `planner maps fetch` first "
                               f"(or set PLANNER_MAP_CACHE)")
        return fetched
    for map_id in settings.maps:
        if map_id in TOWNS and map_id not in fetched:
            raise MapLoadError(f"map {map_id} is not in the cache {cache}; run `planner maps fetch` first "
                               f"(or set PLANNER_MAP_CACHE / PLANNER_MAPS)")
    return settings.maps


def warm_up_plan(bundle, runtime, batched: bool = False) -> None:
    """One small plan on a long lane of the map: compiles and caches everything the first request needs,
    and proves the pipeline runs end to end before /readyz says so. ``batched``: its rollout runs twice in
    one call of the batched graph (``PLANNER_BATCHING``: that session's first run is slow too)."""
    import numpy as np

    from service.api.schemas import Ego, GoalPoint, History, PlanOptions, PlanRequest
    from service.planning.pipeline import plan as run_plan

    lane = max((l for l in bundle.road_map.lanes.values() if not l.is_intersection), key=lambda l: l.length_m)
    from core.geometry import interpolate_polyline

    xy, h = interpolate_polyline(lane.centerline, np.array([2.0, lane.length_m - 2.0]))
    req = PlanRequest(map_id=bundle.road_map.map_id,
                      ego=Ego(history=History(x=[float(xy[0, 0])], y=[float(xy[0, 1])], heading=[float(h[0])],
                                              speed_mps=[5.0])),
                      goal=GoalPoint(x=float(xy[1, 0]), y=float(xy[1, 1])),
                      options=PlanOptions(num_samples=min(4, runtime.max_samples), horizon_s=1.0, alternatives=1,
                                          planner="hybrid"))       # both paths: the policy and the rule planner
    def twice(rt, request):
        return rt.rollout_batch([request, request])[0]

    try:
        run_plan(req, bundle, runtime, rollout=twice if batched else None)
    except PlannerError as exc:      # a map where the chosen lane cannot be planned on: not fatal
        log.warning("warm-up plan on %s skipped: %s", bundle.road_map.map_id, exc)


def load_maps(state: AppState) -> None:
    """Background start-up: maps, lane graphs, routers, lane indices, warm-up; then ready."""
    from core.features import static_context
    from core.maps import load_map
    from service.planning.pipeline import MapBundle

    settings = state.settings
    models = state.models
    assert models is not None                           # the lifespan loaded them before starting this thread
    try:
        for i, map_id in enumerate(state.map_ids):
            state.status = f"loading map {i + 1}/{len(state.map_ids)} ({map_id})"
            t0 = time.perf_counter()
            road_map = load_map(map_id, Path(settings.map_cache) if settings.map_cache else None)
            road_map.validate()
            bundle = MapBundle.build(road_map)
            for step_m in sorted({rt.feature_config.roadgraph_step_m for rt in models.runtimes.values()}):
                static_context(road_map, step_m)                                   # pack()'s per-map cache
            for name, rt in models.runtimes.items():
                state.status = f"warming up model {name} on {map_id}"
                warm_up_plan(bundle, rt, batched=state.batcher is not None)
            state.maps[map_id] = bundle
            log.info("loaded %s in %.1f s", map_id, time.perf_counter() - t0)
        state.ready = True
        state.status = "ready"
        log.info("ready: %d map(s), %d model(s): %s (default %s)", len(state.maps), len(models.names),
                 ", ".join(models.names), models.default)
    except Exception as exc:   # whatever it is, the service must not run half-loaded
        refuse(f"{type(exc).__name__}: {exc}")


def refuse(message: str) -> None:
    """One clear line, then exit non-zero at once (no traceback: it is the environment, not a bug)."""
    log.error("refusing to start: %s", message)
    for h in log.handlers:
        h.flush()
    sys.stderr.flush()
    os._exit(EXIT_REFUSED)


@asynccontextmanager
async def lifespan(app: FastAPI):
    state: AppState = app.state.planner
    try:
        state.status = "loading models"
        state.models = load_models(state.settings)
        state.runtime = state.models.runtimes[state.models.default]
        if state.settings.models is not None and "model_dir" in state.settings.model_fields_set:
            log.warning("PLANNER_MODEL_DIR=%s is not read: PLANNER_MODELS=%s is set", state.settings.model_dir,
                        state.settings.models)
        for name, rt in state.models.runtimes.items():
            log.info("model %s: %s %s (%s)%s", name, rt.name, rt.version, rt.model_dir,
                     " [default]" if name == state.models.default else "")
        state.map_ids = maps_to_serve(state.settings)
    except (PlannerError, OSError) as exc:
        refuse(str(exc))
    settings = state.settings
    if settings.batching:
        from service.batching import Batcher

        if settings.max_concurrent_plans < 2:
            log.warning("PLANNER_BATCHING is on but PLANNER_MAX_CONCURRENT_PLANS=1: one plan computes at a time, "
                        "so no two rollouts ever meet in a batch")
        state.batcher = Batcher(settings.batch_window_ms / 1e3, settings.max_batch, state.metrics)
        await state.batcher.start()
        log.info("rollout batching on: window %.1f ms, at most %d per batch (and %d plans computing)",
                 settings.batch_window_ms, settings.max_batch, settings.max_concurrent_plans)
    if getattr(app.state, "foreground_load", False):      # Ray Serve replicas: started = loaded
        await asyncio.to_thread(load_maps, state)
    else:
        thread = threading.Thread(target=load_maps, args=(state,), name="planner-load", daemon=True)
        thread.start()
    try:
        yield
    finally:
        if state.batcher is not None:        # after uvicorn has answered the requests in flight
            await state.batcher.stop()


def create_app(settings: Settings | None = None, foreground_load: bool = False) -> FastAPI:
    """The ASGI app (cheap: nothing is loaded until the lifespan runs). ``foreground_load``: the lifespan
    loads the maps and warms up before it lets the server start (``service.ray_serve``'s replicas), instead
    of in the background behind a 503 ``/readyz``."""
    settings = settings or get_settings()
    configure_logging(settings.log_format)
    app = FastAPI(title="MGAIL planning service", version="0.1.0", lifespan=lifespan,
                  description="Route -> sample the MGAIL policy in closed loop -> verify -> rank. Coordinates: "
                              "the map's right-handed frame (metres, radians); states 1/15 s apart.")
    metrics_ = Metrics()
    admission = Admission(settings.max_admitted_plans, settings.max_concurrent_plans, metrics_)
    state = AppState(settings=settings, metrics=metrics_, admission=admission)
    app.state.planner = state
    app.state.foreground_load = foreground_load
    errors.install(app)
    routers = (plan.router, route.router, maps.router, model.router, health.router, metrics.router, viewer.router)
    for r in routers:
        app.include_router(r)
    known_paths = frozenset(getattr(x, "path", "") for r in routers for x in r.routes)
    json_routes = frozenset((m, x.path) for r in routers for x in r.routes
                            if isinstance(x, APIRoute) and x.body_field is not None for m in (x.methods or ()))
    # add_middleware wraps: the last added runs first. Outermost: the request id and access log, then
    # metrics (they see every request, 401/413/415/429/503 included), CORS (so error answers carry its headers
    # too), access control, admission (service.admission: a refused or unauthenticated request never takes a
    # place), the body limit.
    app.add_middleware(BodyLimitMiddleware, max_body_bytes=settings.max_body_bytes, json_routes=json_routes)
    app.add_middleware(AdmissionMiddleware, admission=admission)
    app.add_middleware(AccessControlMiddleware, keys=settings.api_keys, quota_rps=settings.quota_rps,
                       quota_burst=settings.quota_burst)
    if settings.cors_origins:
        app.add_middleware(CORSMiddleware, allow_origins=list(settings.cors_origins), allow_methods=["GET", "POST"],
                           allow_headers=["Content-Type", "Authorization", "X-API-Key", "X-Request-ID"],
                           expose_headers=["X-Request-ID", "Retry-After"], max_age=600)
    app.add_middleware(MetricsMiddleware, metrics=state.metrics, known_paths=known_paths)
    app.add_middleware(RequestContextMiddleware, enabled=settings.access_log)
    if settings.api_keys:
        _document_keys(app)
    return app


def _document_keys(app: FastAPI) -> None:
    """With keys on, the OpenAPI document says so: two ways to send one, required except on open paths."""
    build = app.openapi

    def openapi() -> dict:
        if app.openapi_schema is None:
            schema = build()
            schema.setdefault("components", {})["securitySchemes"] = {
                "ApiKey": {"type": "apiKey", "in": "header", "name": "X-API-Key"},
                "Bearer": {"type": "http", "scheme": "bearer"}}
            for path, ops in schema["paths"].items():
                for op in ops.values():
                    op["security"] = [] if path in OPEN_PATHS else [{"ApiKey": []}, {"Bearer": []}]
            app.openapi_schema = schema
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]


app = create_app()
