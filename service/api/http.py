"""HTTP routes of API v1: models, one-shot predictions and sessions."""

from __future__ import annotations

import time
from typing import Any

from fastapi import APIRouter
from starlette.responses import Response

from service import logs
from service.api.deps import EngineDep
from service.api.errors import ErrorCode, ServiceError
from service.api.responses import json_response
from service.api.routing import OrjsonRoute
from service.api.schemas import (
    ErrorBody,
    ModelList,
    PredictBatchRequest,
    Prediction,
    PredictionBatch,
    PredictRequest,
    SessionAppended,
    SessionCreate,
    SessionCreated,
    SessionInfo,
    SessionPoses,
)
from service.core.errors import UnknownSession
from service.core.frames import PoseFormat, layout_joints, layouts_of
from service.runtime.engine import Engine, Forecast
from service.runtime.registry import LoadedModel
from service.stores.base import SessionView

_ERRORS: dict[int | str, dict[str, Any]] = {status: {"model": ErrorBody, "description": text} for status, text in (
    (401, "API key missing or wrong"), (404, "unknown model or session"), (413, "body too large"),
    (422, "invalid request or poses"), (429, "overloaded or a limit reached; see Retry-After"),
    (500, "inference failed"), (503, "not ready"))}
# the API key, where set, is checked by ApiKeyMiddleware
api = APIRouter(prefix="/v1", responses=_ERRORS, route_class=OrjsonRoute)


@api.get("/models", response_model=ModelList)
def list_models(engine: EngineDep) -> Response:
    registry = engine.registry
    models = []
    for model in registry.models.values():
        card = model.card
        models.append({
            "name": card.name, "skeleton": {"name": card.skeleton, "joint_names": card.joint_names,
                                            "parents": card.parents, "full_tree_parents": card.full_tree_parents},
            "input_frames": card.input_frames,
            "horizons": registry.horizons_of(model),
            "fps": card.fps, "units": card.units, "representation": card.representation,
            "mirror_average": card.mirror_average, "passes": card.passes, "joined_from": card.joined_from,
            "layouts": {layout: layout_joints(card, layout) for layout in layouts_of(card)},
            "frames": ["model", "world"] if card.representation == "positions" else ["model"],
            "world_root_path": root_path.name if (root_path := registry.root_path_for(card)) else None,
            "pose_frame": card.pose_frame,
            "dataset": card.dataset, "preset": card.preset,
            "accuracy": card.validation, "untrained_actions": card.untrained_actions,
            "uncertainty_levels": card.calibration.levels if card.calibration else [],
        })
    defaults = {str(h): registry.resolve(None, h).card.name for h in registry.horizons()}
    world = {str(h): name for h, name in registry.world_defaults().items()}
    return json_response({"models": models, "default_by_horizon": defaults, "world_default_by_horizon": world})


async def _predict(engine: Engine, body: PredictRequest | PredictBatchRequest,
                   windows_poses: list) -> tuple[LoadedModel, int, list[Forecast]]:
    fmt = body.pose_format
    model, horizon = engine.resolve(body.model, body.horizon, fmt, body.uncertainty)
    return model, horizon, await engine.predict_poses(model, horizon, fmt, windows_poses, body.uncertainty)


def _prediction_body(model, horizon: int, fmt: PoseFormat, latency_ms: float, **frames) -> dict:
    return {"model": model.card.name, "horizon": horizon, "fps": model.card.fps, "units": fmt.frames_units(model.card),
            **frames,
            "latency_ms": latency_ms}


def _server_timing(forecasts: list[Forecast], latency_ms: float) -> dict[str, str]:
    """The W3C Server-Timing header: of the latency the body reports, the longest wait for a lane and the
    longest model call among the request's windows, so a client sees what the server itself added."""
    timings = [f.timing for f in forecasts if f.timing is not None]  # the engine times every window
    queue_ms = max((t.queue_s for t in timings), default=0.0) * 1000
    model_ms = max((t.model_s for t in timings), default=0.0) * 1000
    return {"Server-Timing": f"queue;dur={queue_ms:.3f}, model;dur={model_ms:.3f}, total;dur={latency_ms:.3f}"}


@api.post("/predict", response_model=Prediction)
async def predict(body: PredictRequest, engine: EngineDep) -> Response:
    """The next `horizon` poses after the 10 given ones."""
    started = time.perf_counter()
    model, horizon, (forecast,) = await _predict(engine, body, [body.poses])
    latency_ms = logs.monotonic_ms(started)
    return json_response(_prediction_body(model, horizon, body.pose_format, latency_ms, **forecast.fields()),
                         headers=_server_timing([forecast], latency_ms))


@api.post("/predict/batch", response_model=PredictionBatch)
async def predict_batch(body: PredictBatchRequest, engine: EngineDep) -> Response:
    """Many windows in one model call."""
    started = time.perf_counter()
    if len(body.windows) > engine.settings.max_batch_windows:
        raise ServiceError(ErrorCode.invalid_request, f"at most {engine.settings.max_batch_windows} windows a request")
    model, horizon, forecasts = await _predict(engine, body, [w.poses for w in body.windows])
    extra = {} if body.uncertainty is None else {"radii": [f.radius for f in forecasts]}
    if body.output == "both":
        extra["positions"] = [f.positions for f in forecasts]
    latency_ms = logs.monotonic_ms(started)
    return json_response(_prediction_body(model, horizon, body.pose_format, latency_ms,
                                          predictions=[f.frames for f in forecasts], **extra),
                         headers=_server_timing(forecasts, latency_ms))


def _session_info(view: SessionView, ttl_s: float) -> dict:
    meta, fmt = view.meta, view.meta.pose_format
    return {"session_id": meta.session_id, "model": meta.model, "horizon": meta.horizon, "buffered": view.buffered,
            "received": view.count, "ttl_s": ttl_s, "units": fmt.units, "layout": fmt.layout, "frame": fmt.frame,
            "output": fmt.output, "up": fmt.up, "uncertainty": meta.uncertainty, "adapt": meta.adapt}


@api.post("/sessions", response_model=SessionCreated, status_code=201)
async def create_session(body: SessionCreate, engine: EngineDep) -> Response:
    """A sliding window of the latest 10 poses, kept until deleted or idle for ttl_s."""
    fmt = body.pose_format
    model, horizon = engine.resolve(body.model, body.horizon, fmt, body.uncertainty)
    view = await engine.sessions.create(model.card, horizon, fmt, body.uncertainty, body.adapt)
    return json_response({"session_id": view.meta.session_id, "ttl_s": engine.settings.session_ttl_s,
                          "model": model.card.name, "horizon": horizon}, 201)


@api.post("/sessions/{session_id}/poses", response_model=SessionAppended)
async def append_poses(session_id: str, body: SessionPoses, engine: EngineDep) -> Response:
    """Appends poses; once 10 are buffered, answers the prediction from the latest 10."""
    started = time.perf_counter()
    if len(body.poses) > engine.settings.max_frames_per_message:
        raise ServiceError(ErrorCode.invalid_request,
                           f"at most {engine.settings.max_frames_per_message} poses a message")
    meta = await engine.sessions.meta(session_id)
    model, fmt = engine.registry.resolve(meta.model, meta.horizon), meta.pose_format
    poses = engine.client_poses(body.poses)
    rows, motion = engine.poses_in(poses, fmt, model.card)  # bad poses change nothing: checked before the append
    view = await engine.sessions.append(session_id, rows, motion)
    online = view.online or meta.online_radii(model.card)
    if online is not None:
        engine.observe(online, poses, view.count, model.card.name)
    forecast = None
    if view.window is not None:
        (forecast,) = await engine.forecast(model, meta.horizon, fmt, view.window[None], [view.world],
                                            meta.uncertainty)
        if online is not None:
            forecast = engine.adapted(online, forecast, view.count)
    if online is not None:
        await engine.sessions.save_online(session_id, online, view.count)
    if forecast is None:
        return json_response({"buffered": view.buffered, "prediction": None})
    latency_ms = logs.monotonic_ms(started)
    return json_response({"buffered": view.buffered,
                          "prediction": _prediction_body(model, meta.horizon, fmt, latency_ms, **forecast.fields())},
                         headers=_server_timing([forecast], latency_ms))


@api.get("/sessions/{session_id}", response_model=SessionInfo)
async def get_session(session_id: str, engine: EngineDep) -> Response:
    return json_response(_session_info(await engine.sessions.get(session_id), engine.settings.session_ttl_s))


@api.delete("/sessions/{session_id}", status_code=204)
async def delete_session(session_id: str, engine: EngineDep) -> Response:
    if not await engine.sessions.delete(session_id):
        raise UnknownSession()
    return Response(status_code=204)
