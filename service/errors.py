"""One error schema for every 4xx/5xx answer, and the handlers that produce it.

Every failure is answered as ``{"error": {"code", "message", "details": [...]}}``::

    ApiError                 raised by the service itself (400, 401, 404, 413, 415, 422, 503)
    RequestValidationError   FastAPI's own checks of path and query parameters -> 422
    HTTPException            routing (unknown path 404, wrong verb 405)
    DsseError                the core's errors: InvalidMeasurement, NotObservableError,
                             ConvergenceError, ... and the policy's MethodUnavailable,
                             BatchError -> 422 (see STATUS_OF)
    Exception                anything else: a bug -> 500, logged with its request id
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from typing import Any

import orjson
from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.responses import Response

from grid.errors import (
    ConvergenceError,
    DsseError,
    FeederError,
    InvalidMeasurement,
    InvalidScenario,
    ModelError,
    NotObservableError,
)
from service.policy import BatchError, MethodUnavailable

log = logging.getLogger("dsse.service")

# Most specific first: the first isinstance match decides.
STATUS_OF: tuple[tuple[type[DsseError], int, str], ...] = (
    (MethodUnavailable, 422, "method_unavailable"),
    (InvalidMeasurement, 422, "invalid_measurement"),
    (NotObservableError, 422, "not_observable"),
    (ConvergenceError, 422, "not_converged"),
    (InvalidScenario, 422, "invalid_scenario"),
    (ModelError, 422, "model_error"),
    (FeederError, 503, "feeder_unavailable"),
    (DsseError, 422, "estimation_failed"),
)

_HTTP_CODES = {
    400: "bad_request",
    401: "unauthorized",
    403: "forbidden",
    404: "not_found",
    405: "method_not_allowed",
    406: "not_acceptable",
    413: "body_too_large",
    415: "unsupported_media_type",
    422: "invalid_request",
    503: "unavailable",
}


class ApiError(Exception):
    """An error the service answers with a 4xx or 5xx status.

    Attributes:
        status: HTTP status code.
        code: stable machine-readable error code.
        message: one line for people.
        details: one line per problem.
        headers: extra response headers.
    """

    def __init__(self, status: int, code: str, message: str,
                 details: Sequence[str] = (), headers: dict[str, str] | None = None) -> None:
        super().__init__(message)
        self.status = status
        self.code = code
        self.message = message
        self.details = list(details)
        self.headers = headers or {}


def error_body(code: str, message: str, details: Sequence[str] = ()) -> dict[str, Any]:
    """The error document."""
    return {"error": {"code": code, "message": message, "details": list(details)}}


def error_response(status: int, code: str, message: str, details: Sequence[str] = (),
                   headers: dict[str, str] | None = None) -> Response:
    """An error document as a response."""
    return Response(orjson.dumps(error_body(code, message, details)), status_code=status,
                    media_type="application/json", headers=headers)


def dsse_error_status(exc: DsseError) -> tuple[int, str]:
    """HTTP status and code of a core error (a batch's: its snapshots' common code)."""
    if isinstance(exc, BatchError):
        codes = {dsse_error_status(e)[1] for _, e in exc.errors}
        return 422, codes.pop() if len(codes) == 1 else "batch_failed"
    for cls, status, code in STATUS_OF:
        if isinstance(exc, cls):
            return status, code
    return 422, "estimation_failed"  # pragma: no cover - DsseError is the last row


def dsse_error_details(exc: DsseError) -> list[str]:
    """One line per problem of a core error."""
    if isinstance(exc, BatchError):
        return exc.details()
    if isinstance(exc, InvalidMeasurement):
        return list(exc.problems)
    if isinstance(exc, NotObservableError):
        return list(exc.nodes)
    return [str(exc)]


def _respond(request: Request, status: int, code: str, message: str,
             details: Sequence[str] = (), headers: dict[str, str] | None = None) -> Response:
    request.state.error_code = code
    return error_response(status, code, message, details, headers)


async def _api_error(request: Request, exc: Exception) -> Response:
    assert isinstance(exc, ApiError)
    return _respond(request, exc.status, exc.code, exc.message, exc.details, exc.headers)


async def _dsse_error(request: Request, exc: Exception) -> Response:
    assert isinstance(exc, DsseError)
    status, code = dsse_error_status(exc)
    return _respond(request, status, code, str(exc), dsse_error_details(exc))


async def _validation_error(request: Request, exc: Exception) -> Response:
    assert isinstance(exc, RequestValidationError)
    details = []
    for err in exc.errors():
        where = ".".join(str(p) for p in err.get("loc", ()))
        details.append(f"{where}: {err.get('msg', 'invalid')}")
    return _respond(request, 422, "invalid_request", "the request's parameters are invalid",
                    details)


async def _http_error(request: Request, exc: Exception) -> Response:
    assert isinstance(exc, StarletteHTTPException)
    code = _HTTP_CODES.get(exc.status_code, "http_error")
    message = exc.detail if isinstance(exc.detail, str) else code.replace("_", " ")
    return _respond(request, exc.status_code, code, message, headers=dict(exc.headers or {}))


async def _unexpected(request: Request, exc: Exception) -> Response:
    rid = getattr(request.state, "request_id", "-")
    log.error("unhandled error (request %s)", rid, exc_info=exc)
    # the header too: Starlette answers a bug from outside the request-context middleware
    return error_response(500, "internal_error",
                          f"internal error; quote request id {rid} when reporting it",
                          headers={"X-Request-ID": rid} if rid != "-" else None)


def install_handlers(app: FastAPI) -> None:
    """Register the handlers on an app."""
    app.add_exception_handler(ApiError, _api_error)
    app.add_exception_handler(DsseError, _dsse_error)
    app.add_exception_handler(RequestValidationError, _validation_error)
    app.add_exception_handler(StarletteHTTPException, _http_error)
    app.add_exception_handler(Exception, _unexpected)
