"""One stream connection: a receive loop that validates and buffers poses, one prediction in flight.

The predicting task sends its prediction itself; while a slow reader holds that send up, newer windows replace
each other, so such a reader gets only the newest prediction and nothing grows without bound.
"""

from __future__ import annotations

import asyncio
import functools
import time
from collections import deque

import numpy as np
import orjson
from fastapi import WebSocket
from starlette.websockets import WebSocketDisconnect, WebSocketState

from service.api.errors import ErrorCode, ServiceError
from service.api.security import key_matches, offered_key
from service.api.stream.codec import binary_layout, decode_pose, encode_prediction, pose_seq
from service.api.stream.messages import MESSAGE_TYPES, error_message, parse_hello, pose_joints
from service.core.errors import DomainError
from service.metrics import METRICS
from service.runtime.engine import Engine
from service.runtime.registry import LoadedModel
from service.stores.memory import Session

CLOSE_GOING_AWAY, CLOSE_UNSUPPORTED, CLOSE_INVALID, CLOSE_POLICY, CLOSE_TOO_BIG, CLOSE_TRY_LATER = (
    1001, 1003, 1007, 1008, 1009, 1013)
MAX_CONTROL_BACKLOG = 64
MESSAGE_COUNTS = {kind: METRICS.stream_messages.labels(type=kind)  # counted on the hot path: looked up once
                  for kind in (*MESSAGE_TYPES, "other", "rate_limited")}


@functools.cache
def _prediction_latency(model: str):
    """The model's child of the prediction latency histogram: a labels() lookup costs more than its observe."""
    return METRICS.stream_prediction_seconds.labels(model=model)


def _api_error(error: ServiceError | DomainError) -> ServiceError:
    return error if isinstance(error, ServiceError) else ServiceError.from_domain(error)


class Outbox:
    """Control messages (errors, notices) still to send, in order: a sender task drains it, so the receive loop
    never waits on a slow reader. Predictions bypass it (see _predict_pending)."""

    def __init__(self) -> None:
        self.control: deque[bytes | str] = deque()
        self.ready = asyncio.Event()

    def put(self, message: bytes | str) -> bool:
        if len(self.control) >= MAX_CONTROL_BACKLOG:
            return False
        self.control.append(message)
        self.ready.set()
        return True

    def take(self) -> bytes | str:
        message = self.control.popleft()
        if not self.control:
            self.ready.clear()
        return message


class RateLimit:
    """A token bucket: `per_second` messages a second, bursts up to one second's worth."""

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
        self.outbox = Outbox()
        self.session: Session | None = None
        self.model: LoadedModel | None = None  # the stream's model, set with its session at hello
        self.binary = False
        self.pending: tuple[int, int, np.ndarray, np.ndarray | None, float] | None = None  # seq, count, window ...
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
                self.engine.streams.close(self.session.session_id)  # a closed stream frees its session at once
                if self.session.online is not None:
                    self.engine.closed(self.session.online, self.session.card.name)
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

    async def _send(self, message: bytes | str) -> bool:
        """Sends one message under the send lock; False once the stream is closing or its peer has gone."""
        async with self.send_lock:
            if self.closed.is_set():
                return False
            try:
                if isinstance(message, bytes):
                    await self.websocket.send_bytes(message)
                else:
                    await self.websocket.send_text(message)
            except (WebSocketDisconnect, RuntimeError):
                return False
        return True

    async def _send_loop(self) -> None:
        """Sends the control messages in order."""
        while True:
            await self.outbox.ready.wait()
            if not await self._send(self.outbox.take()):
                return

    async def _control(self, message: str) -> None:
        """Queues an error or notice; a client that does not read them is closed."""
        if not self.outbox.put(message):
            await self.close(CLOSE_POLICY, "not reading its messages")

    async def _receive_loop(self) -> None:
        limit = RateLimit(self.settings.ws_max_messages_per_s)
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
                MESSAGE_COUNTS["rate_limited"].inc()
                await self._control(error_message(ErrorCode.rate_limited, "too many messages; slow down"))
                continue
            if data is not None:
                if not self.binary or self.session is None or self.model is None:
                    await self.close(CLOSE_UNSUPPORTED, "binary frames need encoding 'f32' in hello")
                    return
                await self._on_binary_pose(self.session, self.model, data)
                continue
            try:
                body = orjson.loads(text or "")  # a text frame (ASGI: text or bytes, one of them)
            except orjson.JSONDecodeError:
                await self.close(CLOSE_INVALID, "not valid JSON")
                return
            await self._on_message(body)

    async def _on_message(self, body) -> None:
        kind = body.get("type") if isinstance(body, dict) else None
        MESSAGE_COUNTS[kind if kind in MESSAGE_TYPES else "other"].inc()
        try:
            if kind == "hello":
                await self._on_hello(body)
            elif kind == "pose":
                self._on_pose(body)
            elif kind == "bye":
                await self.close(1000, "bye")
            else:
                raise ServiceError(ErrorCode.invalid_request, "message type must be 'hello', 'pose' or 'bye'")
        except (ServiceError, DomainError) as error:
            failure = _api_error(error)
            seq = body.get("seq") if isinstance(body, dict) and isinstance(body.get("seq"), int) else None
            await self._control(error_message(failure.code, failure.message, seq))

    async def _on_hello(self, body: dict) -> None:
        if self.session is not None:
            raise ServiceError(ErrorCode.invalid_request, "hello was already received on this connection")
        offered = body.get("api_key") if isinstance(body.get("api_key"), str) else None
        if not key_matches(self.settings, offered or offered_key(self.websocket.headers)):
            await self.close(CLOSE_POLICY, "unauthorized",
                             error_message(ErrorCode.unauthorized, "a valid API key is required"))
            return
        hello = parse_hello(body)
        fmt = hello.pose_format
        model, horizon = self.engine.resolve(hello.model, hello.horizon, fmt, hello.uncertainty)
        self.session = self.engine.streams.open(model.card, horizon, fmt, hello.every, hello.uncertainty, hello.adapt)
        self.model = model
        self.binary = hello.encoding == "f32"
        card = model.card
        joints = fmt.joints_in(card)  # answers come in the layout the poses came in
        positions_shape = fmt.positions_shape(card, horizon)
        frames_shape = positions_shape if fmt.output == "positions" else [horizon, joints, 3]
        ready = {"type": "ready", "session_id": self.session.session_id, "model": card.name,
                 "horizon": horizon, "fps": card.fps, "input_frames": card.input_frames,
                 "units": fmt.frames_units(card), "layout": fmt.layout, "frame": fmt.frame, "up": fmt.up,
                 "output": fmt.output,
                 "encoding": hello.encoding, "pose_shape": [joints, 3], "frames_shape": frames_shape}
        if hello.uncertainty is not None:
            ready |= {"uncertainty": hello.uncertainty, "adapt": hello.adapt, "radius_shape": [horizon, joints],
                      "coverage_shape": [horizon]}
        if fmt.output == "both":
            ready["positions_shape"] = positions_shape
        if self.binary:
            ready["binary"] = binary_layout(hello.uncertainty is not None, fmt.output == "both")
        self.outbox.put(orjson.dumps(ready).decode())

    def _on_pose(self, body: dict) -> None:
        if self.session is None or self.model is None:
            raise ServiceError(ErrorCode.invalid_request, "send hello first")
        seq = body.get("seq")
        if not isinstance(seq, int) or isinstance(seq, bool):
            raise ServiceError(ErrorCode.invalid_request, "pose messages need an integer seq")
        fmt = self.session.pose_format
        joints = fmt.joints_in(self.session.card)
        if "joints" not in body:
            raise ServiceError(ErrorCode.invalid_poses, f"pose messages need joints [{joints}][3]")
        self._accept(self.session, self.model, seq, pose_joints(body["joints"], joints, fmt.layout))

    async def _on_binary_pose(self, session: Session, model: LoadedModel, data: bytes) -> None:
        MESSAGE_COUNTS["pose"].inc()
        seq = pose_seq(data)  # an error names the pose it answers, where the frame holds a seq
        try:
            seq, pose = decode_pose(data, session.pose_format.joints_in(session.card))
            self._accept(session, model, seq, pose)
        except DomainError as error:
            failure = ServiceError.from_domain(error)
            await self._control(error_message(failure.code, failure.message, seq))

    def _accept(self, session: Session, model: LoadedModel, seq: int, poses) -> None:
        poses = self.engine.client_poses(poses)
        rows, motion = self.engine.poses_in(poses, session.pose_format, session.card)
        session.append(rows, motion)
        if session.online is not None:
            self.engine.observe(session.online, poses, session.count, session.card.name)
        window = session.window()
        if window is None or (session.count - session.card.input_frames) % session.every:
            return
        world = None if session.world is None else session.world.copy()
        self.pending = (seq, session.count, window, world, time.perf_counter())
        if self.predicting is None or self.predicting.done():
            self.predicting = asyncio.create_task(self._predict_pending(session, model))

    async def _predict_pending(self, session: Session, model: LoadedModel) -> None:
        """Predicts the newest due window and sends it; windows that arrive meanwhile replace each other."""
        latency = _prediction_latency(session.card.name)
        while self.pending is not None:
            seq, count, window, world, started = self.pending
            self.pending = None
            try:
                (forecast,) = await self.engine.forecast(model, session.horizon, session.pose_format,
                                                         window[None], [world], session.uncertainty)
            except DomainError as error:
                failure = ServiceError.from_domain(error)
                message = error_message(failure.code, failure.message, seq)
                if failure.code == ErrorCode.overloaded:
                    await self.close(CLOSE_TRY_LATER, "overloaded", message)
                    return
                await self._control(message)
                continue
            if session.online is not None:
                forecast = self.engine.adapted(session.online, forecast, count)
            latency_ms = (time.perf_counter() - started) * 1000
            latency.observe(latency_ms / 1000)
            prediction: bytes | str
            if self.binary:
                prediction = encode_prediction(seq, latency_ms, forecast)
            else:
                body = {"type": "prediction", "seq": seq, **forecast.fields(), "latency_ms": round(latency_ms, 3)}
                prediction = orjson.dumps(body, option=orjson.OPT_SERIALIZE_NUMPY).decode()
            if not await self._send(prediction):
                return
