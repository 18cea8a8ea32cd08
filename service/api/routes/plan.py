"""POST /plan: route, sample the policy in closed loop, verify, rank, fall back."""

from __future__ import annotations

from fastapi import APIRouter, Request
from fastapi.responses import JSONResponse

from service.api.deps import ReadyState, map_bundle, served_model
from service.api.responses import PLAN
from service.api.schemas import PlanRequest, PlanResponse
from service.planning.pipeline import plan

router = APIRouter(tags=["planning"])

@router.post("/plan", response_model=PlanResponse, responses=PLAN)
def plan_endpoint(req: PlanRequest, state: ReadyState, request: Request) -> JSONResponse:
    """Plan for the AV: candidates (best first), their checks, the selected plan. Coordinates: the map's
    right-handed frame, metres, radians; states 1/15 s apart. ``options.model`` picks the model (GET /models);
    the answer's ``model.id`` names the one that planned. Back-pressure (``service.admission``): 503
    ``overloaded`` + ``Retry-After`` beyond ``PLANNER_MAX_ADMITTED_PLANS``; 504 ``deadline_exceeded`` when
    ``options.deadline_ms`` passes first."""
    bundle = map_bundle(state, req.map_id)
    model_id, runtime = served_model(state, req.options.model)
    admission = state.admission
    # admitted by service.admission.AdmissionMiddleware (its time: the deadline's origin)
    admitted_s = getattr(request.state, "admitted_s", None) or admission.clock()
    with admission.compute_slot(admitted_s, req.options.deadline_ms):
        body = plan(req, bundle, runtime, rollout=None if state.batcher is None else state.batcher.rollout)
    body["model"] = {"id": model_id, **body["model"]}
    state.metrics.observe_plan(body)
    request.state.access = {"model": model_id, "model_version": body["model"]["version"],
                            "fallback": body["fallback"], "num_valid": body["num_valid"],
                            "num_samples": body["num_samples"]}
    return JSONResponse(body)      # already plain JSON types; skips re-validating ~15k numbers
