"""``dsse screenshot``: the operator's page of a feeder, as headless Chromium draws it.

Serves the models (the app under uvicorn, in a thread) on a free loopback port, opens
``/ui/`` in the system's Chromium (driven by Playwright; no browser is downloaded), posts
a snapshot through the API, waits for the page to show its estimate and writes a PNG.
The browser test of the page (tests/service/test_ui_browser.py) starts the server and
the browser with the same helpers.
"""

from __future__ import annotations

import os
import shutil
import socket
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Annotated, Any

import httpx
import typer

from dsse.cli import app, fail, friendly

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
                 "--no-first-run", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync"]


def chromium_path() -> str | None:
    """The system's Chromium, or None where it is not installed."""
    for candidate in (os.environ.get("DSSE_CHROMIUM"), CHROMIUM, shutil.which("chromium")):
        if candidate and Path(candidate).is_file():
            return candidate
    return None


def free_port() -> int:
    """A TCP port free on the loopback interface."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@contextmanager
def serve_in_thread(settings: Any) -> Iterator[tuple[str, Any]]:
    """The app of ``settings`` served by uvicorn in a thread on a free port.

    Yields:
        (its base URL, the app) — the app's state (its latest estimates) is at hand.
    """
    import threading

    import uvicorn

    from service.app import create_app

    app_ = create_app(settings)
    port = free_port()
    server = uvicorn.Server(uvicorn.Config(app_, host="127.0.0.1", port=port,
                                           log_level="warning", access_log=False))
    thread = threading.Thread(target=server.run, name="dsse-ui-server", daemon=True)
    thread.start()
    try:
        deadline = time.monotonic() + 120
        while not server.started:
            if not thread.is_alive() or time.monotonic() > deadline:
                raise RuntimeError("the server did not start")
            time.sleep(0.02)
        yield f"http://127.0.0.1:{port}", app_
    finally:
        server.should_exit = True
        thread.join(15)


def launch(playwright: Any, executable: str | None = None) -> Any:
    """The system's Chromium, headless, launched through Playwright."""
    path = executable or chromium_path()
    if path is None:
        raise RuntimeError(f"no Chromium at {CHROMIUM} (Debian: apt-get install chromium)")
    return playwright.chromium.launch(executable_path=path, args=CHROMIUM_ARGS)


def wait_for_estimate(page: Any, seq_before: str | None = None, timeout_ms: float = 10_000) -> None:
    """Wait until the page shows an estimate newer than ``seq_before``."""
    page.wait_for_function(
        "(before) => document.body.dataset.seq && document.body.dataset.seq !== before "
        "&& document.querySelector('#map circle.bus[data-vm-pu]')",
        arg=seq_before or "", timeout=timeout_ms)


@app.command()
@friendly
def screenshot(
    out: Annotated[Path, typer.Option(help="PNG to write.")] = Path("docs/ui-ieee123.png"),
    models: Annotated[Path, typer.Option(help="Models folder to serve.")] = Path("models"),
    feeder: Annotated[str, typer.Option(help="Feeder to show.")] = "ieee123",
    snapshot: Annotated[Path, typer.Option(help="Snapshot to post.")] = Path(
        "examples/snapshot-scenario1.json"),
    method: Annotated[str, typer.Option(help="auto, p2n2 or wls.")] = "auto",
    width: Annotated[int, typer.Option(help="Viewport width (CSS px).")] = 1440,
    height: Annotated[int, typer.Option(help="Viewport height (CSS px).")] = 900,
    hover: Annotated[str | None, typer.Option(
        help="Bus whose tooltip to show (default: the one farthest from 1 p.u.).")] = None,
    vmin: Annotated[float | None, typer.Option(
        help="Lower limit shown (p.u.; default: the server's, DSSE_UI_VMIN_PU).")] = None,
    vmax: Annotated[float | None, typer.Option(
        help="Upper limit shown (p.u.; default: the server's, DSSE_UI_VMAX_PU).")] = None,
) -> None:
    """Serve the models, post a snapshot, and write a PNG of the operator's page."""
    try:
        from playwright.sync_api import sync_playwright
    except ModuleNotFoundError:
        fail("dsse screenshot needs Playwright for Python (pip install playwright)")
        return
    if not snapshot.is_file():
        fail(f"no snapshot at {snapshot}")
    if not (models / feeder).is_dir():
        fail(f"no feeder folder {models / feeder}")
    if chromium_path() is None:
        fail(f"no Chromium at {CHROMIUM} (Debian: apt-get install chromium)")
    from service.settings import Settings

    body = snapshot.read_bytes()
    settings = Settings(models_dir=models, log_level="warning", api_token=None)
    with serve_in_thread(settings) as (base, _), sync_playwright() as pw:
        browser = launch(pw)
        try:
            page = browser.new_page(viewport={"width": width, "height": height},
                                    device_scale_factor=1)
            limits = "".join(f"&{k}={v}" for k, v in (("vmin", vmin), ("vmax", vmax))
                             if v is not None)
            page.goto(f"{base}/ui/?feeder={feeder}{limits}")
            page.wait_for_selector("#map circle.bus")
            r = httpx.post(f"{base}/v1/feeders/{feeder}/estimate", params={"method": method},
                           content=body, headers={"Content-Type": "application/json"},
                           timeout=60)
            if r.status_code != 200:
                fail(f"the estimate failed: {r.status_code} {r.text[:500]}")
            wait_for_estimate(page)
            bus = hover or _farthest_bus(r.json())
            if bus is not None:
                page.fill("#bus-search", bus)
                page.press("#bus-search", "Enter")
                page.evaluate("document.activeElement.blur()")
            out.parent.mkdir(parents=True, exist_ok=True)
            page.screenshot(path=str(out), full_page=True)
        finally:
            browser.close()
    typer.echo(f"wrote {out}")


def _farthest_bus(answer: dict[str, Any]) -> str | None:
    volts = [v for v in answer.get("voltages", []) if v.get("vm_pu") is not None]
    return max(volts, key=lambda v: abs(v["vm_pu"] - 1.0))["bus"] if volts else None
