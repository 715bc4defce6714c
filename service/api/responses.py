"""JSON bodies with numpy arrays, serialised once by orjson (faster than FastAPI's encoder)."""

from __future__ import annotations

import orjson
from starlette.responses import Response


def json_response(body: dict, status_code: int = 200, headers: dict[str, str] | None = None) -> Response:
    return Response(orjson.dumps(body, option=orjson.OPT_SERIALIZE_NUMPY), status_code=status_code,
                    media_type="application/json", headers=headers)
