"""``POST /v1/feeders/{feeder}/estimate`` and ``.../estimate/batch``.

The hot path: read the body within its limit, decode it with orjson, check it with the
snapshot parser, estimate, and answer ``Estimate.to_json_bytes()``. A body that repeats
one read before with only its numbers changed skips the decoding and the parser
(:mod:`service.templates`). P2N2 runs on the
event loop, its inference awaited from the model's batcher where one is slow enough to
be worth stacking with concurrent requests' (:mod:`service.batching`), and so does
``auto``'s P2N2 part; WLS (``auto``'s too) and batches run on the process's estimation
pool (:mod:`service.executor`: a few threads behind a bounded queue, 503 with
``Retry-After`` when it is full) so that a long one does not stall other requests and many
at once do not fight for the GIL.

Both routes are :class:`~service.routers.common.RequestOnlyRoute`: documented from their
declared dependencies (the bearer token, the feeder path, the method query), but the
endpoints run those checks themselves, as plain functions, first thing.
"""

from __future__ import annotations

import time
from collections.abc import Awaitable, Callable, Sequence
from typing import Any, TypeVar

import numpy as np
import orjson
from fastapi import APIRouter, Depends, Request
from starlette.responses import Response

from grid.errors import DsseError, InvalidMeasurement
from grid.estimate import Estimate
from grid.measurements import Measurement
from service import policy
from service.columnar import (
    ColumnarBatch,
    columnar_answer,
    decode_columnar,
    is_columnar,
    parse_columnar,
)
from service.deps import FeederName, authorize, feeder_entry, require_token
from service.errors import ApiError, dsse_error_status
from service.executor import Overloaded
from service.metrics import Metrics
from service.procpool import AUTO_WLS
from service.registry import FeederEntry
from service.routers.common import (
    MethodQuery,
    RequestOnlyRoute,
    error_responses,
    method_query,
    pick_method,
    snapshot_header,
)
from service.schemas import BatchOut, ColumnarBatchOut, EstimateOut
from service.snapshot import check_json_content_type, decode_json, read_body

router = APIRouter(prefix="/v1/feeders/{feeder}", tags=["estimate"],
                   dependencies=[Depends(require_token)], route_class=RequestOnlyRoute)

_ERRORS = error_responses(400, 401, 404, 413, 415, 422, 503)
_JSON = "application/json"
T = TypeVar("T")


async def _parameters(feeder: FeederName, method: MethodQuery = None) -> None:
    """The routes' parameters, for the schema (checked by feeder_entry and method_query)."""


def _body(description: str, *schemas: str) -> dict[str, Any]:
    refs = [{"$ref": f"#/components/schemas/{s}"} for s in schemas]
    schema = refs[0] if len(refs) == 1 else {"oneOf": refs}
    return {"requestBody": {"required": True, "description": description,
                            "content": {_JSON: {"schema": schema}}}}


@router.post(
    "/estimate", response_model=None, summary="Estimate every node's voltage from a snapshot",
    dependencies=[Depends(_parameters)],
    responses={200: {"model": EstimateOut, "description": "The estimate."}, **_ERRORS},
    openapi_extra=_body("A measurement snapshot (what `dsse snapshot` prints).", "SnapshotIn"),
)
async def estimate(request: Request) -> Response:
    """Estimate one snapshot; the answer is what ``dsse estimate`` prints."""
    authorize(request)
    entry = feeder_entry(request)
    method = method_query(request)
    settings, metrics = request.app.state.settings, request.app.state.metrics
    check_json_content_type(request)
    raw = await read_body(request, settings.max_body_bytes)
    known = entry.templates.read(raw)  # a body seen before with other numbers: no decoding
    if known is not None:
        named, measurements = known
        chosen = pick_method(method, named)
        request.state.estimate_method = chosen
    else:
        body = decode_json(raw)
        named, problems = snapshot_header(body, entry.name)
        chosen = pick_method(method, named)
        request.state.estimate_method = chosen
        measurements = _parse(entry, body, problems)
        entry.templates.learn(raw, body, named, measurements)
    t0 = time.perf_counter()
    try:
        if chosen == "p2n2":
            est = await policy.estimate_p2n2(entry.feeder, entry.model, measurements)  # type: ignore
        elif chosen == "auto" and entry.model is not None:
            est = await policy.estimate_auto(entry.feeder, entry.model, measurements,
                                             _auto_wls(request, entry, measurements))
        elif request.app.state.procs is not None:  # in a worker process, off this GIL
            procs = request.app.state.procs
            est = await _pool_run(request, entry.name, chosen, None, lambda: procs.submit(
                entry.name, entry.feeder, measurements, chosen))
        else:
            est = await _pool_run(request, entry.name, chosen, policy.estimate, entry.feeder,
                                  entry.model, measurements, chosen, short=True)
    except DsseError as exc:
        metrics.record_failure(entry.name, chosen, dsse_error_status(exc)[1],
                               time.perf_counter() - t0)
        raise
    metrics.record_estimate(entry.name, chosen, est)
    request.app.state.latest.record(entry.name, est)
    return Response(est.to_json_bytes(), media_type=_JSON)


@router.post(
    "/estimate/batch", response_model=None, summary="Estimate many snapshots in one call",
    dependencies=[Depends(_parameters)],
    responses={200: {"model": BatchOut | ColumnarBatchOut,
                     "description": "The estimates, in order: a list of estimates for "
                     "snapshots, columns for a columnar batch."}, **_ERRORS},
    openapi_extra=_body(
        "Snapshots of this feeder, each answered as a single call would answer it; or the "
        "columnar form: the measurements described once (`layout`) and one row of numbers "
        "per snapshot (`values`, optional `sigmas`), answered in columns. All are answered "
        "or none (422 naming each failing snapshot or row).", "BatchIn", "ColumnarBatchIn"),
)
async def estimate_batch(request: Request) -> Response:
    """Estimate many snapshots: P2N2 in one inference, WLS through its batch path."""
    authorize(request)
    entry = feeder_entry(request)
    method = method_query(request)
    settings = request.app.state.settings
    check_json_content_type(request)
    raw = await read_body(request, settings.max_body_bytes)
    # Megabytes of JSON: decode, check and estimate off the event loop.
    return await _pool_run(request, entry.name, method or "", _batch, request, entry, raw,
                           method)


def _auto_wls(request: Request, entry: FeederEntry, measurements: Sequence[Measurement]
              ) -> Callable[[np.ndarray | None], Awaitable[Estimate]]:
    """Where ``auto``'s WLS runs from P2N2's start: a worker process, else the pool."""
    procs = request.app.state.procs

    def run(start: np.ndarray | None) -> Awaitable[Estimate]:
        if procs is not None:
            return _pool_run(request, entry.name, "auto", None, lambda: procs.submit(
                entry.name, entry.feeder, measurements, AUTO_WLS, start))
        return _pool_run(request, entry.name, "auto", policy.auto_wls, entry.feeder,
                         measurements, start, short=True)

    return run


async def _pool_run(request: Request, feeder: str, method: str, fn: Callable[..., T] | None,
                    *args: Any, short: bool = False) -> T:
    """``fn(*args)`` on the app's estimation pool; a full queue is counted and refused.

    With ``fn`` None, ``args[0]`` starts the job elsewhere and gives its future (a worker
    process's estimate), counted against the same bound. ``short``: a single estimate,
    which an ``inline`` pool may run on the event loop (``EstimationPool.run_short``).
    """
    pool = request.app.state.pool
    try:
        if fn is None:
            return await pool.run_started(feeder, args[0])  # type: ignore[no-any-return]
        if short:
            return await pool.run_short(feeder, fn, *args)  # type: ignore[no-any-return]
        return await pool.run(feeder, fn, *args)  # type: ignore[no-any-return]
    except Overloaded:
        request.state.estimate_method = method
        request.app.state.metrics.overloaded.labels(feeder, "queue_full").inc()
        raise


def _batch(request: Request, entry: FeederEntry, raw: bytes, method: str | None) -> Response:
    settings, metrics = request.app.state.settings, request.app.state.metrics
    body = decode_columnar(raw)  # the rows of numbers straight to matrices, where it can
    if body is None:
        body = decode_json(raw)
    if is_columnar(body):
        return _columnar(request, entry, body, method)
    if not isinstance(body, dict) or not isinstance(body.get("snapshots"), list):
        raise ApiError(422, "invalid_request", "body must be an object with a 'snapshots' list "
                       "(or, columnar, a 'layout' and 'values')")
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
    return _run_batch(request, entry, snaps, chosen, metrics)


def _run_batch(request: Request, entry: FeederEntry, snaps: Sequence[Any], method: str,
               metrics: Metrics) -> Response:
    t0 = time.perf_counter()
    batch: list[Sequence[Measurement]] = []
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
    ests = _estimate_all(entry, batch, method, metrics, t0, "snapshots")
    request.app.state.latest.record(entry.name, ests[-1])
    # {"feeder", "estimates", "elapsed_ms"} with each estimate's own bytes spliced in
    head = orjson.dumps({"feeder": entry.name})[:-1] + b',"estimates":['
    tail = b"]," + orjson.dumps({"elapsed_ms": round((time.perf_counter() - t0) * 1e3, 4)})[1:]
    return Response(b"".join((head, b",".join(e.to_json_bytes() for e in ests), tail)),
                    media_type=_JSON)


def _columnar(request: Request, entry: FeederEntry, body: dict[str, Any],
              method: str | None) -> Response:
    """A columnar batch: the layout checked once, the numbers as matrices."""
    settings, metrics = request.app.state.settings, request.app.state.metrics
    t0 = time.perf_counter()
    batch: ColumnarBatch = parse_columnar(entry.parser, body,  # type: ignore[arg-type]
                                          settings.max_batch)
    chosen = pick_method(method, batch.method)
    request.state.estimate_method = chosen
    blocks = batch.blocks()
    _check_layout(entry, blocks[0], chosen)
    ests = _estimate_all(entry, blocks, chosen, metrics, t0, "values")
    request.app.state.latest.record(entry.name, ests[-1])
    return Response(columnar_answer(entry.feeder, ests, (time.perf_counter() - t0) * 1e3),  # type: ignore[arg-type]
                    media_type=_JSON)


def _check_layout(entry: FeederEntry, first: Sequence[Measurement], method: str) -> None:
    """Refuse, once, a layout the method cannot use (rather than once per row)."""
    if entry.model is not None and method != "wls":
        entry.model.check(first, allow_unknown=method == "auto")
    elif method != "p2n2":  # WLS answers alone (p2n2 without a model: the policy refuses)
        from grid.wls import estimator_for

        estimator_for(entry.feeder, first)  # type: ignore[arg-type]


def _estimate_all(entry: FeederEntry, batch: Sequence[Sequence[Measurement]], method: str,
                  metrics: Metrics, t0: float, label: str) -> list[Estimate]:
    try:
        ests = policy.estimate_batch(entry.feeder, entry.model, batch, method,  # type: ignore
                                     label)
    except DsseError as exc:
        metrics.record_failure(entry.name, method, dsse_error_status(exc)[1],
                               time.perf_counter() - t0)
        raise
    metrics.record_estimates(entry.name, method, ests)
    return ests


def _parse(entry: FeederEntry, body: Any, problems: list[str]) -> Sequence[Measurement]:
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
