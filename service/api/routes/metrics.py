"""GET /metrics: Prometheus text exposition of the app's registry."""

from __future__ import annotations

from fastapi import APIRouter
from fastapi.responses import Response
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest

from service.api.deps import State
from service.api.responses import AUTH

router = APIRouter(tags=["health"])


@router.get("/metrics", response_class=Response, responses={**AUTH, 200: {
    "description": "Prometheus text exposition format",
    "content": {"text/plain": {"schema": {"type": "string"}}}}})
async def metrics(state: State) -> Response:      # on the event loop: scraped under any load
    return Response(generate_latest(state.metrics.registry), media_type=CONTENT_TYPE_LATEST)
