"""WS /v1/stream: one pose at a time in, the newest prediction out.

A receive loop validates and buffers poses; at most one prediction per connection is in flight,
and a slow reader gets only the newest prediction (a one-slot mailbox), so nothing grows without
bound. Everything a connection sends goes through its one sender task.
"""

from __future__ import annotations

import asyncio
import struct
import time
from collections import deque
from typing import get_args

import numpy as np
import orjson
from fastapi import APIRouter, WebSocket
from starlette.websockets import WebSocketDisconnect, WebSocketState

from service.api.errors import ErrorCode, ServiceError
from service.api.schemas import MAX_HORIZON
from service.api.security import key_matches, offered_key
from service.engine import Engine
from service.frames import Frame, Layout, PoseFormat, Units
from service.metrics import METRICS
from service.sessions import Session, SessionLimitReached

router = APIRouter()

CLOSE_GOING_AWAY, CLOSE_UNSUPPORTED, CLOSE_INVALID, CLOSE_POLICY, CLOSE_TOO_BIG, CLOSE_TRY_LATER = (
    1001, 1003, 1007, 1008, 1009, 1013)
BINARY_HEADER = struct.Struct("<q")  # pose: int64 seq, then float32 joints*3
PREDICTION_HEADER = struct.Struct("<qf")  # prediction: int64 seq, float32 latency_ms, then float32 frames
MAX_CONTROL_BACKLOG = 64
POSE_OPTIONS = {"units": get_args(Units), "layout": get_args(Layout), "frame": get_args(Frame)}


class _Outbox:
    """What a connection still has to send: control messages in order, and only the newest prediction."""

    def __init__(self) -> None:
        self.control: deque[bytes | str] = deque()
        self.prediction: bytes | str | None = None
        self.ready = asyncio.Event()

    def put_control(self, message: bytes | str) -> bool:
        if len(self.control) >= MAX_CONTROL_BACKLOG:
            return False
        self.control.append(message)
        self.ready.set()
        return True

    def put_prediction(self, message: bytes | str) -> None:
        self.prediction = message  # an unsent older prediction is superseded, never queued
        self.ready.set()

    def take(self) -> bytes | str | None:
        if self.control:
            return self.control.popleft()
        message, self.prediction = self.prediction, None
        if not self.control:
            self.ready.clear()
        return message


def _error(code: ErrorCode, message: str, seq=None) -> str:
    body = {"type": "error", "code": code.value, "message": message}
    if seq is not None:
        body["seq"] = seq
    return orjson.dumps(body).decode()


class _RateLimit:
    def __init__(self, per_second: float) -> None:
        self.rate, self.tokens, self.stamp = per_second, per_second, time.monotonic()

    def allow(self) -> bool:
        now = time.monotonic()
        self.tokens = min(self.rate, self.tokens + (now - self.stamp) * self.rate)
        self.stamp = now
        if self.tokens >= 1.0:
            self.tokens -= 1.0
            return True
        return False


class StreamConnection:
    def __init__(self, websocket: WebSocket, engine: Engine) -> None:
        self.websocket = websocket
        self.engine = engine
        self.settings = engine.settings
        self.outbox = _Outbox()
        self.session: Session | None = None
        self.binary = False
        self.pending: tuple[int, np.ndarray, np.ndarray | None, float] | None = None
        self.predicting: asyncio.Task | None = None
        self.closed = asyncio.Event()
        self.send_lock = asyncio.Lock()  # one sender at a time: the send loop, or a closing error

    async def run(self) -> None:
        sender = asyncio.create_task(self._send_loop())
        try:
            await self._receive_loop()
        except WebSocketDisconnect:
            pass
        finally:
            if self.session is not None:
                self.engine.sessions.delete(self.session.session_id)  # a closed stream frees its session at once
            if self.predicting is not None:
                self.predicting.cancel()
            sender.cancel()

    async def close(self, code: int, reason: str = "", error: str | None = None) -> None:
        """Closes once, sending `error` first if given (under the send lock, so it is not interleaved)."""
        if self.closed.is_set():
            return
        self.closed.set()
        async with self.send_lock:
            if self.websocket.application_state != WebSocketState.CONNECTED:
                return
            try:
                if error is not None:
                    await self.websocket.send_text(error)
                await self.websocket.close(code, reason)
            except (RuntimeError, WebSocketDisconnect):  # the peer went away meanwhile
                pass

    async def _send_loop(self) -> None:
        try:
            while True:
                await self.outbox.ready.wait()
                message = self.outbox.take()
                if message is None or self.closed.is_set():
                    continue
                async with self.send_lock:
                    if isinstance(message, bytes):
                        await self.websocket.send_bytes(message)
                    else:
                        await self.websocket.send_text(message)
        except (WebSocketDisconnect, RuntimeError):
            pass

    async def _receive_loop(self) -> None:
        limit = _RateLimit(self.settings.ws_max_messages_per_s)
        while not self.closed.is_set():
            message = await self.websocket.receive()
            if message["type"] == "websocket.disconnect":
                return
            text, data = message.get("text"), message.get("bytes")
            size = len(text.encode()) if text is not None else len(data or b"")
            if size > self.settings.max_body_bytes:
                await self.close(CLOSE_TOO_BIG, "message too big")
                return
            if not limit.allow():
                METRICS.stream_messages.labels(type="rate_limited").inc()
                if not self.outbox.put_control(_error(ErrorCode.rate_limited, "too many messages; slow down")):
                    await self.close(CLOSE_POLICY, "not reading its messages")
                continue
            if data is not None:
                if not self.binary or self.session is None:
                    await self.close(CLOSE_UNSUPPORTED, "binary frames need encoding 'f32' in hello")
                    return
                self._on_binary_pose(data)
                continue
            try:
                body = orjson.loads(text)
            except orjson.JSONDecodeError:
                await self.close(CLOSE_INVALID, "not valid JSON")
                return
            await self._on_message(body)

    async def _on_message(self, body) -> None:
        kind = body.get("type") if isinstance(body, dict) else None
        METRICS.stream_messages.labels(type=str(kind)[:16] if kind in ("hello", "pose", "bye") else "other").inc()
        try:
            if kind == "hello":
                await self._on_hello(body)
            elif kind == "pose":
                self._on_pose(body)
            elif kind == "bye":
                await self.close(1000, "bye")
            else:
                raise ServiceError(ErrorCode.invalid_request, "message type must be 'hello', 'pose' or 'bye'")
        except ServiceError as error:
            seq = body.get("seq") if isinstance(body, dict) and isinstance(body.get("seq"), int) else None
            if not self.outbox.put_control(_error(error.code, error.message, seq)):
                await self.close(CLOSE_POLICY, "not reading its messages")

    async def _on_hello(self, body: dict) -> None:
        if self.session is not None:
            raise ServiceError(ErrorCode.invalid_request, "hello was already received on this connection")
        allowed = {"type", "horizon", "model", "every", "units", "layout", "frame", "encoding", "api_key"}
        unknown = sorted(set(body) - allowed)
        if unknown:
            raise ServiceError(ErrorCode.invalid_request, f"unknown hello fields: {unknown}")
        if not key_matches(self.settings, body.get("api_key") or offered_key(self.websocket.headers)):
            await self.close(CLOSE_POLICY, "unauthorized", _error(ErrorCode.unauthorized, "a valid API key is required"))
            return
        horizon, every = body.get("horizon"), body.get("every", 1)
        encoding = body.get("encoding", "json")
        if horizon is not None and (not isinstance(horizon, int) or isinstance(horizon, bool)
                                    or not 1 <= horizon <= MAX_HORIZON):
            raise ServiceError(ErrorCode.unsupported_horizon, "horizon must be an integer, e.g. 10 or 25")
        if not isinstance(every, int) or isinstance(every, bool) or not 1 <= every <= 1000:
            raise ServiceError(ErrorCode.invalid_request, "every must be an integer from 1 to 1000")
        if encoding not in ("json", "f32"):
            raise ServiceError(ErrorCode.invalid_request, "encoding must be 'json' or 'f32'")
        model_name = body.get("model")
        if model_name is not None and not isinstance(model_name, str):
            raise ServiceError(ErrorCode.invalid_request, "model must be a string")
        options = {k: body[k] for k in POSE_OPTIONS if k in body}
        for key, value in options.items():
            if value not in POSE_OPTIONS[key]:
                raise ServiceError(ErrorCode.invalid_request, f"{key} must be one of {list(POSE_OPTIONS[key])}")
        fmt = PoseFormat(**options)
        model, horizon = self.engine.resolve(model_name, horizon, fmt)
        try:
            self.session = self.engine.sessions.create(model, horizon, fmt, every)
        except SessionLimitReached as error:
            raise ServiceError(ErrorCode.session_limit_reached, str(error)) from None
        self.binary = encoding == "f32"
        joints = fmt.joints_in(model.card)  # answers come in the layout the poses came in
        ready = {"type": "ready", "session_id": self.session.session_id, "model": model.card.name,
                 "horizon": horizon, "fps": model.card.fps, "input_frames": model.card.input_frames,
                 "units": fmt.units, "layout": fmt.layout, "frame": fmt.frame, "encoding": encoding,
                 "pose_shape": [joints, 3], "frames_shape": [horizon, joints, 3]}
        if self.binary:
            ready["binary"] = {"pose": "int64 seq, then float32 pose_shape, little-endian",
                               "prediction": "int64 seq, float32 latency_ms, then float32 frames_shape"}
        self.outbox.put_control(orjson.dumps(ready).decode())

    def _require_session(self) -> Session:
        if self.session is None:
            raise ServiceError(ErrorCode.invalid_request, "send hello first")
        return self.session

    def _on_pose(self, body: dict) -> None:
        session = self._require_session()
        seq = body.get("seq")
        if not isinstance(seq, int) or isinstance(seq, bool):
            raise ServiceError(ErrorCode.invalid_request, "pose messages need an integer seq")
        if "joints" not in body:
            raise ServiceError(ErrorCode.invalid_poses, "pose messages need joints [J][3]")
        self._accept(session, seq, [body["joints"]])

    def _on_binary_pose(self, data: bytes) -> None:
        session = self.session
        card, fmt = session.model.card, session.pose_format
        values = 3 * fmt.joints_in(card)
        if len(data) != BINARY_HEADER.size + 4 * values:
            self.outbox.put_control(_error(
                ErrorCode.invalid_poses, f"binary pose must be {BINARY_HEADER.size + 4 * values} bytes "
                                         f"(int64 seq, {values} float32), got {len(data)}"))
            return
        (seq,) = BINARY_HEADER.unpack_from(data)
        pose = np.frombuffer(data, dtype="<f4", offset=BINARY_HEADER.size).reshape(1, -1, 3)
        try:
            self._accept(session, seq, pose)
        except ServiceError as error:
            self.outbox.put_control(_error(error.code, error.message, seq))

    def _accept(self, session: Session, seq: int, poses) -> None:
        rows, motion = self.engine.to_model_frame(poses, session.pose_format, session.model)
        session.append(rows, motion)
        window = session.window()
        if window is None or (session.count - session.model.card.input_frames) % session.every:
            return
        world = None if session.world is None else session.world.copy()
        self.pending = (seq, window, world, time.perf_counter())
        if self.predicting is None or self.predicting.done():
            self.predicting = asyncio.create_task(self._predict_pending())

    async def _predict_pending(self) -> None:
        """Predicts the newest due window; windows that arrive meanwhile replace each other."""
        session = self.session
        while self.pending is not None:
            seq, window, world, started = self.pending
            self.pending = None
            try:
                future = await self.engine.predict(session.model, window[None], session.horizon)
            except ServiceError as error:
                if error.code == ErrorCode.overloaded:
                    await self.close(CLOSE_TRY_LATER, "overloaded", _error(error.code, error.message, seq))
                    return
                self.outbox.put_control(_error(error.code, error.message, seq))
                continue
            frames = self.engine.from_model_frame(future[0], session.pose_format, session.model, world)
            latency_ms = (time.perf_counter() - started) * 1000
            METRICS.stream_prediction_seconds.labels(model=session.model.card.name).observe(latency_ms / 1000)
            if self.binary:
                message = PREDICTION_HEADER.pack(seq, latency_ms) + frames.astype("<f4").tobytes()
            else:
                message = orjson.dumps({"type": "prediction", "seq": seq, "frames": frames,
                                        "latency_ms": round(latency_ms, 3)},
                                       option=orjson.OPT_SERIALIZE_NUMPY).decode()
            self.outbox.put_prediction(message)


@router.websocket("/v1/stream")
async def stream(websocket: WebSocket) -> None:
    engine: Engine | None = getattr(websocket.app.state, "engine", None)
    await websocket.accept()
    if engine is None:
        await websocket.close(CLOSE_TRY_LATER, "not ready")
        return
    connection = StreamConnection(websocket, engine)
    streams: set = websocket.app.state.streams
    streams.add(connection)
    METRICS.active_streams.inc()
    try:
        await connection.run()
    finally:
        streams.discard(connection)
        METRICS.active_streams.dec()
