"""DirectRoutes: the request-only routes answered without the router, as the router would."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from fastapi import FastAPI, Request
from fastapi.testclient import TestClient
from starlette.responses import Response

from service.errors import ApiError
from service.routers.common import DirectRoutes, RequestOnlyRoute

URL = "/v1/feeders/ieee123/estimate"


def _app() -> tuple[FastAPI, list[str], list[str]]:
    """An app whose request-only route records its calls, and what reached the router."""
    seen: list[str] = []
    routed: list[str] = []

    async def endpoint(request: Request) -> Response:
        seen.append(request.path_params["feeder"])
        if request.path_params["feeder"] == "boom":
            raise RuntimeError("a bug")
        if request.path_params["feeder"] == "refused":
            raise ApiError(422, "invalid_request", "no", ["because"])
        return Response(b'{"ok":true}', media_type="application/json")

    async def other(request: Request) -> Response:
        return Response(b"other")

    async def unexpected(request: Request, exc: Exception) -> Response:
        return Response(b'{"error":"internal"}', status_code=500)

    async def api_error(request: Request, exc: Exception) -> Response:
        assert isinstance(exc, ApiError)
        return Response(exc.code.encode(), status_code=exc.status)

    from fastapi import APIRouter

    router = APIRouter(prefix="/v1/feeders/{feeder}", route_class=RequestOnlyRoute)
    router.add_api_route("/estimate", endpoint, methods=["POST"])
    app = FastAPI()
    app.include_router(router)
    app.add_api_route("/other", other, methods=["GET"])
    app.add_exception_handler(Exception, unexpected)
    app.add_exception_handler(ApiError, api_error)

    class Recorder:  # inside DirectRoutes: what it passes on
        def __init__(self, app: Any) -> None:
            self.app = app

        async def __call__(self, scope: Any, receive: Any, send: Any) -> None:
            routed.append(f"{scope['method']} {scope['path']}")
            await self.app(scope, receive, send)

    app.add_middleware(Recorder)
    app.add_middleware(DirectRoutes, routes=router.routes, handlers=app.exception_handlers)
    return app, seen, routed


@pytest.mark.parametrize(("feeder", "status", "body"), [
    ("ieee123", 200, b'{"ok":true}'),
    ("refused", 422, b"invalid_request"),  # the app's handler for ApiError
    ("boom", 500, b'{"error":"internal"}'),  # the catch-all handler, as the router's would
])
def test_matching_posts_go_to_the_endpoint(feeder: str, status: int, body: bytes) -> None:
    app, seen, routed = _app()
    r = TestClient(app, raise_server_exceptions=False).post(f"/v1/feeders/{feeder}/estimate")
    assert (r.status_code, r.content) == (status, body)
    assert seen == [feeder]
    assert routed == []  # never through the router


@pytest.mark.parametrize(("method", "path", "status"), [
    ("GET", URL, 405),  # not a method it serves: the router answers
    ("POST", URL + "/more", 404),
    ("GET", "/other", 200),
])
def test_other_requests_go_on_to_the_app(method: str, path: str, status: int) -> None:
    app, seen, routed = _app()
    r = TestClient(app).request(method, path)
    assert r.status_code == status
    assert seen == []
    assert routed == [f"{method} {path}"]


def test_only_request_only_routes() -> None:
    from fastapi.routing import APIRoute

    with pytest.raises(TypeError, match="RequestOnlyRoute"):
        DirectRoutes(None, [APIRoute("/x", lambda: None)], {})


def test_a_bug_in_the_estimate_route_is_a_500_with_the_request_id(
        make_client: Callable[..., TestClient], standin_models: Path,
        snapshot: Callable[..., dict[str, Any]], monkeypatch: pytest.MonkeyPatch) -> None:
    from service import policy

    async def broken(*args: Any) -> None:
        raise RuntimeError("a bug")

    c = make_client(models_dir=standin_models)
    monkeypatch.setattr(policy, "estimate_p2n2", broken)
    r = c.post(URL, params={"method": "p2n2"}, json=snapshot(),
               headers={"X-Request-ID": "req-42"})
    assert r.status_code == 500
    assert r.json()["error"]["code"] == "internal_error"
    assert "req-42" in r.json()["error"]["message"]
    assert r.headers.get_list("x-request-id") == ["req-42"]


def test_a_bug_in_any_route_is_a_500_with_the_request_id_once(
        make_client: Callable[..., TestClient], standin_models: Path,
        monkeypatch: pytest.MonkeyPatch) -> None:
    from service.registry import Registry

    def broken(self: Registry) -> list[str]:
        raise RuntimeError("a bug")

    c = make_client(models_dir=standin_models)
    monkeypatch.setattr(Registry, "problems", broken)
    r = c.get("/readyz", headers={"X-Request-ID": "req-43"})  # through the router
    assert r.status_code == 500 and r.json()["error"]["code"] == "internal_error"
    assert r.headers.get_list("x-request-id") == ["req-43"]
