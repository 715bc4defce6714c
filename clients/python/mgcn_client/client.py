"""MotionClient (sync) and AsyncMotionClient (async): the same API, sharing request and response code."""

from __future__ import annotations

import asyncio
import json
import struct
import time
from collections.abc import AsyncIterator, Callable, Iterable, Iterator
from dataclasses import dataclass
from typing import Any, Generic, TypeVar

import httpx
import numpy as np
from websockets.asyncio.client import connect as async_connect
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect as sync_connect

from mgcn_client.errors import ServiceError, StreamClosed, from_response, from_stream_message

POSE_HEADER = struct.Struct("<q")
PREDICTION_HEADER = struct.Struct("<qf")
RESUMABLE_CLOSE_CODES = {1001, 1006, 1011, 1012, 1013}  # going away, abnormal, error, restart, try later
WINDOW_POSES = 10  # the API's window; /v1/models gives each model's input_frames


@dataclass(frozen=True)
class StreamPrediction:
    seq: int  # the seq of the latest pose in the window it was predicted from
    frames: np.ndarray  # (horizon, joints, 3)
    latency_ms: float  # as the server measured it
    radius: np.ndarray | None = None  # (horizon, joints) when the stream asked for an uncertainty
    positions: np.ndarray | None = None  # (horizon, full_tree_joints, 3): an angle model's, with output "both"
    observed_coverage: np.ndarray | None = None  # (horizon,) the stream's radii's coverage so far (NaN: none yet)
    scored: np.ndarray | None = None  # (horizon,) how many of its predictions have been scored per future frame


def _options(units, layout, frame, output, up) -> dict:
    chosen = {"units": units, "layout": layout, "frame": frame, "output": output, "up": up}
    return {k: v for k, v in chosen.items() if v is not None}


def _selection(horizon, model, uncertainty, options) -> dict:
    """The horizon, the pose options, and the model and coverage where given."""
    chosen = {"model": model, "uncertainty": uncertainty}
    return {"horizon": horizon, **options, **{k: v for k, v in chosen.items() if v is not None}}


def _predict_body(window, horizon, model, uncertainty, options) -> dict:
    return {"poses": np.asarray(window, dtype=float).tolist(), **_selection(horizon, model, uncertainty, options)}


def _batch_body(windows, horizon, model, uncertainty, options) -> dict:
    return {"windows": [{"poses": np.asarray(w, dtype=float).tolist()} for w in windows],
            **_selection(horizon, model, uncertainty, options)}


def _with_radius(body: dict, frames_key: str = "frames", radius_key: str = "radius",
                 positions_key: str = "positions"):
    """The frames; (frames, radius) where the request asked for an uncertainty; (frames, positions) where it
    asked an angle model for output "both"."""
    frames = np.asarray(body[frames_key], dtype=np.float32)
    extra = next((body[k] for k in (radius_key, positions_key) if body.get(k) is not None), None)
    return frames if extra is None else (frames, np.asarray(extra, dtype=np.float32))


def _push_body(poses) -> dict:
    poses = np.asarray(poses, dtype=float)
    return {"poses": (poses[None] if poses.ndim == 2 else poses).tolist()}


def _pushed(body: dict):
    prediction = body["prediction"]
    return None if prediction is None else _with_radius(prediction)


def _checked(response: httpx.Response) -> dict[str, Any]:
    """The JSON body of a successful answer ({} for 204 No Content); an error answer raises its ServiceError."""
    if response.status_code == 204:
        return {}
    try:
        body = response.json()
    except ValueError:
        body = response.text
    if response.status_code >= 400:
        raise from_response(response.status_code, body, response.headers.get("retry-after"))
    if not isinstance(body, dict):
        raise ServiceError("unexpected_response", f"expected a JSON object, got {str(body)[:200]!r}",
                           response.status_code)
    return body


def _with_adapt(selection: dict, adapt: bool) -> dict:
    """A stream's or session's selection: with an uncertainty, whether its radii adapt online."""
    return selection | {"adapt": adapt} if "uncertainty" in selection else selection


def _hello(horizon, model, uncertainty, adapt, every, encoding, api_key, options) -> str:
    body = {"type": "hello", "every": every, "encoding": encoding,
            **_with_adapt(_selection(horizon, model, uncertainty, options), adapt)}
    if api_key:
        body["api_key"] = api_key
    return json.dumps(body)


def _encode_pose(seq: int, pose: np.ndarray, encoding: str) -> str | bytes:
    if encoding == "f32":
        return POSE_HEADER.pack(seq) + np.asarray(pose, dtype="<f4").tobytes()
    return json.dumps({"type": "pose", "seq": seq, "joints": np.asarray(pose, dtype=float).tolist()})


Shapes = tuple[list[int], list[int] | None, list[int] | None, list[int] | None]


def _shapes(ready: dict) -> Shapes:
    """(frames_shape, positions_shape, radius_shape, coverage_shape) from the ready message, in the binary
    frames' order (the coverage is followed by as many uint32 scored counts)."""
    return ready["frames_shape"], ready.get("positions_shape"), ready.get("radius_shape"), ready.get("coverage_shape")


def _decode(message: str | bytes, shapes: Shapes) -> StreamPrediction | None:
    """A prediction, None for other messages; error messages raise."""
    if isinstance(message, bytes):
        seq, latency_ms = PREDICTION_HEADER.unpack_from(message)
        values = np.frombuffer(message, "<f4", offset=PREDICTION_HEADER.size)
        frames_shape, *optional_shapes = shapes
        start = int(np.prod(frames_shape))
        frames = values[:start].reshape(frames_shape)
        optional: list[np.ndarray | None] = []
        for shape in optional_shapes:
            count = 0 if shape is None else int(np.prod(shape))
            optional.append(None if shape is None else values[start:start + count].reshape(shape))
            start += count
        positions, radius, observed = optional
        scored = None
        if observed is not None:
            scored = np.frombuffer(message, "<u4", len(observed), PREDICTION_HEADER.size + 4 * start)
        return StreamPrediction(seq, frames, latency_ms, radius, positions, observed, scored)
    body = json.loads(message)
    if body.get("type") == "prediction":
        radius, positions = (np.asarray(body[k], dtype=np.float32) if k in body else None
                             for k in ("radius", "positions"))
        observed = scored = None
        if "observed_coverage" in body:
            observed = np.array([np.nan if v is None else v for v in body["observed_coverage"]], np.float32)
            scored = np.asarray(body["scored"])
        return StreamPrediction(body["seq"], np.asarray(body["frames"], dtype=np.float32), body["latency_ms"], radius,
                                positions, observed, scored)
    if body.get("type") == "error":
        raise from_stream_message(body)
    return None


def _ready(message: str | bytes) -> dict:
    body = json.loads(message)
    if body.get("type") == "error":
        raise from_stream_message(body)
    if body.get("type") != "ready":
        raise StreamClosed("protocol_error", f"expected ready, got {body.get('type')!r}")
    return body


HttpClient = TypeVar("HttpClient", httpx.Client, httpx.AsyncClient)


class _Base(Generic[HttpClient]):
    """What both clients share: URLs, the API key, pose options, and an httpx client of `_http_class`."""

    _http_class: type[HttpClient]

    def __init__(self, base_url: str = "http://127.0.0.1:8000", api_key: str | None = None, *,
                 units: str | None = None, layout: str | None = None, frame: str | None = None,
                 output: str | None = None, up: str | None = None, timeout: float = 10.0) -> None:
        self.base_url = base_url.rstrip("/")
        self.ws_url = self.base_url.replace("http", "ws", 1) + "/v1/stream"
        self.api_key = api_key
        self.options = _options(units, layout, frame, output, up)
        self.headers = {"X-API-Key": api_key} if api_key else {}
        self.http: HttpClient = self._http_class(base_url=self.base_url, headers=self.headers, timeout=timeout)


class MotionClient(_Base[httpx.Client]):
    """Synchronous client. Poses are numpy arrays (frames, joints, 3) in the client's units and layout (an angle
    model's: exp-maps in radians; `output` "positions" or "both" adds forward kinematics)."""

    _http_class = httpx.Client

    def __enter__(self) -> MotionClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        self.http.close()

    def models(self) -> list[dict]:
        return _checked(self.http.get("/v1/models"))["models"]

    def wait_ready(self, timeout_s: float = 60.0, poll_s: float = 0.05,
                   still_starting: Callable[[], bool] | None = None) -> float:
        """Seconds until `/readyz` answers 200 (a starting service answers 503 or nothing while it loads its
        models); TimeoutError after `timeout_s`, or as soon as `still_starting()` says the server has died."""
        started = time.monotonic()
        while True:
            try:
                if self.http.get("/readyz", timeout=max(poll_s, 1.0)).status_code == 200:
                    return time.monotonic() - started
            except httpx.HTTPError:
                pass
            waited = time.monotonic() - started
            if waited > timeout_s or (still_starting is not None and not still_starting()):
                raise TimeoutError(f"{self.base_url} was not ready after {waited:.1f} s")
            time.sleep(poll_s)

    def predict(self, window: np.ndarray, horizon: int = 10, model: str | None = None,
                uncertainty: float | None = None):
        """(10, joints, 3) -> (horizon, joints, 3); with `uncertainty` (e.g. 0.9), (frames, radius (horizon, joints));
        from an angle model with output="both", (exp-maps, positions (horizon, full_tree_joints, 3))."""
        body = _predict_body(window, horizon, model, uncertainty, self.options)
        return _with_radius(_checked(self.http.post("/v1/predict", json=body)))

    def predict_batch(self, windows: np.ndarray, horizon: int = 10, model: str | None = None,
                      uncertainty: float | None = None):
        """(n, 10, joints, 3) -> (n, horizon, joints, 3) in one model call; with `uncertainty`, (frames, radii)."""
        body = _batch_body(windows, horizon, model, uncertainty, self.options)
        return _with_radius(_checked(self.http.post("/v1/predict/batch", json=body)), "predictions", "radii")

    def session(self, horizon: int = 10, model: str | None = None, uncertainty: float | None = None,
                adapt: bool = True) -> Session:
        """A server-side window; with `uncertainty`, its pushes answer (frames, radius), the radii corrected
        online unless `adapt` is False."""
        selection = _with_adapt(_selection(horizon, model, uncertainty, self.options), adapt)
        body = _checked(self.http.post("/v1/sessions", json=selection))
        return Session(self, body["session_id"], body["horizon"])

    def stream(self, poses: Iterable[np.ndarray], horizon: int = 10, model: str | None = None, every: int = 1,
               encoding: str = "f32", fps: float | None = None, reconnect: int = 3,
               drain_s: float = 2.0, uncertainty: float | None = None,
               adapt: bool = True) -> Iterator[StreamPrediction]:
        """Sends poses one by one (paced at `fps` if given) and yields predictions as they arrive.

        It ends as soon as the prediction of the last pose that is due one has arrived (waiting at most
        `drain_s` for it). A dropped connection is resumed up to `reconnect` times: a new hello, and the
        last 10 poses sent again so the window is full at once.
        """
        history: list[tuple[int, np.ndarray]] = []
        attempts = 0
        iterator = enumerate(poses)
        while True:
            try:
                with sync_connect(self.ws_url, additional_headers=self.headers, max_size=2**24) as ws:
                    ws.send(_hello(horizon, model, uncertainty, adapt, every, encoding, self.api_key, self.options))
                    shapes = _shapes(_ready(ws.recv(timeout=10)))
                    due = _LastDue(every)  # a new connection is a new session: its count starts again
                    for seq, pose in history[-WINDOW_POSES:]:
                        ws.send(_encode_pose(seq, pose, encoding))
                        due.sent(seq)
                    started, sent = time.perf_counter(), 0  # pacing restarts with each connection
                    while True:
                        if fps:  # until the next send, deliver what arrives (latency is not the client's)
                            deadline = started + sent / fps
                            while (remaining := deadline - time.perf_counter()) > 0:
                                message = _poll(ws, remaining)
                                if message is None:
                                    break
                                if (prediction := _decode(message, shapes)) is not None:
                                    yield prediction
                                    due.answered = prediction.seq
                        item = next(iterator, None)
                        if item is None:
                            break
                        seq, pose = item
                        sent += 1
                        history = (history + [(seq, np.asarray(pose))])[-WINDOW_POSES:]
                        ws.send(_encode_pose(seq, pose, encoding))
                        due.sent(seq)
                        while (message := _poll(ws, 0)) is not None:
                            if (prediction := _decode(message, shapes)) is not None:
                                yield prediction
                                due.answered = prediction.seq
                    deadline = time.perf_counter() + drain_s
                    while not due.done:
                        message = _poll(ws, max(0.0, deadline - time.perf_counter()))
                        if message is None:
                            break
                        if (prediction := _decode(message, shapes)) is not None:
                            yield prediction
                            due.answered = prediction.seq
                    return
            except ConnectionClosed as closed:
                code = closed.rcvd.code if closed.rcvd else 1006
                attempts += 1
                if code not in RESUMABLE_CLOSE_CODES or attempts > reconnect:
                    raise StreamClosed("stream_closed", f"closed with code {code}") from None
                time.sleep(min(2.0, 0.2 * 2**attempts))
            except OSError as error:
                attempts += 1
                if attempts > reconnect:
                    raise StreamClosed("connection_failed", str(error)) from None
                time.sleep(min(2.0, 0.2 * 2**attempts))


class _LastDue:
    """The pose whose prediction the server owes last: it answers every `every`-th pose once 10 are in,
    and always the newest one due, so a stream is over once that one has arrived."""

    def __init__(self, every: int) -> None:
        self.every, self.count = every, 0
        self.seq: int | None = None  # the last pose sent whose prediction is due
        self.answered: int | None = None  # the seq of the latest prediction received

    def sent(self, seq: int) -> None:
        self.count += 1
        if self.count >= WINDOW_POSES and (self.count - WINDOW_POSES) % self.every == 0:
            self.seq = seq

    @property
    def done(self) -> bool:
        return self.seq is None or self.answered == self.seq


def _poll(ws, timeout: float):
    try:
        return ws.recv(timeout=timeout)
    except TimeoutError:
        return None


class Session:
    """A server-side sliding window: push poses, get a prediction once 10 are buffered."""

    def __init__(self, client: MotionClient, session_id: str, horizon: int) -> None:
        self.client, self.session_id, self.horizon = client, session_id, horizon

    def __enter__(self) -> Session:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def push(self, poses: np.ndarray):
        """(n, joints, 3) or (joints, 3) new poses -> (horizon, joints, 3) once the window is full, else None;
        (frames, radius) for a session created with an uncertainty."""
        return _pushed(_checked(self.client.http.post(f"/v1/sessions/{self.session_id}/poses",
                                                      json=_push_body(poses))))

    def info(self) -> dict:
        return _checked(self.client.http.get(f"/v1/sessions/{self.session_id}"))

    def close(self) -> None:
        try:
            _checked(self.client.http.delete(f"/v1/sessions/{self.session_id}"))
        except ServiceError as error:
            if error.code != "unknown_session":  # already expired: nothing left to close
                raise


class AsyncMotionClient(_Base[httpx.AsyncClient]):
    """The same API as MotionClient, for asyncio code."""

    _http_class = httpx.AsyncClient

    async def __aenter__(self) -> AsyncMotionClient:
        return self

    async def __aexit__(self, *exc) -> None:
        await self.close()

    async def close(self) -> None:
        await self.http.aclose()

    async def models(self) -> list[dict]:
        return _checked(await self.http.get("/v1/models"))["models"]

    async def predict(self, window: np.ndarray, horizon: int = 10, model: str | None = None,
                      uncertainty: float | None = None):
        body = _predict_body(window, horizon, model, uncertainty, self.options)
        return _with_radius(_checked(await self.http.post("/v1/predict", json=body)))

    async def predict_batch(self, windows: np.ndarray, horizon: int = 10, model: str | None = None,
                            uncertainty: float | None = None):
        body = _batch_body(windows, horizon, model, uncertainty, self.options)
        return _with_radius(_checked(await self.http.post("/v1/predict/batch", json=body)), "predictions", "radii")

    async def session(self, horizon: int = 10, model: str | None = None,
                      uncertainty: float | None = None, adapt: bool = True) -> AsyncSession:
        selection = _with_adapt(_selection(horizon, model, uncertainty, self.options), adapt)
        body = _checked(await self.http.post("/v1/sessions", json=selection))
        return AsyncSession(self, body["session_id"], body["horizon"])

    async def stream(self, poses: Iterable[np.ndarray], horizon: int = 10, model: str | None = None,
                     every: int = 1, encoding: str = "f32", fps: float | None = None,
                     drain_s: float = 2.0, uncertainty: float | None = None,
                     adapt: bool = True) -> AsyncIterator[StreamPrediction]:
        """Sends poses (paced at `fps` if given) and yields predictions as they arrive; it ends as soon as the
        prediction of the last pose that is due one has arrived (waiting at most `drain_s` for it)."""
        async with async_connect(self.ws_url, additional_headers=self.headers, max_size=2**24) as ws:
            await ws.send(_hello(horizon, model, uncertainty, adapt, every, encoding, self.api_key, self.options))
            shapes = _shapes(_ready(await asyncio.wait_for(ws.recv(), 10)))
            received: asyncio.Queue = asyncio.Queue()

            async def reader() -> None:
                try:
                    async for message in ws:
                        await received.put(message)
                except ConnectionClosed:
                    pass
                await received.put(None)

            task = asyncio.create_task(reader())
            started = time.perf_counter()
            due = _LastDue(every)
            try:
                for seq, pose in enumerate(poses):
                    if fps:
                        await asyncio.sleep(max(0.0, started + seq / fps - time.perf_counter()))
                    await ws.send(_encode_pose(seq, pose, encoding))
                    due.sent(seq)
                    while not received.empty():
                        message = received.get_nowait()
                        if message is None:
                            raise StreamClosed("stream_closed", "the server closed the stream")
                        if (prediction := _decode(message, shapes)) is not None:
                            yield prediction
                            due.answered = prediction.seq
                deadline = time.perf_counter() + drain_s
                while not due.done and (remaining := deadline - time.perf_counter()) > 0:
                    try:
                        message = await asyncio.wait_for(received.get(), remaining)
                    except asyncio.TimeoutError:
                        break
                    if message is None:
                        break
                    if (prediction := _decode(message, shapes)) is not None:
                        yield prediction
                        due.answered = prediction.seq
            finally:
                task.cancel()


class AsyncSession:
    def __init__(self, client: AsyncMotionClient, session_id: str, horizon: int) -> None:
        self.client, self.session_id, self.horizon = client, session_id, horizon

    async def push(self, poses: np.ndarray):
        return _pushed(_checked(await self.client.http.post(f"/v1/sessions/{self.session_id}/poses",
                                                            json=_push_body(poses))))

    async def close(self) -> None:
        try:
            _checked(await self.client.http.delete(f"/v1/sessions/{self.session_id}"))
        except ServiceError as error:
            if error.code != "unknown_session":
                raise
