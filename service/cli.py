"""mgcn-serve: run the prediction service with uvicorn (flags override MGCN_ settings)."""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import logging
import signal
import socket
import sys
import threading
from collections.abc import Iterator
from pathlib import Path

import uvicorn

from service import logs
from service.api.stream.connection import CLOSE_GOING_AWAY
from service.app import close_streams, create_app
from service.registry import ModelLoadError, ModelRegistry
from service.settings import Settings
from service.workers import Supervisor, metrics_folder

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
    config = uvicorn.Config(app, host=settings.host, port=settings.port, log_config=None,
                            ws_max_size=settings.max_body_bytes, ws_per_message_deflate=settings.ws_compression,
                            timeout_graceful_shutdown=settings.shutdown_timeout_s,
                            access_log=False, lifespan="on")
    server = GracefulServer(config, app, sorted(registry.models), settings.drain_s)
    server.run(sockets=sockets)  # uvicorn picks uvloop when installed (uvicorn[standard])
    sys.exit(0 if server.started else 1)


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


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="mgcn-serve", description="Serve MGCN motion prediction over HTTP and "
                                     "websocket. Every setting is also an MGCN_ environment variable.")
    parser.add_argument("--host", help="bind address (default 127.0.0.1; MGCN_HOST)")
    parser.add_argument("--port", type=int, help="port (default 8000; MGCN_PORT)")
    parser.add_argument("--models", type=Path, help="models folder (default: the bundled models; MGCN_MODELS_DIR)")
    parser.add_argument("--threads", type=int, help="onnxruntime intra-op threads per batch (default 1; MGCN_THREADS)")
    parser.add_argument("--workers", type=int, help="worker processes on the port (default 1; MGCN_WORKERS); "
                                                    "more than one needs MGCN_SESSION_STORE=redis://...")
    parser.add_argument("--log-level", choices=["debug", "info", "warning", "error"])
    args = parser.parse_args(argv)
    overrides = {k: v for k, v in {"host": args.host, "port": args.port, "models_dir": args.models,
                                   "threads": args.threads, "workers": args.workers,
                                   "log_level": args.log_level}.items() if v is not None}
    try:
        settings = Settings(**overrides)
    except ValueError as error:
        sys.exit(f"mgcn-serve: invalid settings: {error}")
    if settings.workers == 1:
        serve_on(settings)
        return
    if settings.session_store == "memory":
        sys.exit(f"mgcn-serve: {settings.workers} workers cannot share HTTP sessions kept in one process's memory; "
                 "set MGCN_SESSION_STORE=redis://host:port/db (or run one worker)")
    logs.configure(settings.log_level)
    try:  # a broken model file stops start-up here, named, instead of a crash loop of workers
        ModelRegistry.load(settings)
    except ModelLoadError as error:
        sys.exit(f"mgcn-serve: cannot serve: {error}")
    metrics_folder()
    sys.exit(Supervisor(overrides, settings.workers, bind(settings)).run())


if __name__ == "__main__":
    main()
