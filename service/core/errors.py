"""What can go wrong in the domain, as exceptions that know nothing of HTTP or websockets.

`service.api.errors` maps each one, once, to its error code, HTTP status and websocket message.
"""

from __future__ import annotations

from typing import Any


class DomainError(Exception):
    """A request the service cannot honour; the message says why, `details` says what would work."""

    def __init__(self, message: str, details: Any = None) -> None:
        super().__init__(message)
        self.message, self.details = message, details


class UnknownModel(DomainError):
    pass


class UnsupportedHorizon(DomainError):
    pass


class InvalidPoses(DomainError, ValueError):
    """Poses that cannot be brought to the model's frame."""


class UnsupportedUncertainty(DomainError):
    """A coverage outside a model's calibrated levels, or a model without calibration."""


class UnknownSession(DomainError):
    def __init__(self) -> None:
        super().__init__("no such session (expired, deleted or never created)")


class SessionLimitReached(DomainError):
    pass


class SessionStoreUnavailable(DomainError):
    """The shared session store (Redis) does not answer; stateless predictions and streams still work."""


class Overloaded(DomainError):
    """The model's queue is full: the caller should retry later rather than wait without bound."""


class InferenceFailed(DomainError):
    """onnxruntime raised while running a batch."""
