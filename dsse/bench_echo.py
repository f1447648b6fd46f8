"""A bare echo app for ``dsse bench --only http``: FastAPI and orjson, nothing else.

No middleware, no settings, no models: ``POST /echo?bytes=N`` reads the body, decodes
it with orjson and answers N bytes of JSON. The bench serves it with uvicorn in a
process of its own, as ``dsse serve`` is served, and compares the estimate route with it
(``http_p2n2_vs_bare_echo``): what the service costs beyond receiving, decoding and
answering the same bytes.
"""

from __future__ import annotations

import orjson
from fastapi import FastAPI, Request
from starlette.responses import Response

app = FastAPI(openapi_url=None, docs_url=None, redoc_url=None)
_ANSWERS: dict[int, bytes] = {}


@app.post("/echo")
async def echo(request: Request) -> Response:
    """Decode the body, answer ``bytes`` bytes of JSON (a string of spaces)."""
    orjson.loads(await request.body())
    n = int(request.query_params.get("bytes", "2"))
    body = _ANSWERS.get(n)
    if body is None:
        body = _ANSWERS[n] = orjson.dumps(" " * max(n - 2, 0))
    return Response(body, media_type="application/json")
