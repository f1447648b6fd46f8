"""``POST /v1/feeders/{feeder}/estimate`` and ``.../estimate/batch``.

The hot path: read the body within its limit, decode it with orjson, check it with the
snapshot parser, estimate, and answer ``Estimate.to_json()`` serialised by orjson. P2N2
runs on the event loop (well under a millisecond); WLS and batches run in the thread
pool so that a long one does not stall other requests.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import Annotated, Any

import orjson
from fastapi import APIRouter, Depends, Query, Request
from starlette.concurrency import run_in_threadpool
from starlette.responses import Response

from grid.errors import DsseError, InvalidMeasurement
from grid.measurements import Measurement
from service import policy
from service.deps import EntryDep, require_token
from service.errors import ApiError, dsse_error_status
from service.metrics import Metrics
from service.registry import FeederEntry
from service.routers.common import error_responses, json_body, pick_method, snapshot_header
from service.schemas import BatchOut, EstimateOut, MethodName
from service.snapshot import check_json_content_type, decode_json, read_body

router = APIRouter(prefix="/v1/feeders/{feeder}", tags=["estimate"],
                   dependencies=[Depends(require_token)])

MethodQuery = Annotated[MethodName | None, Query(
    description="Estimator: auto (P2N2, then WLS where observable), p2n2 or wls. When the "
    "body names one too, they must agree.")]
_ERRORS = error_responses(400, 401, 404, 413, 415, 422, 503)
_JSON = "application/json"


@router.post(
    "/estimate", response_model=None, summary="Estimate every node's voltage from a snapshot",
    responses={200: {"model": EstimateOut, "description": "The estimate."}, **_ERRORS},
    openapi_extra=json_body("SnapshotIn", "A measurement snapshot (what `dsse snapshot` prints)."),
)
async def estimate(request: Request, entry: EntryDep, method: MethodQuery = None) -> Response:
    """Estimate one snapshot; the answer is what ``dsse estimate`` prints."""
    settings, metrics = request.app.state.settings, request.app.state.metrics
    check_json_content_type(request)
    body = decode_json(await read_body(request, settings.max_body_bytes))
    named, problems = snapshot_header(body, entry.name)
    chosen = pick_method(method, named)
    request.state.estimate_method = chosen
    measurements = _parse(entry, body, problems)
    t0 = time.perf_counter()
    try:
        if chosen == "p2n2":
            est = policy.estimate(entry.feeder, entry.model, measurements, chosen)  # type: ignore
        else:
            est = await run_in_threadpool(policy.estimate, entry.feeder, entry.model,
                                          measurements, chosen)
    except DsseError as exc:
        metrics.record_failure(entry.name, chosen, dsse_error_status(exc)[1],
                               time.perf_counter() - t0)
        raise
    metrics.record_estimate(entry.name, chosen, est)
    return Response(orjson.dumps(est.to_json()), media_type=_JSON)


@router.post(
    "/estimate/batch", response_model=None, summary="Estimate many snapshots in one call",
    responses={200: {"model": BatchOut, "description": "The estimates, in order."}, **_ERRORS},
    openapi_extra=json_body("BatchIn", "Snapshots of this feeder; each answered as a single "
                            "call would answer it. All are answered or none (422 naming each "
                            "failing snapshot)."),
)
async def estimate_batch(request: Request, entry: EntryDep, method: MethodQuery = None) -> Response:
    """Estimate many snapshots: P2N2 in one inference, WLS through its batch path."""
    settings = request.app.state.settings
    check_json_content_type(request)
    raw = await read_body(request, settings.max_body_bytes)
    # Megabytes of JSON: decode, check and estimate off the event loop.
    return await run_in_threadpool(_batch, request, entry, raw, method)


def _batch(request: Request, entry: FeederEntry, raw: bytes, method: str | None) -> Response:
    settings, metrics = request.app.state.settings, request.app.state.metrics
    body = decode_json(raw)
    if not isinstance(body, dict) or not isinstance(body.get("snapshots"), list):
        raise ApiError(422, "invalid_request", "body must be an object with a 'snapshots' list")
    extra = sorted(k for k in body if k not in ("snapshots", "method"))
    snaps = body["snapshots"]
    problems = [f"unknown field {k!r}; a batch has snapshots, method" for k in extra]
    if not snaps:
        problems.append("'snapshots' is empty")
    if len(snaps) > settings.max_batch:
        raise ApiError(422, "too_many_snapshots", f"{len(snaps)} snapshots; the limit is "
                       f"{settings.max_batch}", [f"send at most {settings.max_batch} per batch"])
    named = body.get("method")
    if named is not None and named not in policy.METHODS:
        problems.append(f"method must be one of {', '.join(policy.METHODS)}, got {named!r}")
        named = None
    if problems:
        raise ApiError(422, "invalid_request", problems[0], problems)
    chosen = pick_method(method, named)
    request.state.estimate_method = chosen
    return _run_batch(entry, snaps, chosen, metrics)


def _run_batch(entry: FeederEntry, snaps: Sequence[Any], method: str, metrics: Metrics) -> Response:
    t0 = time.perf_counter()
    batch: list[list[Measurement]] = []
    problems: list[str] = []
    for k, snap in enumerate(snaps):
        where = f"snapshots[{k}]: "
        named, header = snapshot_header(snap, entry.name, where)
        if named is not None and named != method:
            header.append(f"{where}method {named!r} differs from the batch's {method!r}")
        try:
            batch.append(_parse(entry, snap, header))
        except InvalidMeasurement as exc:
            problems += [p if p.startswith(where) else where + p for p in exc.problems]
    if problems:
        raise InvalidMeasurement(problems)
    try:
        ests = policy.estimate_batch(entry.feeder, entry.model, batch, method)  # type: ignore
    except DsseError as exc:
        metrics.record_failure(entry.name, method, dsse_error_status(exc)[1],
                               time.perf_counter() - t0)
        raise
    for est in ests:
        metrics.record_estimate(entry.name, method, est)
    doc = {"feeder": entry.name, "estimates": [e.to_json() for e in ests],
           "elapsed_ms": round((time.perf_counter() - t0) * 1e3, 4)}
    return Response(orjson.dumps(doc), media_type=_JSON)


def _parse(entry: FeederEntry, body: Any, problems: list[str]) -> list[Measurement]:
    """The snapshot's measurements; every problem (``problems`` first) in one error."""
    if not isinstance(body, dict):
        raise InvalidMeasurement(problems)
    try:
        measurements = entry.parser.parse(body)  # type: ignore[union-attr]
    except InvalidMeasurement as exc:
        raise InvalidMeasurement(problems + exc.problems) from None
    if problems:
        raise InvalidMeasurement(problems)
    return measurements



