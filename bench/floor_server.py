"""The framework's floor: a server on the service's own stack (uvicorn as mgcn-serve configures it, FastAPI's
websocket route) that answers each binary pose from the 10th on with a prediction-sized message of zeros, with
no checks, window or model. What it costs a pose is what the serving code cannot go below without leaving that stack.

    python -m bench.load --floor --sessions 30    # the service, then this floor, in one run

Speaks just enough of the service's protocol for bench/load.py: /readyz, an empty /metrics, /v1/predict and
/v1/stream (hello -> ready; pose -> prediction).
"""

from __future__ import annotations

import argparse

import uvicorn
from fastapi import FastAPI, Response, WebSocket, WebSocketDisconnect

from service.api.stream.codec import POSE_HEADER, PREDICTION_HEADER
from service.process.server import uvicorn_config
from service.settings import Settings

FLOAT32_BYTES = 4
OBSERVED = 10  # the service answers a stream from its 10th pose on (a full window); so does the floor


def floor_app(reply_floats: int) -> FastAPI:
    """The floor's app; each prediction carries `reply_floats` float32 zeros after the header."""
    app = FastAPI()
    # a pose's header is its int64 seq, which also starts a prediction's header: the rest is the same each time
    after_seq = PREDICTION_HEADER.pack(0, 0.0)[POSE_HEADER.size:] + bytes(reply_floats * FLOAT32_BYTES)

    @app.get("/readyz")
    async def ready() -> dict:
        return {"status": "ready"}

    @app.get("/metrics")
    async def metrics() -> Response:
        return Response("", media_type="text/plain")

    @app.post("/v1/predict")
    async def predict() -> dict:
        return {"frames": []}

    @app.websocket("/v1/stream")
    async def stream(websocket: WebSocket) -> None:
        await websocket.accept()
        try:
            await websocket.receive_text()  # the hello
            await websocket.send_text('{"type": "ready"}')
            poses = 0
            while True:
                pose = await websocket.receive_bytes()
                poses += 1
                if poses < OBSERVED:
                    continue
                await websocket.send_bytes(pose[:POSE_HEADER.size] + after_seq)
        except WebSocketDisconnect:
            pass

    return app


def main() -> None:
    parser = argparse.ArgumentParser(prog="bench.floor_server", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--port", type=int, required=True)
    parser.add_argument("--reply-floats", type=int, required=True, help="float32 values in each prediction")
    args = parser.parse_args()
    settings = Settings(port=args.port)
    uvicorn.Server(uvicorn_config(floor_app(args.reply_floats), settings)).run()


if __name__ == "__main__":
    main()
