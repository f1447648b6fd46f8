"""What the routers share: documented error answers, body checks, the request-only route.

:class:`RequestOnlyRoute` routes (the estimate routes) skip FastAPI's dependency solving,
and :class:`DirectRoutes` serves them without the router.
"""

from __future__ import annotations

import inspect
from collections.abc import Callable, Coroutine, Mapping, Sequence
from typing import Annotated, Any

from fastapi import Query, Request
from fastapi.routing import APIRoute
from starlette.responses import Response
from starlette.routing import Match
from starlette.types import Receive, Scope, Send

from service.errors import ApiError
from service.policy import METHODS
from service.schemas import ErrorOut, MethodName

_ERROR_TEXT = {
    400: "The body is not JSON, or a header is malformed.",
    401: "Missing or wrong bearer token (when the server sets DSSE_API_TOKEN).",
    404: "No such feeder.",
    413: "The body is larger than DSSE_MAX_BODY_BYTES.",
    415: "The body is not declared as application/json.",
    422: "The request or its measurements cannot be used (every problem named), or the "
         "snapshot cannot be estimated by the method asked for (e.g. not observable).",
    503: "The feeder (or the service) is not ready (code feeder_unavailable), or the "
         "service is at capacity (code overloaded: the estimation queue, DSSE_MAX_QUEUE, is "
         "full; send again after Retry-After seconds).",
}
_HEADERS = {503: {"Retry-After": {
    "description": "With code overloaded: seconds to wait before sending again.",
    "schema": {"type": "integer", "minimum": 1}}}}


def error_responses(*codes: int) -> dict[int | str, dict[str, Any]]:
    """OpenAPI ``responses`` entries for these error statuses."""
    out: dict[int | str, dict[str, Any]] = {}
    for c in codes:
        out[c] = {"model": ErrorOut, "description": _ERROR_TEXT[c]}
        if c in _HEADERS:
            out[c]["headers"] = _HEADERS[c]
    return out


def json_body(schema_name: str, description: str) -> dict[str, Any]:
    """``openapi_extra`` declaring a JSON request body by component name."""
    return {"requestBody": {"required": True, "description": description, "content": {
        "application/json": {"schema": {"$ref": f"#/components/schemas/{schema_name}"}}}}}


SNAPSHOT_KEYS = frozenset({"measurements", "method", "feeder", "scenario", "index", "truth"})


def snapshot_header(body: Any, feeder: str, where: str = "") -> tuple[str | None, list[str]]:
    """Check a snapshot's fields other than its measurements.

    Returns:
        (the method it names or None, problems).
    """
    if not isinstance(body, dict):
        return None, [f"{where}body must be a JSON object with a 'measurements' list"]
    problems: list[str] = []
    for key in body:
        if key not in SNAPSHOT_KEYS:
            problems.append(f"{where}unknown field {key!r}; a snapshot has "
                            f"{', '.join(sorted(SNAPSHOT_KEYS))}")
    method = body.get("method")
    if method is not None and method not in METHODS:
        problems.append(f"{where}method must be one of {', '.join(METHODS)}, got {method!r}")
        method = None
    named = body.get("feeder")
    if named is not None and named != feeder:
        problems.append(f"{where}the snapshot is for feeder {named!r} but was posted to {feeder!r}")
    for key in ("scenario",):
        if body.get(key) is not None and not isinstance(body[key], str):
            problems.append(f"{where}{key!r} must be a string")
    index = body.get("index")
    if index is not None and (isinstance(index, bool) or not isinstance(index, int | float)
                              or not float(index).is_integer()):
        problems.append(f"{where}'index' must be an integer")
    if body.get("truth") is not None and not isinstance(body["truth"], dict):
        problems.append(f"{where}'truth' must be an object")
    return method, problems


def pick_method(query: str | None, body: str | None, where: str = "") -> str:
    """The method asked for: the query's or the body's (they must agree); default auto.

    Raises:
        ApiError: 422 when they disagree.
    """
    if query is not None and body is not None and query != body:
        raise ApiError(422, "invalid_request", f"{where}method is {body!r} in the body but "
                       f"{query!r} in the query", [f"{where}method: {body!r} vs {query!r}"])
    return query or body or "auto"


MethodQuery = Annotated[MethodName | None, Query(
    description="Estimator: auto (P2N2, then WLS where observable), p2n2 or wls. When the "
    "body names one too, they must agree.")]


_PLAIN_QUERIES = {f"method={m}".encode(): m for m in METHODS}


def method_query(request: Request) -> str | None:
    """The ``method`` query parameter, checked as :data:`MethodQuery` declares it.

    Raises:
        ApiError: 422 for a value that is not a method, as FastAPI's own check words it.
    """
    query: bytes = request.scope["query_string"]
    if not query:
        return None
    method = _PLAIN_QUERIES.get(query)  # "method=p2n2" as clients send it: no parsing
    if method is None:
        method = request.query_params.get("method")
    if method is not None and method not in METHODS:
        allowed = ", ".join(repr(m) for m in METHODS[:-1]) + f" or {METHODS[-1]!r}"
        raise ApiError(422, "invalid_request", "the request's parameters are invalid",
                       [f"query.method: Input should be {allowed}"])
    return method


class RequestOnlyRoute(APIRoute):
    """A route documented from its declaration, whose endpoint takes the request alone.

    The OpenAPI schema comes from the route's declaration as for any route: its (and its
    router's) dependencies give the path and query parameters and the bearer scheme.
    At run time, though, FastAPI's dependency solving (some 50 µs a request, a large
    share of a P2N2 estimate) is skipped: the endpoint is called with the request and
    must itself run the plain-function form of each declared check
    (:func:`service.deps.authorize`, :func:`service.deps.feeder_entry`,
    :func:`method_query`). Endpoints that declare anything besides the request are
    refused when the route is built.
    """

    def get_route_handler(self) -> Callable[[Request], Coroutine[Any, Any, Response]]:
        """The endpoint itself: ``endpoint(request) -> Response``."""
        params = list(inspect.signature(self.endpoint).parameters)
        if params != ["request"] or not inspect.iscoroutinefunction(self.endpoint):
            raise TypeError(f"{self.endpoint.__name__}: a RequestOnlyRoute endpoint is "
                            "'async def f(request: Request) -> Response'")
        return self.endpoint  # type: ignore[return-value]


class DirectRoutes:
    """ASGI middleware that serves :class:`RequestOnlyRoute` routes without the router.

    A request that one of ``routes`` matches (path and method) goes straight to its
    endpoint, as FastAPI's request-response wrapper would call it, and an exception it
    raises is answered by the app's handler for it, found as Starlette finds it (the
    first class of the exception's MRO with a handler). What it skips is the walk
    through the router and the exception middlewares, a tenth of a P2N2 request. Every
    other request goes on to the app. Put it inside the request-context middleware, so
    request ids, access logs and latency cover these routes as any other.

    Args:
        app: the rest of the app.
        routes: the routes to serve directly (``RequestOnlyRoute`` s).
        handlers: the app's exception handlers, by exception class.
    """

    def __init__(self, app: Any, routes: Sequence[APIRoute],
                 handlers: Mapping[Any, Callable[[Request, Exception], Any]]) -> None:
        if any(not isinstance(r, RequestOnlyRoute) for r in routes):
            raise TypeError("DirectRoutes serves RequestOnlyRoute routes only")
        self.app = app
        self.routes = tuple(routes)
        self.methods = frozenset(m for r in routes for m in r.methods)
        self.handlers = handlers

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        """Handle one ASGI call."""
        if scope["type"] == "http" and scope["method"] in self.methods:
            for route in self.routes:
                match, child = route.matches(scope)
                if match is Match.FULL:
                    scope.update(child)
                    await self._serve(route, scope, receive, send)
                    return
        await self.app(scope, receive, send)

    async def _serve(self, route: APIRoute, scope: Scope, receive: Receive, send: Send) -> None:
        request = Request(scope, receive, send)
        try:
            response = await route.endpoint(request)
        except Exception as exc:
            handler = self._handler(exc)
            if handler is None:
                raise
            response = await handler(request, exc)
        await response(scope, receive, send)

    def _handler(self, exc: Exception) -> Callable[[Request, Exception], Any] | None:
        for cls in type(exc).__mro__:
            if cls in self.handlers:
                return self.handlers[cls]
        return None
