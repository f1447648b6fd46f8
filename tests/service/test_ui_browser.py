"""The operator's page in a real browser: Debian's Chromium, driven by Playwright.

The shipped models served by uvicorn (in a thread of the test's process, so that the
feeders load once) on a free loopback port; the page is loaded,
a snapshot is posted through the API (and uploaded from the page), and what the page
shows is read from its SVG and table and compared with the API's own answer.
"""

from __future__ import annotations

import json
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

from dsse.cmd_screenshot import chromium_path, launch, serve_in_thread, wait_for_estimate
from service.settings import Settings
from tests.conftest import ROOT

SNAPSHOT = ROOT / "examples" / "snapshot-scenario1.json"
PHASES = ("a", "b", "c")


def lowest_by_bus(answer: dict[str, Any]) -> dict[str, float]:
    """Each bus's lowest phase magnitude in the answer."""
    out: dict[str, float] = {}
    for v in answer["voltages"]:
        if v["phase"] in PHASES and v["vm_pu"] is not None:
            out[v["bus"]] = min(out.get(v["bus"], v["vm_pu"]), v["vm_pu"])
    return out


def outside(answer: dict[str, Any], vmin: float, vmax: float) -> list[tuple[str, str, float]]:
    return [(v["bus"], v["phase"], v["vm_pu"]) for v in answer["voltages"]
            if v["phase"] in PHASES and not vmin <= v["vm_pu"] <= vmax]


@pytest.fixture(scope="module")
def playwright() -> Iterator[Any]:
    sync_api = pytest.importorskip("playwright.sync_api")
    if chromium_path() is None:
        pytest.fail("no Chromium at /usr/bin/chromium: `make install` installs it (apt)")
    with sync_api.sync_playwright() as pw:
        yield pw


@pytest.fixture(scope="module")
def browser(playwright: Any) -> Iterator[Any]:
    b = launch(playwright)
    yield b
    b.close()


@pytest.fixture(scope="module")
def server(real_models: Path) -> Iterator[str]:
    with serve_in_thread(Settings(models_dir=real_models)) as (base, _):
        yield base


def open_page(browser: Any, url: str) -> tuple[Any, list[str]]:
    """A page at ``url`` and the list its console errors and page errors go to."""
    page = browser.new_page(viewport={"width": 1400, "height": 900})
    errors: list[str] = []
    page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.goto(url)
    page.wait_for_selector("#map circle.bus")
    return page, errors


def markers(page: Any) -> dict[str, str | None]:
    return page.evaluate("""() => Object.fromEntries(Array.from(
        document.querySelectorAll('#map circle.bus'),
        c => [c.dataset.bus, c.getAttribute('data-vm-pu')]))""")


def table_rows(page: Any) -> list[list[str]]:
    return page.evaluate("""() => Array.from(document.querySelectorAll('#viol-table tbody tr'),
        tr => Array.from(tr.cells, td => td.textContent))""")


def test_page_shows_the_posted_estimate_within_a_second(browser: Any, server: str) -> None:
    page, errors = open_page(browser, f"{server}/ui/?feeder=ieee123")
    feeder = httpx.get(f"{server}/v1/feeders/ieee123").json()
    shown = markers(page)
    assert sorted(shown) == sorted(feeder["buses"])  # every bus, drawn once
    before = page.evaluate("document.body.dataset.seq || ''")

    r = httpx.post(f"{server}/v1/feeders/ieee123/estimate", content=SNAPSHOT.read_bytes(),
                   headers={"Content-Type": "application/json"}, timeout=30)
    answered = time.monotonic()
    assert r.status_code == 200, r.text
    wait_for_estimate(page, before, timeout_ms=5000)
    delay_s = time.monotonic() - answered
    assert delay_s < 1.0, f"the page took {delay_s:.2f} s to show the estimate"

    answer = r.json()
    expected = lowest_by_bus(answer)
    shown = markers(page)
    assert set(shown) == set(expected)
    assert {b: float(v) for b, v in shown.items() if v is not None} == expected

    # the default limits (0.95, 1.05), then limits the answer crosses, set on the page
    assert len(table_rows(page)) == len(outside(answer, 0.95, 1.05))
    page.fill("#vmin", "0.98")
    page.fill("#vmax", "1.02")
    crossing = outside(answer, 0.98, 1.02)
    assert crossing, "the example snapshot should cross 0.98-1.02 p.u. somewhere"
    rows = table_rows(page)
    assert len(rows) == len(crossing)
    assert sorted((b, p, f"{vm:.4f}") for b, p, vm in crossing) == sorted(
        (row[0], row[1], row[2]) for row in rows)
    assert [row[2] for row in rows] == sorted(row[2] for row in rows)  # by vm, ascending
    page.click("#viol-table th button[data-key=vm]")
    rows = table_rows(page)
    assert [row[2] for row in rows] == sorted((row[2] for row in rows), reverse=True)
    ringed = page.evaluate("document.querySelectorAll('#map circle.bus.out').length")
    assert ringed == len({b for b, _, _ in crossing})

    facts = page.evaluate("""() => Object.fromEntries(Array.from(
        document.querySelectorAll('#facts dd'), d => [d.dataset.fact, d.textContent]))""")
    assert facts["method used"] == answer["method_used"]
    assert facts["reason"] == answer["reason"]
    assert answer["model"]["version"] in facts["model version"]

    # hovering a bus shows its phases' numbers
    bus = crossing[0][0]
    page.hover(f'#map circle.bus[data-bus="{bus}"]')
    tip = page.inner_text("#tooltip")
    assert f"Bus {bus}" in tip
    for v in answer["voltages"]:
        if v["bus"] == bus:
            assert f"{v['vm_pu']:.4f}" in tip and f"{v['va_deg']:.2f}" in tip
    assert errors == []
    page.close()


def test_a_snapshot_uploaded_from_the_page(browser: Any, server: str) -> None:
    page, errors = open_page(browser, f"{server}/ui/?feeder=ieee123")
    page.set_input_files("#file", str(SNAPSHOT))
    page.select_option("#method", "p2n2")
    page.click("#post")
    page.wait_for_function("document.querySelector('#facts dd[data-fact=\"method used\"]')"
                           "?.textContent === 'p2n2'", timeout=10_000)
    r = httpx.post(f"{server}/v1/feeders/ieee123/estimate?method=p2n2",
                   content=SNAPSHOT.read_bytes(), headers={"Content-Type": "application/json"})
    expected = lowest_by_bus(r.json())
    assert {b: float(v) for b, v in markers(page).items()} == expected

    # a file that is no snapshot: the server's error, shown, and the page goes on
    page.set_input_files("#file", {"name": "bad.json", "mimeType": "application/json",
                                   "buffer": b'{"measurements": [{"type": "nonsense"}]}'})
    page.click("#post")
    page.wait_for_function("document.querySelector('#notice').classList.contains('error')")
    assert "bad.json: 422" in page.inner_text("#notice")
    errors = [e for e in errors if "422" not in e]  # the browser logs the refused request
    assert errors == []
    page.close()


def test_with_a_token_the_page_asks_for_it(browser: Any, real_models: Path) -> None:
    settings = Settings(models_dir=real_models, api_token="s3cret")
    with serve_in_thread(settings) as (base, _):
        assert httpx.get(f"{base}/ui/").status_code == 200
        assert httpx.get(f"{base}/ui/static/app.js").status_code == 200
        assert httpx.get(f"{base}/ui/api/feeders/ieee123/view").status_code == 401
        page = browser.new_page()
        errors: list[str] = []
        page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
        page.goto(f"{base}/ui/?feeder=ieee123")
        page.wait_for_selector("#token-dialog[open]")
        page.fill("#token-input", "s3cret")
        page.click("#token-ok")
        page.wait_for_selector("#map circle.bus")
        before = page.evaluate("document.body.dataset.seq || ''")
        r = httpx.post(f"{base}/v1/feeders/ieee123/estimate", content=SNAPSHOT.read_bytes(),
                       headers={"Content-Type": "application/json",
                                "Authorization": "Bearer s3cret"}, timeout=30)
        assert r.status_code == 200
        wait_for_estimate(page, before, timeout_ms=5000)
        assert {b: float(v) for b, v in markers(page).items()} == lowest_by_bus(r.json())
        assert errors == []
        page.close()


@pytest.mark.slow
def test_a_feeder_of_5000_buses_renders(browser: Any, real_models: Path,
                                        tmp_path_factory: pytest.TempPathFactory) -> None:
    """Every marker of a feeder as large as IEEE 8500 shows its value.

    The time to the first estimate on screen is printed (``-s``), not asserted: it is a
    figure of a shared machine (the README gives it), not a property of the code.
    """
    from grid.feeder import Feeder
    from service.registry import FeederEntry
    from service.ui.layout import feeder_view
    from tests.service.ui_feeders import synthetic_estimate, write_synthetic_feeder

    folder = tmp_path_factory.mktemp("big") / "synthetic"
    write_synthetic_feeder(folder, n=5000)
    feeder = Feeder.load(folder)
    assert len(feeder.bus_names) == 5000 and 8000 < feeder.n_nodes < 9000
    feeder_view(feeder)  # drawn once per feeder, as the first page's call would
    with serve_in_thread(Settings(models_dir=real_models)) as (base, app):
        # Served for the page's two calls (view, latest). Its snapshot parser (built for
        # posting, and slow for 5,000 buses) is not: this entry borrows ieee123's.
        app.state.registry.entries["synthetic"] = FeederEntry(
            name="synthetic", path=folder, feeder=feeder,
            parser=app.state.registry.entries["ieee123"].parser)
        est = synthetic_estimate(feeder)
        app.state.latest.record("synthetic", est)
        page = browser.new_page(viewport={"width": 1400, "height": 900})
        errors: list[str] = []
        page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
        page.goto(f"{base}/ui/?feeder=synthetic")
        page.wait_for_function("document.body.dataset.renderedMs", timeout=20_000)
        rendered_ms = float(page.evaluate("document.body.dataset.renderedMs"))
        print(f"5,000 buses, {feeder.n_nodes} nodes: rendered in {rendered_ms:.0f} ms")
        answer = json.loads(est.to_json_bytes())
        assert {b: float(v) for b, v in markers(page).items()} == lowest_by_bus(answer)
        assert len(table_rows(page)) == len(outside(answer, 0.95, 1.05))
        assert errors == []
        page.close()
