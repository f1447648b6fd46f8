"""Operational endpoints, open without a token: health, readiness, metrics.

Also ``POST /echo`` for benchmarks, only with ``DSSE_ECHO_ENDPOINT``.
"""

from __future__ import annotations

from typing import Annotated, Any

import orjson
from fastapi import APIRouter, Query, Request
from prometheus_client import CONTENT_TYPE_LATEST
from starlette.responses import Response

from service.deps import MetricsDep, SettingsDep
from service.schemas import Health, Readiness
from service.snapshot import check_json_content_type, decode_json, read_body

router = APIRouter(tags=["operations"])
echo_router = APIRouter(include_in_schema=False)


@router.get("/healthz", response_model=Health, summary="Liveness")
async def healthz() -> dict[str, str]:
    """The process answers."""
    return {"status": "ok"}


@router.get("/readyz", response_model=Readiness, summary="Readiness",
            responses={503: {"model": Readiness, "description": "No feeder can be estimated "
                             "(yet); the reasons say why."}})
async def readyz(request: Request) -> Response:
    """Ready when at least one feeder can be estimated.

    Unavailable feeders are listed with their reasons either way.
    """
    reg = getattr(request.app.state, "registry", None)
    if reg is None:
        doc: dict[str, Any] = {"status": "not ready", "feeders": [],
                               "reasons": ["feeders are not loaded yet"]}
    else:
        doc = {"status": "ready" if reg.ready else "not ready",
               "feeders": [e.status() for e in reg.entries.values()], "reasons": reg.problems()}
    return Response(orjson.dumps(doc), status_code=200 if doc["status"] == "ready" else 503,
                    media_type="application/json")


@router.get("/metrics", summary="Prometheus metrics", response_class=Response,
            responses={200: {"content": {"text/plain": {"schema": {"type": "string"}}},
                             "description": "Prometheus text format."}})
async def metrics(metrics: MetricsDep) -> Response:
    """Metrics in the Prometheus text format.

    Request and estimation latencies, auto choices, fallbacks, unobservable snapshots and
    bad data removed.
    """
    return Response(metrics.exposition(), media_type=CONTENT_TYPE_LATEST)


@echo_router.post("/echo")
async def echo(request: Request, settings: SettingsDep,
               size: Annotated[int | None, Query(alias="bytes", ge=2, le=1 << 24)] = None,
               ) -> Response:
    """Read and decode the body like the estimate endpoint, answer ``size`` bytes of JSON."""
    check_json_content_type(request)
    raw = await read_body(request, settings.max_body_bytes)
    decode_json(raw)
    n = size if size is not None else len(raw)
    return Response(b'"' + b" " * (n - 2) + b'"', media_type="application/json")
