"""Client for the MGCN motion prediction service: numpy in, numpy out, over HTTP or a websocket stream."""

from mgcn_client.client import AsyncMotionClient, MotionClient, StreamPrediction
from mgcn_client.errors import (
    InvalidRequest,
    NotFound,
    Overloaded,
    ServerError,
    ServiceError,
    StreamClosed,
    Unauthorized,
)

__all__ = [
    "AsyncMotionClient", "InvalidRequest", "MotionClient", "NotFound", "Overloaded", "ServerError",
    "ServiceError", "StreamClosed", "StreamPrediction", "Unauthorized",
]
