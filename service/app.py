"""create_app(settings, registry): wiring and lifespan only."""

from __future__ import annotations

import logging
import secrets
import time
from contextlib import asynccontextmanager
from pathlib import Path

from fastapi import FastAPI
from fastapi.responses import FileResponse
from fastapi.staticfiles import StaticFiles
from starlette.exceptions import HTTPException
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service import logs
from service.api import http, ops, ws
from service.api.docs import ASSETS, install_docs
from service.api.errors import ErrorCode, ServiceError, error_response, install_error_handlers
from service.api.security import ApiKeyMiddleware
from service.api.stream.connection import CLOSE_GOING_AWAY
from service.core.card import ModelLoadError
from service.metrics import METRICS
from service.runtime.engine import Engine
from service.runtime.registry import ModelRegistry
from service.settings import Settings

log = logging.getLogger("service")
WEB_DIR = Path(__file__).parent / "web"
MOUNTS = ("/web", ASSETS)  # static folders, labelled by prefix in the request metrics


class BodyLimitMiddleware:
    """413 payload_too_large for HTTP bodies over the limit: by Content-Length before anything is read, and by
    counting the bytes as they arrive in the receive stream, so a chunked body (no Content-Length) is held to the
    same limit and refused in the same shape before any route sees it."""

    def __init__(self, app: ASGIApp, max_bytes: int) -> None:
        self.app, self.max_bytes = app, max_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        message = f"request bodies are limited to {self.max_bytes} bytes"
        length = dict(scope.get("headers", [])).get(b"content-length")
        if length is not None and (not length.isdigit() or int(length) > self.max_bytes):
            return await error_response(ServiceError(ErrorCode.payload_too_large, message))(scope, receive, send)
        received, started = 0, False

        async def limited_receive() -> Message:
            nonlocal received
            message_in = await receive()
            if message_in["type"] == "http.request":
                received += len(message_in.get("body", b""))
                if received > self.max_bytes:
                    raise BodyTooLarge(message)
            return message_in

        async def watched_send(message_out: Message) -> None:
            nonlocal started
            started = started or message_out["type"] == "http.response.start"
            await send(message_out)

        try:
            await self.app(scope, limited_receive, watched_send)
        except BodyTooLarge:  # raised past the error handlers (a body read outside a route): answered here
            if started:
                raise
            await error_response(ServiceError(ErrorCode.payload_too_large, message))(scope, receive, send)


class BodyTooLarge(HTTPException):
    """Raised by the receive stream once a body passes the limit. An HTTPException on purpose: FastAPI turns any
    other exception raised while it reads a body into a 400 "error parsing the body", but lets this one through
    to the error handlers, which answer it as 413 payload_too_large."""

    def __init__(self, message: str) -> None:
        super().__init__(status_code=413, detail=message)


class AccessLogMiddleware:
    """Request id (X-Request-ID in or a new one), a JSON access line, and the request metrics."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        headers = dict(scope.get("headers", []))
        rid = headers.get(b"x-request-id", b"").decode("latin-1")[:64] or secrets.token_hex(8)
        token = logs.request_id.set(rid)
        started, status = time.perf_counter(), 500

        async def send_with_id(message: Message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = message["status"]
                message["headers"] = list(message.get("headers", [])) + [(b"x-request-id", rid.encode())]
            await send(message)

        try:
            await self.app(scope, receive, send_with_id)
        finally:
            path = _route_label(scope)
            METRICS.requests.labels(route=path, status=str(status)).inc()
            METRICS.request_seconds.labels(route=path).observe(time.perf_counter() - started)
            log.info("request", extra={"method": scope.get("method"), "path": scope.get("path"), "status": status,
                                        "ms": logs.monotonic_ms(started)})
            logs.request_id.reset(token)


def _route_label(scope: Scope) -> str:
    """The route's template (never the raw path: ids would explode the label set); mounts by their prefix."""
    route = scope.get("route")
    if route is not None:
        return route.path
    for mount in MOUNTS:
        if scope["path"].startswith(mount + "/"):
            return mount + "/{path}"
    return "unmatched"


def create_app(settings: Settings | None = None, registry: ModelRegistry | None = None) -> FastAPI:
    """The app over `registry` (loaded and warmed up once by the caller), or over the models it loads itself."""
    settings = settings or Settings()

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        app.state.engine = None
        try:
            models = registry or ModelRegistry.load(settings)
        except ModelLoadError as error:
            log.error("cannot serve: %s", error)
            raise RuntimeError(f"cannot serve: {error}") from None
        engine = Engine(settings, models)
        engine.start()
        app.state.engine = engine
        try:
            yield
        finally:
            await close_streams(app, CLOSE_GOING_AWAY)
            app.state.engine = None
            await engine.stop()

    app = FastAPI(title="MGCN motion prediction", version="1", lifespan=lifespan, openapi_url=None, docs_url=None,
                  redoc_url=None,
                  description="Predicts the next 400 ms or 1 s of human motion from the latest 10 poses (25 fps).")
    app.state.settings = settings
    app.state.streams = set()
    app.state.draining = False  # set by SIGTERM while MGCN_DRAIN_S runs: /readyz answers 503
    install_error_handlers(app)
    app.include_router(ops.health)
    app.include_router(ops.metrics)
    app.include_router(http.api)
    app.include_router(ws.router)
    install_docs(app)
    if WEB_DIR.is_dir():  # the demo page at / and its files under /web (a mount at / would shadow 405s)
        app.mount("/web", StaticFiles(directory=WEB_DIR), name="web")

        @app.get("/", include_in_schema=False)
        def demo_page() -> FileResponse:
            return FileResponse(WEB_DIR / "index.html")
    app.add_middleware(BodyLimitMiddleware, max_bytes=settings.max_body_bytes)
    app.add_middleware(ApiKeyMiddleware, settings=settings)  # before the body is read
    app.add_middleware(AccessLogMiddleware)  # outermost: refusals are logged and counted too
    return app


async def close_streams(app: FastAPI, code: int) -> None:
    """Closes every open websocket stream (shutdown: 1001 going away)."""
    for connection in list(app.state.streams):
        await connection.close(code, "server shutting down")
