"""The optional API key: constant-time comparison, from a header or the websocket hello.

The rule: with MGCN_API_KEY set, every HTTP route but /healthz and /readyz needs the key (API, metrics,
docs, schema and demo page alike), checked once, in ApiKeyMiddleware; websocket streams check it at hello.
"""

from __future__ import annotations

import hmac

from starlette.datastructures import Headers
from starlette.types import ASGIApp, Receive, Scope, Send

from service.api.errors import ErrorCode, ServiceError, error_response
from service.settings import Settings

OPEN_PATHS = frozenset({"/healthz", "/readyz"})  # orchestrators probe these without credentials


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


class ApiKeyMiddleware:
    """401 for any HTTP request without the key, before its body is read; websockets pass to their hello."""

    def __init__(self, app: ASGIApp, settings: Settings) -> None:
        self.app, self.settings = app, settings

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if (scope["type"] == "http" and self.settings.api_key is not None and scope["path"] not in OPEN_PATHS
                and not key_matches(self.settings, offered_key(Headers(scope=scope)))):
            denied = ServiceError(ErrorCode.unauthorized, "a valid API key is required (X-API-Key header)")
            return await error_response(denied)(scope, receive, send)
        await self.app(scope, receive, send)
