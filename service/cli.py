"""mgcn-serve: run the prediction service with uvicorn (flags override MGCN_ settings)."""

from __future__ import annotations

import argparse
import contextlib
import logging
import signal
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

log = logging.getLogger("service")


class GracefulServer(uvicorn.Server):
    """On SIGTERM: stop accepting, close websocket streams with 1001, let in-flight requests finish, exit 0."""

    def __init__(self, config: uvicorn.Config, app, models: list[str]) -> None:
        super().__init__(config)
        self.service_app, self.models = app, models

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
        await super().startup(sockets)
        if self.started:  # the port is bound: only now is the service ready
            log.info("ready", extra={"models": self.models, "port": self.config.port})

    async def shutdown(self, sockets=None) -> None:
        await close_streams(self.service_app, CLOSE_GOING_AWAY)
        await super().shutdown(sockets)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="mgcn-serve", description="Serve MGCN motion prediction over HTTP and "
                                     "websocket. Every setting is also an MGCN_ environment variable.")
    parser.add_argument("--host", help="bind address (default 127.0.0.1; MGCN_HOST)")
    parser.add_argument("--port", type=int, help="port (default 8000; MGCN_PORT)")
    parser.add_argument("--models", type=Path, help="models folder (default: the bundled models; MGCN_MODELS_DIR)")
    parser.add_argument("--threads", type=int, help="onnxruntime intra-op threads per batch (default 1; MGCN_THREADS)")
    parser.add_argument("--log-level", choices=["debug", "info", "warning", "error"])
    args = parser.parse_args(argv)
    overrides = {k: v for k, v in {"host": args.host, "port": args.port, "models_dir": args.models,
                                   "threads": args.threads, "log_level": args.log_level}.items() if v is not None}
    try:
        settings = Settings(**overrides)
    except ValueError as error:
        sys.exit(f"mgcn-serve: invalid settings: {error}")
    logs.configure(settings.log_level)
    try:  # fail fast with the file's name, before binding a port, instead of a crash loop with a trace
        registry = ModelRegistry.load(settings)
    except ModelLoadError as error:
        log.error("cannot serve: %s", error)
        sys.exit(f"mgcn-serve: cannot serve: {error}")
    app = create_app(settings, registry)  # loaded and warmed up once, here
    config = uvicorn.Config(app, host=settings.host, port=settings.port, log_config=None,
                            ws_max_size=settings.max_body_bytes, ws_per_message_deflate=settings.ws_compression,
                            timeout_graceful_shutdown=settings.shutdown_timeout_s,
                            access_log=False, lifespan="on")
    server = GracefulServer(config, app, sorted(registry.models))
    server.run()  # uvicorn picks uvloop when installed (uvicorn[standard])
    sys.exit(0 if server.started else 1)


if __name__ == "__main__":
    main()
