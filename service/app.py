"""create_app(settings): wiring and lifespan only."""

from __future__ import annotations

import logging
import secrets
import time
from contextlib import asynccontextmanager
from pathlib import Path

from fastapi import FastAPI
from fastapi.responses import FileResponse
from fastapi.staticfiles import StaticFiles
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service import logs
from service.api import http, ws
from service.api.errors import ErrorCode, ServiceError, error_response, install_error_handlers
from service.engine import Engine
from service.metrics import METRICS
from service.registry import ModelLoadError, ModelRegistry
from service.settings import Settings

log = logging.getLogger("service")
WEB_DIR = Path(__file__).parent / "web"


class BodyLimitMiddleware:
    """413 for HTTP bodies over the limit, by Content-Length or by counting what arrives."""

    def __init__(self, app: ASGIApp, max_bytes: int) -> None:
        self.app, self.max_bytes = app, max_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        length = dict(scope.get("headers", [])).get(b"content-length")
        too_big = ServiceError(ErrorCode.payload_too_large, f"request bodies are limited to {self.max_bytes} bytes")
        if length is not None and (not length.isdigit() or int(length) > self.max_bytes):
            return await error_response(too_big)(scope, receive, send)
        received = 0

        async def limited_receive() -> Message:
            nonlocal received
            message = await receive()
            received += len(message.get("body", b""))
            if received > self.max_bytes:
                raise _BodyTooLarge
            return message

        try:
            await self.app(scope, limited_receive, send)
        except _BodyTooLarge:
            await error_response(too_big)(scope, receive, send)


class _BodyTooLarge(Exception):
    pass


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
            route = scope.get("route")
            path = getattr(route, "path", "unmatched")
            METRICS.requests.labels(route=path, status=str(status)).inc()
            METRICS.request_seconds.labels(route=path).observe(time.perf_counter() - started)
            log.info("request", extra={"method": scope.get("method"), "path": scope.get("path"), "status": status,
                                        "ms": logs.monotonic_ms(started)})
            logs.request_id.reset(token)


def create_app(settings: Settings | None = None) -> FastAPI:
    settings = settings or Settings()

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        app.state.engine = None
        try:
            registry = ModelRegistry.load(settings)
        except ModelLoadError as error:
            app.state.load_error = str(error)
            log.error("cannot serve: %s", error)
            raise RuntimeError(f"cannot serve: {error}") from None
        engine = Engine(settings, registry)
        engine.start()
        app.state.engine = engine
        log.info("ready", extra={"models": sorted(registry.models)})
        try:
            yield
        finally:
            await close_streams(app, ws.CLOSE_GOING_AWAY)
            app.state.engine = None
            await engine.stop()

    app = FastAPI(title="MGCN motion prediction", version="1", lifespan=lifespan,
                  description="Predicts the next 400 ms or 1 s of human motion from the latest 10 poses (25 fps).")
    app.state.settings = settings
    app.state.streams = set()
    app.state.load_error = None
    install_error_handlers(app)
    app.include_router(http.health)
    app.include_router(http.metrics)
    app.include_router(http.api)
    app.include_router(ws.router)
    if WEB_DIR.is_dir():  # the demo page at / and its files under /web (a mount at / would shadow 405s)
        app.mount("/web", StaticFiles(directory=WEB_DIR), name="web")

        @app.get("/", include_in_schema=False)
        def demo_page() -> FileResponse:
            return FileResponse(WEB_DIR / "index.html")
    app.add_middleware(BodyLimitMiddleware, max_bytes=settings.max_body_bytes)
    app.add_middleware(AccessLogMiddleware)
    return app


async def close_streams(app: FastAPI, code: int) -> None:
    """Closes every open websocket stream (shutdown: 1001 going away)."""
    for connection in list(app.state.streams):
        await connection.close(code, "server shutting down")
