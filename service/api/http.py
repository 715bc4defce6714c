"""HTTP routes of API v1: health, models, one-shot predictions and sessions."""

from __future__ import annotations

import time
from typing import Annotated

import numpy as np
import orjson
from fastapi import APIRouter, Depends, Request
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest
from starlette.responses import Response

from service import logs
from service.api.errors import ErrorCode, ServiceError
from service.api.schemas import (
    ErrorBody, Health, ModelList, Prediction, PredictionBatch, PredictBatchRequest, PredictRequest, SessionAppended,
    SessionCreate, SessionCreated, SessionInfo, SessionPoses,
)
from service.api.security import require_api_key
from service.engine import Engine
from service.frames import PoseFormat
from service.metrics import METRICS
from service.sessions import Session, SessionLimitReached


def get_engine(request: Request) -> Engine:
    engine = getattr(request.app.state, "engine", None)
    if engine is None:
        raise ServiceError(ErrorCode.not_ready, "models are not loaded yet")
    return engine


EngineDep = Annotated[Engine, Depends(get_engine)]


def json_response(body: dict, status_code: int = 200) -> Response:
    return Response(orjson.dumps(body, option=orjson.OPT_SERIALIZE_NUMPY), status_code=status_code,
                    media_type="application/json")


def _format(body) -> PoseFormat:
    return PoseFormat(units=body.units, layout=body.layout, frame=body.frame)


health = APIRouter()
_ERRORS = {status: {"model": ErrorBody, "description": text} for status, text in (
    (401, "API key missing or wrong"), (404, "unknown model or session"), (413, "body too large"),
    (422, "invalid request or poses"), (429, "overloaded or a limit reached; see Retry-After"),
    (500, "inference failed"), (503, "not ready"))}
api = APIRouter(prefix="/v1", dependencies=[Depends(require_api_key)], responses=_ERRORS)
metrics = APIRouter(dependencies=[Depends(require_api_key)])


@health.get("/healthz", response_model=Health)
def healthz() -> Response:
    """Alive: the process answers."""
    return json_response({"status": "ok"})


@health.get("/readyz", response_model=Health, responses={503: {"description": "not ready"}})
def readyz(request: Request) -> Response:
    """Ready: every model loaded and warmed up."""
    problem = getattr(request.app.state, "load_error", None)
    if getattr(request.app.state, "engine", None) is None:
        return json_response({"status": "not ready", "detail": problem or "starting"}, 503)
    return json_response({"status": "ready"})


@metrics.get("/metrics", include_in_schema=False)
def prometheus(engine: EngineDep) -> Response:
    METRICS.active_sessions.set(len(engine.sessions))
    return Response(generate_latest(METRICS.registry), media_type=CONTENT_TYPE_LATEST)


@api.get("/models", response_model=ModelList)
def list_models(engine: EngineDep) -> Response:
    models = []
    for model in engine.registry.models.values():
        card = model.card.raw
        models.append({
            "name": card["name"], "skeleton": {k: card["skeleton"][k] for k in ("name", "joint_names", "parents")},
            "input_frames": card["input_frames"],
            "horizons": sorted({h for h in (10, 25) if h <= card["horizon"]} | {card["horizon"]}),
            "fps": card["fps"], "units": card["units"], "dataset": card["dataset"], "preset": card["preset"],
            "accuracy": card.get("validation"),
        })
    defaults = {str(h): engine.registry.resolve(None, h).card.name for h in engine.registry.horizons()}
    return json_response({"models": models, "default_by_horizon": defaults})


async def _predict_one(engine: Engine, body: PredictRequest | PredictBatchRequest, windows_poses: list) -> tuple:
    fmt = _format(body)
    model, horizon = engine.resolve(body.model, body.horizon, fmt)
    rows, motions = [], []
    for poses in windows_poses:
        window, motion = engine.to_model_frame(poses, fmt, model)
        engine.check_window(window, model)
        rows.append(window)
        motions.append(motion)
    future = await engine.predict(model, np.stack(rows), horizon)
    frames = [engine.from_model_frame(f, fmt, model, m) for f, m in zip(future, motions)]
    return model, horizon, frames


def _prediction_body(model, horizon: int, units: str, started: float, **frames) -> dict:
    return {"model": model.card.name, "horizon": horizon, "fps": model.card.fps, "units": units, **frames,
            "latency_ms": logs.monotonic_ms(started)}


@api.post("/predict", response_model=Prediction)
async def predict(body: PredictRequest, engine: EngineDep) -> Response:
    """The next `horizon` poses after the 10 given ones."""
    started = time.perf_counter()
    model, horizon, frames = await _predict_one(engine, body, [body.poses])
    return json_response(_prediction_body(model, horizon, body.units, started, frames=frames[0]))


@api.post("/predict/batch", response_model=PredictionBatch)
async def predict_batch(body: PredictBatchRequest, engine: EngineDep) -> Response:
    """Many windows in one model call."""
    started = time.perf_counter()
    if len(body.windows) > engine.settings.max_batch_windows:
        raise ServiceError(ErrorCode.invalid_request, f"at most {engine.settings.max_batch_windows} windows a request")
    model, horizon, frames = await _predict_one(engine, body, [w.poses for w in body.windows])
    return json_response(_prediction_body(model, horizon, body.units, started, predictions=frames))


def _unknown_session() -> ServiceError:
    return ServiceError(ErrorCode.unknown_session, "no such session (expired, deleted or never created)")


def _session_or_404(engine: Engine, session_id: str) -> Session:
    session = engine.sessions.get(session_id)
    if session is None:
        raise _unknown_session()
    return session


def _session_info(session: Session, ttl_s: float) -> dict:
    fmt = session.pose_format
    return {"session_id": session.session_id, "model": session.model.card.name, "horizon": session.horizon,
            "buffered": session.buffered, "received": session.count, "ttl_s": ttl_s, "units": fmt.units,
            "layout": fmt.layout, "frame": fmt.frame}


@api.post("/sessions", response_model=SessionCreated, status_code=201)
def create_session(body: SessionCreate, engine: EngineDep) -> Response:
    """A sliding window of the latest 10 poses, kept until deleted or idle for ttl_s."""
    fmt = _format(body)
    model, horizon = engine.resolve(body.model, body.horizon, fmt)
    try:
        session = engine.sessions.create(model, horizon, fmt)
    except SessionLimitReached as error:
        raise ServiceError(ErrorCode.session_limit_reached, str(error)) from None
    return json_response({"session_id": session.session_id, "ttl_s": engine.settings.session_ttl_s,
                          "model": model.card.name, "horizon": horizon}, 201)


@api.post("/sessions/{session_id}/poses", response_model=SessionAppended)
async def append_poses(session_id: str, body: SessionPoses, engine: EngineDep) -> Response:
    """Appends poses; once 10 are buffered, answers the prediction from the latest 10."""
    started = time.perf_counter()
    session = _session_or_404(engine, session_id)
    if len(body.poses) > engine.settings.max_frames_per_message:
        raise ServiceError(ErrorCode.invalid_request, f"at most {engine.settings.max_frames_per_message} poses a message")
    rows, motion = engine.to_model_frame(body.poses, session.pose_format, session.model)
    session.append(rows, motion)
    window, world = session.window(), session.world
    prediction = None
    if window is not None:
        future = await engine.predict(session.model, window[None], session.horizon)
        frames = engine.from_model_frame(future[0], session.pose_format, session.model, world)
        prediction = _prediction_body(session.model, session.horizon, session.pose_format.units, started,
                                      frames=frames)
    return json_response({"buffered": session.buffered, "prediction": prediction})


@api.get("/sessions/{session_id}", response_model=SessionInfo)
def get_session(session_id: str, engine: EngineDep) -> Response:
    return json_response(_session_info(_session_or_404(engine, session_id), engine.settings.session_ttl_s))


@api.delete("/sessions/{session_id}", status_code=204)
def delete_session(session_id: str, engine: EngineDep) -> Response:
    if not engine.sessions.delete(session_id):
        raise _unknown_session()
    return Response(status_code=204)
