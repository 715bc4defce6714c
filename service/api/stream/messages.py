"""The stream's JSON messages: hello validated by the same pydantic models as HTTP, errors in one shape."""

from __future__ import annotations

from typing import Literal

import orjson
from pydantic import ConfigDict, Field, ValidationError

from service.api.errors import ErrorCode, ServiceError
from service.api.schemas import ModelSelection
from service.frames import PoseFormat

MESSAGE_TYPES = ("hello", "pose", "bye")


class Hello(ModelSelection):
    """The first message: which model and horizon, the pose options, how often to predict, the encoding."""

    model_config = ConfigDict(extra="forbid", strict=True)  # JSON types as sent: no "10" for 10, no true for 1

    type: Literal["hello"]
    every: int = Field(1, ge=1, le=1000, description="predict every n-th pose")
    encoding: Literal["json", "f32"] = Field("json", description="'f32': binary poses and predictions")
    api_key: str | None = None

    @property
    def pose_format(self) -> PoseFormat:
        return PoseFormat(units=self.units, layout=self.layout, frame=self.frame, output=self.output)


def parse_hello(body: dict) -> Hello:
    """The hello, or a ServiceError with the code a client can act on (unsupported_horizon, invalid_request)."""
    try:
        return Hello.model_validate(body)
    except ValidationError as error:
        problems = error.errors()
        unknown = sorted(str(p["loc"][0]) for p in problems if p["type"] == "extra_forbidden")
        if unknown:
            raise ServiceError(ErrorCode.invalid_request, f"unknown hello fields: {unknown}") from None
        first = problems[0]
        field = str(first["loc"][0]) if first["loc"] else "hello"
        code = ErrorCode.unsupported_horizon if field == "horizon" else ErrorCode.invalid_request
        raise ServiceError(code, f"{field}: {first['msg']}") from None


def error_message(code: ErrorCode, message: str, seq: int | None = None) -> str:
    body: dict = {"type": "error", "code": code.value, "message": message}
    if seq is not None:
        body["seq"] = seq
    return orjson.dumps(body).decode()
