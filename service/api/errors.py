"""One error enum, mapped once to HTTP status and the one error body shape; domain errors mapped to it here."""

from __future__ import annotations

import logging
from enum import Enum
from typing import Any

import orjson
from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.responses import Response
from starlette.routing import Match

from service.core import errors as domain

log = logging.getLogger(__name__)


class ErrorCode(str, Enum):
    invalid_request = "invalid_request"
    invalid_poses = "invalid_poses"
    unsupported_horizon = "unsupported_horizon"
    unsupported_uncertainty = "unsupported_uncertainty"
    unknown_model = "unknown_model"
    unknown_session = "unknown_session"
    not_found = "not_found"
    method_not_allowed = "method_not_allowed"
    payload_too_large = "payload_too_large"
    unauthorized = "unauthorized"
    rate_limited = "rate_limited"
    overloaded = "overloaded"
    session_limit_reached = "session_limit_reached"
    not_ready = "not_ready"
    session_store_unavailable = "session_store_unavailable"
    inference_failed = "inference_failed"
    internal_error = "internal_error"


STATUS = {
    ErrorCode.invalid_request: 422, ErrorCode.invalid_poses: 422, ErrorCode.unsupported_horizon: 422,
    ErrorCode.unsupported_uncertainty: 422,
    ErrorCode.unknown_model: 404, ErrorCode.unknown_session: 404, ErrorCode.not_found: 404,
    ErrorCode.method_not_allowed: 405, ErrorCode.payload_too_large: 413, ErrorCode.unauthorized: 401,
    ErrorCode.rate_limited: 429, ErrorCode.overloaded: 429, ErrorCode.session_limit_reached: 429,
    ErrorCode.not_ready: 503, ErrorCode.session_store_unavailable: 503, ErrorCode.inference_failed: 500,
    ErrorCode.internal_error: 500,
}
RETRY_AFTER_S = {ErrorCode.overloaded: 1, ErrorCode.session_limit_reached: 5, ErrorCode.not_ready: 1,
                 ErrorCode.rate_limited: 1, ErrorCode.session_store_unavailable: 1}


DOMAIN_CODES: dict[type[domain.DomainError], ErrorCode] = {
    domain.UnknownModel: ErrorCode.unknown_model, domain.UnsupportedHorizon: ErrorCode.unsupported_horizon,
    domain.UnsupportedUncertainty: ErrorCode.unsupported_uncertainty,
    domain.InvalidPoses: ErrorCode.invalid_poses, domain.UnknownSession: ErrorCode.unknown_session,
    domain.SessionLimitReached: ErrorCode.session_limit_reached, domain.Overloaded: ErrorCode.overloaded,
    domain.InferenceFailed: ErrorCode.inference_failed,
    domain.SessionStoreUnavailable: ErrorCode.session_store_unavailable,
}


class ServiceError(Exception):
    """An error as the API reports it: a code, a message and what would work instead."""

    def __init__(self, code: ErrorCode, message: str, details: Any = None) -> None:
        super().__init__(message)
        self.code, self.message, self.details = code, message, details

    @classmethod
    def from_domain(cls, error: domain.DomainError) -> ServiceError:
        return cls(DOMAIN_CODES[type(error)], error.message, error.details)

    def body(self) -> dict:
        return {"error": {"code": self.code.value, "message": self.message, "details": self.details}}


def error_response(error: ServiceError, headers: dict | None = None) -> Response:
    headers = dict(headers or {})
    if error.code in RETRY_AFTER_S:
        headers["Retry-After"] = str(RETRY_AFTER_S[error.code])
    return Response(orjson.dumps(error.body()), status_code=STATUS[error.code], media_type="application/json",
                    headers=headers)


def _validation_details(error: RequestValidationError) -> list[dict]:
    """Where and what, without echoing the (possibly huge) input back."""
    return [{"loc": list(e.get("loc", ())), "msg": e.get("msg", ""), "type": e.get("type", "")}
            for e in error.errors()[:20]]


def _allowed_methods(request: Request) -> list[str]:
    """Every method of every route on this path (Starlette names only the first route's)."""
    methods: set[str] = set()
    for route in request.app.router.routes:
        match, _ = route.matches(request.scope)  # PARTIAL: the path matches, the method does not
        if match != Match.NONE and getattr(route, "methods", None):
            methods |= set(route.methods)
    return sorted(methods)


def install_error_handlers(app: FastAPI) -> None:
    @app.exception_handler(ServiceError)
    async def _service_error(request: Request, error: ServiceError) -> Response:
        return error_response(error)

    @app.exception_handler(domain.DomainError)
    async def _domain_error(request: Request, error: domain.DomainError) -> Response:
        return error_response(ServiceError.from_domain(error))

    @app.exception_handler(RequestValidationError)
    async def _validation_error(request: Request, error: RequestValidationError) -> Response:
        return error_response(ServiceError(ErrorCode.invalid_request, "the request does not match the schema",
                                           _validation_details(error)))

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(request: Request, error: StarletteHTTPException) -> Response:
        code = {404: ErrorCode.not_found, 405: ErrorCode.method_not_allowed,
                413: ErrorCode.payload_too_large}.get(error.status_code, ErrorCode.invalid_request)
        headers = dict(error.headers or {})
        if error.status_code == 405:
            headers["Allow"] = ", ".join(_allowed_methods(request))
        return error_response(ServiceError(code, str(error.detail)), headers)

    @app.exception_handler(Exception)
    async def _unexpected(request: Request, error: Exception) -> Response:
        log.exception("unhandled error", extra={"path": request.url.path})
        return error_response(ServiceError(ErrorCode.internal_error, "internal error"))
