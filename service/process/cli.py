"""mgcn-serve: run the prediction service with uvicorn (flags override MGCN_ settings)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from service import logs
from service.core.card import ModelLoadError
from service.process.server import bind, serve_on
from service.process.workers import Supervisor, metrics_folder
from service.runtime.registry import ModelRegistry
from service.settings import Settings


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
