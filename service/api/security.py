"""The optional API key: constant-time comparison, header or websocket hello."""

from __future__ import annotations

import hmac

from fastapi import Request

from service.api.errors import ErrorCode, ServiceError
from service.settings import Settings


def key_matches(settings: Settings, offered: str | None) -> bool:
    if settings.api_key is None:
        return True
    expected = settings.api_key.get_secret_value().encode()
    return offered is not None and hmac.compare_digest(offered.encode(), expected)


def offered_key(headers) -> str | None:
    key = headers.get("x-api-key")
    if key is None and headers.get("authorization", "").lower().startswith("bearer "):
        key = headers["authorization"][7:]
    return key


def require_api_key(request: Request) -> None:
    if not key_matches(request.app.state.settings, offered_key(request.headers)):
        raise ServiceError(ErrorCode.unauthorized, "a valid API key is required (X-API-Key header)")
