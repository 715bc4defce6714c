"""WS /v1/stream: one pose at a time in, the newest prediction out (service/api/stream/ holds the parts)."""

from __future__ import annotations

from fastapi import APIRouter, WebSocket

from service.api.deps import MaybeEngineDep
from service.api.stream.connection import CLOSE_TRY_LATER, StreamConnection
from service.metrics import METRICS

router = APIRouter()


@router.websocket("/v1/stream")
async def stream(websocket: WebSocket, engine: MaybeEngineDep) -> None:
    await websocket.accept()
    if engine is None:
        await websocket.close(CLOSE_TRY_LATER, "not ready")
        return
    connection = StreamConnection(websocket, engine)
    streams: set = websocket.app.state.streams
    streams.add(connection)
    METRICS.active_streams.inc()
    try:
        await connection.run()
    finally:
        streams.discard(connection)
        METRICS.active_streams.dec()
