"""Routes whose JSON request bodies are parsed by orjson: a window of poses is 660 numbers, which the standard
library's parser took about a quarter of a millisecond to read (a cProfile of the server)."""

from __future__ import annotations

import json
from collections.abc import Callable, Coroutine
from typing import Any

import orjson
from fastapi.routing import APIRoute
from starlette.requests import Request
from starlette.responses import Response


class OrjsonRequest(Request):
    async def json(self) -> Any:
        if not hasattr(self, "_json"):
            body = await self.body()
            try:
                self._json = orjson.loads(body)
            except orjson.JSONDecodeError:  # what strict JSON lacks (NaN, Infinity, huge integers) gets the
                self._json = json.loads(body)  # standard parser, so a NaN pose still gets its specific 422
        return self._json


class OrjsonRoute(APIRoute):
    def get_route_handler(self) -> Callable[[Request], Coroutine[Any, Any, Response]]:
        handler = super().get_route_handler()

        async def parse_with_orjson(request: Request) -> Response:
            return await handler(OrjsonRequest(request.scope, request.receive))
        return parse_with_orjson
