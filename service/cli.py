"""mgcn-serve: run the prediction service with uvicorn (flags override MGCN_ settings)."""

from __future__ import annotations

import argparse
import logging
import signal
import sys
from pathlib import Path

import uvicorn

from service import logs
from service.app import close_streams, create_app
from service.api.ws import CLOSE_GOING_AWAY
from service.registry import ModelLoadError, ModelRegistry
from service.settings import Settings

log = logging.getLogger("service")


class GracefulServer(uvicorn.Server):
    """On SIGTERM: stop accepting, close websocket streams with 1001, let in-flight requests finish."""

    def __init__(self, config: uvicorn.Config, app) -> None:
        super().__init__(config)
        self.service_app = app

    def handle_exit(self, sig: int, frame) -> None:
        super().handle_exit(sig, frame)
        if sig == signal.SIGTERM and sig in self._captured_signals:
            # uvicorn re-raises captured signals after shutting down; SIGTERM is our normal stop, exit 0
            self._captured_signals.remove(sig)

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
        ModelRegistry.load(settings)
    except ModelLoadError as error:
        log.error("cannot serve: %s", error)
        sys.exit(f"mgcn-serve: cannot serve: {error}")
    app = create_app(settings)
    config = uvicorn.Config(app, host=settings.host, port=settings.port, log_config=None,
                            ws_max_size=settings.max_body_bytes, ws_per_message_deflate=settings.ws_compression,
                            timeout_graceful_shutdown=settings.shutdown_timeout_s,
                            access_log=False, lifespan="on")
    server = GracefulServer(config, app)
    server.run()  # uvicorn picks uvloop when installed (uvicorn[standard])
    sys.exit(0 if server.started else 1)


if __name__ == "__main__":
    main()
