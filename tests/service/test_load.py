"""The service under concurrent load, over real sockets: a uvicorn server in a thread.

Answers do not depend on the load; a full estimation queue is refused with a 503 that
carries ``Retry-After`` and the error schema, and is counted in ``/metrics``.
"""

from __future__ import annotations

import asyncio
import json
import re
import socket
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import httpx
import pytest
import uvicorn

from tests.conftest import ROOT

BODY = (ROOT / "examples" / "snapshot-scenario1.json").read_bytes()
URL = "/v1/feeders/ieee123/estimate"


# where single WLS and auto estimates run: a pool thread, a worker process, the event loop
MODES = {"thread": {"estimate_processes": 0},
         "process": {"estimate_processes": 1},
         "inline": {"estimate_processes": 0, "estimate_inline": True}}


@contextmanager
def live_server(apps: list[Any] | None = None, **settings: Any) -> Iterator[str]:
    """A real uvicorn server of the app in a thread; yields its base URL (the app: ``apps``)."""
    from service.app import create_app
    from service.settings import Settings

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    app = create_app(Settings(log_level="warning", **settings))
    if apps is not None:
        apps.append(app)
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port,
                                           log_level="warning", access_log=False))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + 60
    while not server.started:
        if not thread.is_alive() or time.monotonic() > deadline:
            raise RuntimeError("the test server did not start")
        time.sleep(0.05)
    try:
        yield f"http://127.0.0.1:{port}"
    finally:
        server.should_exit = True
        thread.join(30)


async def _post_many(base: str, n: int, method: str) -> list[httpx.Response]:
    limits = httpx.Limits(max_connections=n, max_keepalive_connections=n)
    async with httpx.AsyncClient(base_url=base, limits=limits, timeout=60) as c:
        return list(await asyncio.gather(*(
            c.post(f"{URL}?method={method}", content=BODY,
                   headers={"content-type": "application/json"}) for _ in range(n))))


def _without_elapsed(raw: bytes) -> dict[str, Any]:
    doc = json.loads(raw)
    assert doc.pop("elapsed_ms") > 0
    return doc


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("method", ["auto", "wls"])
def test_an_answer_is_the_same_alone_and_among_16_concurrent(
        standin_models: Path, method: str, mode: str, monkeypatch: pytest.MonkeyPatch) -> None:
    from service import executor

    monkeypatch.setattr(executor, "INLINE_MAX_S", 1.0)  # every estimate short, whatever the host
    apps: list[Any] = []
    with live_server(apps, models_dir=standin_models, **MODES[mode]) as base:
        (alone,) = asyncio.run(_post_many(base, 1, method))
        crowd = asyncio.run(_post_many(base, 16, method))
        inline_runs = apps[0].state.pool.inline_runs
    assert alone.status_code == 200, alone.text
    assert [r.status_code for r in crowd] == [200] * 16
    expected = _without_elapsed(alone.content)
    assert expected["method_used"] == "wls"  # WLS answered: the pool did run it
    for r in crowd:
        # the answer's bytes, elapsed time aside: orjson writes floats shortest-exact
        assert json.dumps(_without_elapsed(r.content)) == json.dumps(expected)
    # the first, on a thread, timed the feeder's estimates: the crowd ran on the loop
    assert inline_runs == (16 if mode == "inline" else 0)


@pytest.mark.parametrize("mode", MODES)
def test_auto_with_p2n2_on_the_loop_answers_what_the_whole_policy_does(
        real_models: Path, mode: str, monkeypatch: pytest.MonkeyPatch) -> None:
    """A single ``auto`` estimate runs P2N2 on the event loop and WLS where the mode puts
    it (``policy.estimate_auto``); a batch runs the whole policy in one job. Both answer
    alike, to the bit: when the body is new (a list of measurements) and when it repeats
    (a template's block, whose layout a worker process is sent once), for a snapshot both
    estimators answer (``p2n2+wls``) and one only P2N2 can."""
    from service import executor

    monkeypatch.setattr(executor, "INLINE_MAX_S", 1.0)
    scenario3 = (ROOT / "examples" / "snapshot-scenario3.json").read_bytes()
    with live_server(models_dir=real_models, **MODES[mode]) as base, \
            httpx.Client(base_url=base, timeout=60,
                         headers={"content-type": "application/json"}) as c:
        used = []
        for body in (BODY, BODY, BODY, scenario3, scenario3):
            single = c.post(f"{URL}?method=auto", content=body)
            whole = c.post(f"{URL}/batch?method=auto",
                           content=json.dumps({"snapshots": [json.loads(body)]}))
            assert single.status_code == 200 and whole.status_code == 200, single.text
            (expected,) = whole.json()["estimates"]
            expected.pop("elapsed_ms")
            assert json.dumps(_without_elapsed(single.content)) == json.dumps(expected)
            used.append(expected["method_used"])
    assert used[0] == "p2n2+wls" and used[-1] == "p2n2"


@pytest.mark.parametrize("mode", MODES)
def test_a_full_queue_is_refused_with_503_retry_after_and_counted(
        standin_models: Path, mode: str, monkeypatch: pytest.MonkeyPatch) -> None:
    from service import executor

    monkeypatch.setattr(executor, "INLINE_MAX_S", 1.0)
    apps: list[Any] = []
    with live_server(apps, models_dir=standin_models, max_queue=0, estimate_threads=1,
                     **MODES[mode]) as base:
        asyncio.run(_post_many(base, 1, "auto"))  # the feeder's estimates timed once
        for _ in range(5):  # one thread, no queue: of 16 at once, most find it busy
            answers = asyncio.run(_post_many(base, 16, "auto"))
            refused = [r for r in answers if r.status_code == 503]
            if refused:
                break
        ok = [r for r in answers if r.status_code == 200]
        assert refused and ok, [r.status_code for r in answers]
        assert len(ok) + len(refused) == 16
        for r in refused:
            err = r.json()["error"]
            assert err["code"] == "overloaded"
            assert "DSSE_MAX_QUEUE" in err["details"][0]
            assert int(r.headers["retry-after"]) >= 1
        metrics = httpx.get(base + "/metrics").text
        # the probes stay open while the pool is busy
        assert httpx.get(base + "/healthz").status_code == 200
        asyncio.run(_post_many(base, 1, "p2n2"))
        assert (apps[0].state.pool.inline_runs >= len(ok)) is (mode == "inline")
    m = re.search(r'^dsse_overload_rejected_requests_total\{feeder="ieee123",'
                  r'reason="queue_full"\} (\S+)$', metrics, re.M)
    assert m, metrics
    assert float(m[1]) >= len(refused)


def test_p2n2_is_not_queued_behind_the_pool(standin_models: Path) -> None:
    """P2N2 requests run on the event loop: a full pool does not refuse them."""
    with live_server(models_dir=standin_models, max_queue=0, estimate_threads=1) as base:

        async def mixed() -> list[httpx.Response]:
            async with httpx.AsyncClient(base_url=base, timeout=60) as c:
                h = {"content-type": "application/json"}
                return list(await asyncio.gather(
                    *(c.post(f"{URL}?method=wls", content=BODY, headers=h) for _ in range(8)),
                    *(c.post(f"{URL}?method=p2n2", content=BODY, headers=h)
                      for _ in range(8))))

        answers = asyncio.run(mixed())
    assert [r.status_code for r in answers[8:]] == [200] * 8


def test_the_pool_refuses_beyond_its_bound_and_recovers() -> None:
    from service.executor import EstimationPool, Overloaded

    pool = EstimationPool(threads=1, max_queue=1)
    gate = threading.Event()
    first = pool.submit("f", gate.wait, 10)
    second = pool.submit("f", lambda: 2)
    with pytest.raises(Overloaded) as info:
        pool.submit("f", lambda: 3)
    assert info.value.status == 503
    assert info.value.headers["Retry-After"].isdigit()
    assert pool.rejected == 1
    assert pool.waiting == 1
    gate.set()
    assert first.result(10) is True
    assert second.result(10) == 2
    assert pool.submit("f", lambda: 4).result(10) == 4
    assert pool.pending == 0
    pool.shutdown()
    with pytest.raises(ValueError, match="threads"):
        EstimationPool(threads=0)


def test_short_estimates_run_on_the_loop_and_long_ones_on_a_thread() -> None:
    """An inline pool: a feeder not seen yet and one whose estimates are long go to a thread."""
    from service import executor

    pool = executor.EstimationPool(threads=1, max_queue=1, inline=True)
    loop_thread = threading.get_ident()

    def job(seconds: float) -> int:
        end = time.thread_time() + seconds
        while time.thread_time() < end:  # CPU time, which the pool's means count
            pass
        return threading.get_ident()

    async def run() -> list[int]:
        return [await pool.run_short("short", job, 0.0) for _ in range(2)] + [
            await pool.run_short("long", job, 2 * executor.INLINE_MAX_S) for _ in range(2)]

    try:
        first, second, long1, long2 = asyncio.run(run())
        assert first != loop_thread  # not seen yet: a thread, which times it
        assert second == loop_thread
        assert long1 != loop_thread and long2 != loop_thread
        assert pool.inline_runs == 1
        assert pool.pending == 0

        async def crowd() -> list[Any]:  # one runs, one waits, the third is refused
            return list(await asyncio.gather(*(pool.run_short("short", job, 0.0)
                                               for _ in range(3)), return_exceptions=True))

        got = asyncio.run(crowd())
        assert got[:2] == [loop_thread, loop_thread]
        assert isinstance(got[2], executor.Overloaded)
        assert pool.rejected == 1 and pool.pending == 0
    finally:
        pool.shutdown()


def test_estimates_on_the_loop_take_turns_one_a_loop_iteration() -> None:
    """Between two estimates on the loop, what the first left for the loop runs (a probe)."""
    from service import executor

    pool = executor.EstimationPool(threads=1, max_queue=2, inline=True)
    order: list[str] = []

    def job(name: str) -> None:
        order.append(name)
        asyncio.get_running_loop().call_soon(order.append, f"loop after {name}")

    async def run() -> None:
        await pool.run_short("f", order.append, "seen")  # on a thread: the feeder's first
        order.clear()
        await asyncio.gather(*(pool.run_short("f", job, n) for n in ("a", "b", "c")))

    try:
        asyncio.run(run())
    finally:
        pool.shutdown()
    assert order == ["a", "loop after a", "b", "loop after b", "c", "loop after c"]
    assert pool.inline_runs == 3 and pool.pending == 0


def test_worker_processes_answer_and_refuse_as_the_threads_do(standin_models: Path) -> None:
    """WLS and auto in a worker process: the same answers, the same errors."""
    scenario3 = (ROOT / "examples" / "snapshot-scenario3.json").read_bytes()
    bad = json.loads(BODY)
    bad["measurements"] = bad["measurements"][:6]  # PMU voltages only: not observable
    cases = [(m, body) for m in ("auto", "wls")
             for body in (BODY, scenario3, json.dumps(bad).encode())]
    got: dict[int, list[tuple[int, Any]]] = {}
    for processes in (0, 1):
        with live_server(models_dir=standin_models, estimate_processes=processes) as base:
            answers = []
            for method, body in cases:
                r = httpx.post(f"{base}{URL}?method={method}", content=body, timeout=60,
                               headers={"content-type": "application/json"})
                answers.append((r.status_code, _without_elapsed(r.content)
                                if r.status_code == 200 else r.json()))
            got[processes] = answers
    assert got[1] == got[0]
    assert {code for code, _ in got[0]} >= {200, 422}  # answers and refusals both compared


def _estimation_processes() -> list[Any]:
    import multiprocessing

    return [p for p in multiprocessing.active_children() if p.name == "dsse-estimate"]


def test_a_worker_process_that_dies_is_started_afresh(standin_models: Path) -> None:
    """Its jobs fail with a 503 that says so; its successor answers as it did."""
    with live_server(models_dir=standin_models, estimate_processes=1) as base:
        def post() -> httpx.Response:
            return httpx.post(f"{base}{URL}?method=wls", content=BODY, timeout=60,
                              headers={"content-type": "application/json"})

        first = post()
        assert first.status_code == 200, first.text
        (old,) = _estimation_processes()
        old.kill()
        old.join(10)
        codes = []
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            r = post()
            codes.append(r.status_code)
            if r.status_code == 200:
                break
            assert r.status_code == 503, r.text
            assert r.json()["error"]["code"] == "estimator_restarted"
            assert int(r.headers["retry-after"]) >= 1
            time.sleep(0.2)
        assert codes[-1] == 200, codes
        (new,) = _estimation_processes()
        assert new.pid != old.pid
        # the successor was sent the layout afresh: the same answer as the first worker's
        assert json.dumps(_without_elapsed(r.content)) == json.dumps(
            _without_elapsed(first.content))
    assert _estimation_processes() == []  # shut down with the server
