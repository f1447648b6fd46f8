"""What the routers share: documented error answers and body checks."""

from __future__ import annotations

from typing import Any

from service.errors import ApiError
from service.policy import METHODS
from service.schemas import ErrorOut

_ERROR_TEXT = {
    400: "The body is not JSON, or a header is malformed.",
    401: "Missing or wrong bearer token (when the server sets DSSE_API_TOKEN).",
    404: "No such feeder.",
    413: "The body is larger than DSSE_MAX_BODY_BYTES.",
    415: "The body is not declared as application/json.",
    422: "The request or its measurements cannot be used (every problem named), or the "
         "snapshot cannot be estimated by the method asked for (e.g. not observable).",
    503: "The feeder (or the service) is not ready.",
}


def error_responses(*codes: int) -> dict[int | str, dict[str, Any]]:
    """OpenAPI ``responses`` entries for these error statuses."""
    return {c: {"model": ErrorOut, "description": _ERROR_TEXT[c]} for c in codes}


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
