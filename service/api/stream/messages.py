"""The stream's JSON messages: hello validated by the same pydantic models as HTTP, errors in one shape."""

from __future__ import annotations

from typing import Literal

import numpy as np
import orjson
from pydantic import ConfigDict, Field, ValidationError

from service.api.errors import ErrorCode, ServiceError
from service.api.schemas import AdaptOption, ModelSelection
from service.core.errors import InvalidPoses
from service.core.frames import shape_text

MESSAGE_TYPES = ("hello", "pose", "bye")


class Hello(ModelSelection, AdaptOption):
    """The first message: which model and horizon, the pose options, how often to predict, the encoding."""

    model_config = ConfigDict(extra="forbid", strict=True)  # JSON types as sent: no "10" for 10, no true for 1

    type: Literal["hello"]
    every: int = Field(1, ge=1, le=1000, description="predict every n-th pose")
    encoding: Literal["json", "f32"] = Field("json", description="'f32': binary poses and predictions")
    api_key: str | None = None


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


def pose_joints(joints: object, expected: int, layout: str) -> np.ndarray:
    """A pose message's joints -> a (1, joints, 3) array; a wrong shape raises InvalidPoses naming the joint shapes
    expected and received (values are checked later, with the HTTP path's checks)."""
    try:
        pose = np.asarray(joints, dtype=np.float64)
    except (ValueError, TypeError):
        raise InvalidPoses(f"{_wanted(expected, layout)}; got joints that are not a [joints][3] array of "
                           "numbers") from None
    if pose.shape != (expected, 3):
        got = f"{pose.shape[0]} joints ({shape_text(pose.shape)})" if pose.ndim == 2 and pose.shape[1] == 3 \
            else shape_text(pose.shape)
        raise InvalidPoses(f"{_wanted(expected, layout)}; got {got}")
    return pose[None]


def _wanted(expected: int, layout: str) -> str:
    return f"a pose is {expected} joints x 3 numbers ([{expected}][3] for layout {layout})"


def error_message(code: ErrorCode, message: str, seq: int | None = None) -> str:
    body: dict = {"type": "error", "code": code.value, "message": message}
    if seq is not None:
        body["seq"] = seq
    return orjson.dumps(body).decode()
