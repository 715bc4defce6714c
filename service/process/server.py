"""One serving process: the models loaded once, then uvicorn with a graceful stop (drain, close streams, exit 0)."""

from __future__ import annotations

import asyncio
import contextlib
import logging
import signal
import socket
import sys
import threading
from collections.abc import Iterator

import uvicorn

from service import logs
from service.api.stream.connection import CLOSE_GOING_AWAY
from service.app import close_streams, create_app
from service.core.card import ModelLoadError
from service.runtime.registry import ModelRegistry
from service.settings import Settings

log = logging.getLogger("service")


class GracefulServer(uvicorn.Server):
    """On SIGTERM: stop accepting, close websocket streams with 1001, let in-flight requests finish, exit 0."""

    def __init__(self, config: uvicorn.Config, app, models: list[str], drain_s: float = 0.0) -> None:
        super().__init__(config)
        self.service_app, self.models, self.drain_s = app, models, drain_s
        self.loop: asyncio.AbstractEventLoop | None = None

    def handle_exit(self, sig: int, frame) -> None:
        """With a drain time, the first signal only marks the service not ready (a balancer takes it out of
        rotation while it still answers); the stop itself follows after drain_s. A second signal stops now."""
        if self.drain_s > 0 and not self.service_app.state.draining and self.loop is not None:
            self.service_app.state.draining = True
            log.info("draining", extra={"seconds": self.drain_s})
            self.loop.call_later(self.drain_s, super().handle_exit, sig, None)
            return
        super().handle_exit(sig, frame)

    @contextlib.contextmanager
    def capture_signals(self) -> Iterator[None]:
        """SIGTERM and SIGINT start the graceful stop. Unlike uvicorn's default, the signal is not raised
        again once the server has stopped: SIGTERM is this service's normal stop, so it exits 0."""
        if threading.current_thread() is not threading.main_thread():
            yield
            return
        previous = {sig: signal.signal(sig, self.handle_exit) for sig in (signal.SIGINT, signal.SIGTERM)}
        try:
            yield
        finally:
            for sig, handler in previous.items():
                signal.signal(sig, handler)

    async def startup(self, sockets=None) -> None:
        self.loop = asyncio.get_running_loop()
        await super().startup(sockets)
        if self.started:  # the port is bound: only now is the service ready
            log.info("ready", extra={"models": self.models, "port": self.config.port})

    async def shutdown(self, sockets=None) -> None:
        await close_streams(self.service_app, CLOSE_GOING_AWAY)
        await super().shutdown(sockets)


def serve_on(settings: Settings, sockets: list[socket.socket] | None = None) -> None:
    """One serving process: the models loaded and warmed up once, then uvicorn on `sockets` (a worker's,
    bound by the parent) or on settings.host:port."""
    logs.configure(settings.log_level)
    try:  # fail fast with the file's name, before binding a port, instead of a crash loop with a trace
        registry = ModelRegistry.load(settings)
    except ModelLoadError as error:
        log.error("cannot serve: %s", error)
        sys.exit(f"mgcn-serve: cannot serve: {error}")
    app = create_app(settings, registry)
    server = GracefulServer(uvicorn_config(app, settings), app, sorted(registry.models), settings.drain_s)
    server.run(sockets=sockets)  # uvicorn picks uvloop and httptools, which the install brings
    sys.exit(0 if server.started else 1)


def uvicorn_config(app, settings: Settings) -> uvicorn.Config:
    """How uvicorn serves the app: the websocket protocol and its limits from the settings, no access log (also
    the framework floor's server, bench/floor_server.py, so the two are served alike)."""
    return uvicorn.Config(app, host=settings.host, port=settings.port, log_config=None,
                          ws=settings.ws_implementation, ws_max_size=settings.max_body_bytes,
                          ws_per_message_deflate=settings.ws_compression,
                          # uvicorn annotates int | None but hands it to asyncio.timeout(), which takes
                          # float seconds: the annotation is narrower than what uvicorn accepts
                          timeout_graceful_shutdown=settings.shutdown_timeout_s,  # type: ignore[arg-type]
                          access_log=False, lifespan="on")


def bind(settings: Settings) -> socket.socket:
    """The listening socket the workers share (the kernel hands each connection to one of them)."""
    family = socket.AF_INET6 if ":" in settings.host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((settings.host, settings.port))
    except OSError as error:
        sys.exit(f"mgcn-serve: cannot bind {settings.host}:{settings.port}: {error}")
    sock.set_inheritable(True)
    return sock
