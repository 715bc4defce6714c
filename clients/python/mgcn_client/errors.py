"""Typed errors carrying the service's error code, message and details."""

from __future__ import annotations

from typing import Any


class ServiceError(Exception):
    """The service answered with an error (`code` is the service's error code, e.g. 'invalid_poses')."""

    def __init__(self, code: str, message: str, status: int | None = None, details: Any = None) -> None:
        super().__init__(f"{code}: {message}")
        self.code, self.message, self.status, self.details = code, message, status, details


class InvalidRequest(ServiceError):
    """422 and other 4xx: the request or poses were refused; nothing changed on the server."""


class NotFound(ServiceError):
    """Unknown model, session or route."""


class Unauthorized(ServiceError):
    """A valid API key is required."""


class Overloaded(ServiceError):
    """429: shed under load or a limit reached; retry after `retry_after_s`."""

    retry_after_s: float | None = None


class ServerError(ServiceError):
    """5xx."""


class StreamClosed(ServiceError):
    """The websocket stream was closed by the server and could not be resumed."""


_BY_STATUS = {401: Unauthorized, 404: NotFound, 429: Overloaded}


def from_response(status: int, body: Any, retry_after: str | None = None) -> ServiceError:
    error = body.get("error", {}) if isinstance(body, dict) else {}
    code, message = error.get("code", f"http_{status}"), error.get("message", str(body)[:200])
    kind = _BY_STATUS.get(status, ServerError if status >= 500 else InvalidRequest)
    result = kind(code, message, status, error.get("details"))
    if isinstance(result, Overloaded) and retry_after:
        result.retry_after_s = float(retry_after)
    return result


def from_stream_message(message: dict) -> ServiceError:
    code = message.get("code", "error")
    kind = {"unauthorized": Unauthorized, "unknown_model": NotFound, "overloaded": Overloaded,
            "session_limit_reached": Overloaded, "rate_limited": Overloaded}.get(code, InvalidRequest)
    return kind(code, message.get("message", ""))
