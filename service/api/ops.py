"""Operations routes, apart from API v1: liveness, readiness and Prometheus metrics."""

from __future__ import annotations

from fastapi import APIRouter
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest
from starlette.responses import Response

from service.api.deps import EngineDep, MaybeEngineDep
from service.api.responses import json_response
from service.api.schemas import Health
from service.metrics import METRICS

health = APIRouter()
metrics = APIRouter()


@health.get("/healthz", response_model=Health)
def healthz() -> Response:
    """Alive: the process answers."""
    return json_response({"status": "ok"})


@health.get("/readyz", response_model=Health, responses={503: {"description": "not ready"}})
def readyz(engine: MaybeEngineDep) -> Response:
    """Ready: every model loaded and warmed up."""
    if engine is None:
        return json_response({"status": "not ready", "detail": "starting"}, 503)
    return json_response({"status": "ready"})


@metrics.get("/metrics", include_in_schema=False)
def prometheus(engine: EngineDep) -> Response:
    METRICS.active_sessions.set(len(engine.sessions))
    return Response(generate_latest(METRICS.registry), media_type=CONTENT_TYPE_LATEST)
