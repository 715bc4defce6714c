"""Operations routes, apart from API v1: liveness, readiness and Prometheus metrics."""

from __future__ import annotations

from fastapi import APIRouter, Request
from prometheus_client import CONTENT_TYPE_LATEST
from starlette.responses import Response

from service.api.deps import EngineDep, MaybeEngineDep
from service.api.responses import json_response
from service.api.schemas import Health
from service.core.errors import SessionStoreUnavailable
from service.metrics import METRICS

health = APIRouter()
metrics = APIRouter()


@health.get("/healthz", response_model=Health)
def healthz() -> Response:
    """Alive: the process answers."""
    return json_response({"status": "ok"})


@health.get("/readyz", response_model=Health, responses={503: {"description": "not ready"}})
async def readyz(engine: MaybeEngineDep, request: Request) -> Response:
    """Ready: every model loaded and warmed up. With the session store unreachable the service stays in
    rotation (stateless predictions and streams still work) and says why: status "degraded". While a
    SIGTERM drains (MGCN_DRAIN_S), 503 "draining": requests are still served, but a balancer should stop
    sending them."""
    if engine is None:
        return json_response({"status": "not ready", "detail": "starting"}, 503)
    if request.app.state.draining:
        return json_response({"status": "not ready", "detail": "draining: shutting down"}, 503)
    problem = await engine.sessions.problem()
    return json_response({"status": "degraded", "detail": problem} if problem else {"status": "ready"})


@metrics.get("/metrics", include_in_schema=False)
async def prometheus(engine: EngineDep) -> Response:
    try:
        METRICS.active_sessions.set(await engine.sessions.count())
    except SessionStoreUnavailable:  # the gauge keeps its last value; the store's state shows in /readyz
        pass
    return Response(METRICS.exposition(), media_type=CONTENT_TYPE_LATEST)
