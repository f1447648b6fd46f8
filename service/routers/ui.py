"""The operator's page: ``GET /ui/``, its static files, and the two calls it makes.

- ``GET /ui/`` the page (no token needed), ``/ui/static/*`` its script and style;
- ``GET /ui/api/feeders/{feeder}/view`` what the map and the profile draw of a feeder
  (:func:`service.ui.layout.feeder_view`, computed once per feeder);
- ``GET /ui/api/feeders/{feeder}/latest?after=N`` the feeder's latest estimate
  (:mod:`service.latest`) when it is newer than sequence number ``N``, else 204.

The page polls ``latest`` every 250 ms (plain ``fetch``, so it carries the bearer token as
every other call does; an ``EventSource`` cannot send an ``Authorization`` header). The two
calls need the token as ``/v1`` does; they are not part of the API's schema.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import orjson
from fastapi import APIRouter, FastAPI, Query, Request
from fastapi.responses import HTMLResponse, RedirectResponse
from fastapi.staticfiles import StaticFiles
from starlette.concurrency import run_in_threadpool
from starlette.responses import Response

from service.deps import authorize, entry_named
from service.ui.layout import feeder_view

UI_DIR = Path(__file__).resolve().parent.parent / "ui"
POLL_MS = 250

router = APIRouter(include_in_schema=False)


def install(app: FastAPI) -> None:
    """Serve the page, its static files and its calls from ``app``."""
    app.include_router(router)
    app.mount("/ui/static", StaticFiles(directory=UI_DIR / "static"), name="ui-static")


@router.get("/ui")
async def ui_redirect() -> RedirectResponse:
    """``/ui`` is ``/ui/``."""
    return RedirectResponse("/ui/")


@router.get("/ui/", response_class=HTMLResponse)
async def page(request: Request) -> HTMLResponse:
    """The page, with the server's defaults (limits, whether a token is needed)."""
    settings = request.app.state.settings
    config = {"vmin_pu": settings.ui_vmin_pu, "vmax_pu": settings.ui_vmax_pu,
              "token_required": settings.api_token is not None, "poll_ms": POLL_MS}
    html = (UI_DIR / "index.html").read_text()
    blob = orjson.dumps(config).decode().replace("</", "<\\/")
    return HTMLResponse(html.replace("{{CONFIG}}", blob),
                        headers={"Cache-Control": "no-store"})


@router.get("/ui/api/feeders/{feeder}/view")
async def view(request: Request, feeder: str) -> Response:
    """The feeder's drawing: positions, segments, marks, distances from the source."""
    authorize(request)
    entry = entry_named(request, feeder)
    blob = await run_in_threadpool(feeder_view, entry.feeder)  # type: ignore[arg-type]
    return Response(blob, media_type="application/json")


@router.get("/ui/api/feeders/{feeder}/latest")
async def latest(request: Request, feeder: str,
                 after: Annotated[int, Query(ge=0)] = 0) -> Response:
    """The feeder's latest estimate if newer than ``after``; 204 when there is none newer."""
    authorize(request)
    entry = entry_named(request, feeder)
    store = request.app.state.latest
    if store.seq(entry.name) <= after:
        return Response(status_code=204, headers={"Cache-Control": "no-store"})
    item = store.get(entry.name)
    return Response(item.to_json_bytes(), media_type="application/json",
                    headers={"Cache-Control": "no-store"})
