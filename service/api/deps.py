"""What routes depend on, the FastAPI way: the engine, for HTTP and websocket routes alike."""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends
from starlette.requests import HTTPConnection

from service.api.errors import ErrorCode, ServiceError
from service.runtime.engine import Engine


async def current_engine(connection: HTTPConnection) -> Engine | None:
    """The engine once every model is loaded and warmed up; None before start-up ends and after shutdown.

    `async` on purpose: FastAPI runs a plain `def` dependency in its thread pool, two thread hops a request."""
    return getattr(connection.app.state, "engine", None)


async def ready_engine(connection: HTTPConnection) -> Engine:
    engine = await current_engine(connection)
    if engine is None:
        raise ServiceError(ErrorCode.not_ready, "models are not loaded yet")
    return engine


EngineDep = Annotated[Engine, Depends(ready_engine)]
MaybeEngineDep = Annotated[Engine | None, Depends(current_engine)]
