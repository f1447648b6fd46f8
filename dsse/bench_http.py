"""``dsse bench --only http`` and ``--only soak``: the service over real HTTP on loopback.

A real server (``dsse serve``: uvicorn, one worker, in a subprocess on a free loopback
port, logging as in production) and a real load generator: ``wrk`` where it is installed
(a C client that is not the bottleneck on a small machine), else an async httpx client.
Both bounded in time and count. Every figure is measured in the same run as its baseline:
``http_echo_rps`` is a bare route of the same app that reads and decodes the same body and
answers as many bytes as an estimate, so ``http_p2n2_vs_echo`` is what estimation costs
over HTTP and JSON alone.

Figures (group ``http``)::

    http_p2n2_rps, http_p2n2_p50_ms, http_p2n2_p99_ms   P2N2, 8 concurrent connections
    http_echo_rps, http_p2n2_vs_echo                    the bare route, and the ratio
                                                        (medians of alternating rounds)
    http_bare_echo_rps, http_p2n2_vs_bare_echo          a bare FastAPI + orjson echo app in
                                                        a process of its own, no middleware
                                                        (dsse.bench_echo), same request and
                                                        answer sizes, in the same rounds
    http_p2n2_vs_bare_echo_rounds                       the ratio of each round's P2N2 rate
                                                        to the bare echo's round after it:
                                                        how far the host moves it in a run
    p2n2_request_ms                                     where a P2N2 request's time goes,
                                                        timed in-process step by step (ms)
    http_p2n2_mean_batch                                snapshots per inference the
                                                        server's batcher ran (/metrics)
    http_wls_p50_ms, http_auto_p50_ms                   one connection, one request after
                                                        another (wrk for 3 s where installed)
    http_batch_1000_ms                                  1,000 P2N2 snapshots in one request,
                                                        columnar (layout once, rows of values):
                                                        the median of wrk posting them on one
                                                        connection for 4 s where installed
    http_batch_1000_httpx_ms                            the same from httpx (the median of 6,
                                                        the Python client's own time included)
    http_batch_1000_json_ms                             the same as 1,000 snapshot objects

Group ``soak`` (opt-in): 100,000 P2N2 requests; errors, and the server's RSS at the start
(after warm-up) and the end.
"""

from __future__ import annotations

import asyncio
import json
import os
import re
import shutil
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Collection, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import numpy as np

from dsse.bench import bench

CONNECTIONS = 8
ROUNDS = 5  # P2N2 and the echoes alternate, so all see the same share of a noisy machine;
# a round in which the host favours one app moves a median of five less than one of three
ROUND_S = 4.0
WARMUP_S = 2.0
SOAK_REQUESTS = 100_000
BATCH = 1000
BATCH_ROUND_S = 4.0  # wrk posting the batch of 1,000 back to back: some 50 of them
SEQUENTIAL_S = 3.0  # wrk posting WLS and auto requests one after another: some 400
FEEDER = "ieee123"

_WRK_SCRIPT = """
wrk.method = "POST"
wrk.headers["Content-Type"] = "application/json"
local f = assert(io.open(os.getenv("DSSE_BENCH_BODY"), "rb"))
wrk.body = f:read("*a")
f:close()
"""


@dataclass
class Load:
    """What one load run measured."""

    requests: int
    errors: int
    rps: float
    p50_ms: float
    p99_ms: float
    generator: str
    non2xx: int = 0  # of the errors, answers other than 2xx/3xx (the rest: socket errors)


# --- the server ------------------------------------------------------------------------------


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _models_for(model_dir: Path, tmp: Path) -> tuple[Path, str]:
    """A models folder serving only this feeder, and which model it holds."""
    root = tmp / "models"
    dst = root / model_dir.name
    dst.mkdir(parents=True)
    shutil.copy(model_dir / "feeder.json", dst / "feeder.json")
    if (model_dir / "p2n2.onnx").is_file() and (model_dir / "manifest.json").is_file():
        for name in ("p2n2.onnx", "manifest.json"):
            shutil.copy(model_dir / name, dst / name)
        return root, "trained"
    from service.standin import write_standin_model

    write_standin_model(dst)
    return root, "stand-in (no trained model in the folder)"


@contextmanager
def serve(models: Path, log: Path, workers: int = 1, cpus: Collection[int] | None = None,
          **settings: str) -> Iterator[tuple[str, int]]:
    """``dsse serve`` in a subprocess; yields (base URL, server pid).

    Args:
        models: the models folder.
        log: file for the server's output.
        workers: worker processes (``--workers``).
        cpus: the CPUs the server (every thread and process it starts) may run on, as
            a container given those CPUs exclusively is held; None: any.
        settings: ``DSSE_*`` variables, by lower-case name without the prefix.
    """
    port = _free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith("DSSE_")}
    env.update(DSSE_ECHO_ENDPOINT="true", DSSE_MAX_BATCH=str(BATCH))
    env.update({f"DSSE_{k.upper()}": v for k, v in settings.items()})
    cmd = [sys.executable, "-c", "from dsse.cli import main; main()", "serve",
           "--models", str(models), "--host", "127.0.0.1", "--port", str(port),
           "--workers", str(workers)]
    with log.open("wb") as out:
        pin = None if cpus is None else (lambda: os.sched_setaffinity(0, set(cpus)))
        proc = subprocess.Popen(cmd, env=env, stdout=out, stderr=subprocess.STDOUT,
                                preexec_fn=pin)
    base = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 300
        while True:
            if proc.poll() is not None:
                raise RuntimeError(f"the server exited with {proc.returncode}; see {log}")
            try:  # every worker listening on its own socket, and ready
                if (listeners(port) >= workers
                        and httpx.get(base + "/readyz", timeout=1).status_code == 200):
                    break
            except httpx.HTTPError:
                pass
            if time.monotonic() > deadline:
                raise RuntimeError(f"the server did not get ready; see {log}")
            time.sleep(0.2)
        yield base, proc.pid
    finally:
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def listeners(port: int) -> int:
    """TCP sockets listening on a loopback port (Linux /proc/net/tcp)."""
    want = f":{port:04X}"
    n = 0
    for line in Path("/proc/net/tcp").read_text().splitlines()[1:]:
        local, state = line.split()[1], line.split()[3]
        n += local.endswith(want) and state == "0A"
    return n


def worker_pids(pid: int) -> list[int]:
    """The server's worker processes: itself, or its children that listen (uvicorn's)."""
    children = [int(c) for t in Path(f"/proc/{pid}/task").iterdir()
                for c in (t / "children").read_text().split()]
    # the supervisor's children include multiprocessing's resource tracker
    workers = [c for c in children if "multiprocessing.resource_tracker" not in
               Path(f"/proc/{c}/cmdline").read_bytes().decode(errors="replace")]
    return workers or [pid]


def cpu_s(pid: int, children: bool = False) -> float:
    """User + system CPU seconds of a process; with ``children``, its children's too.

    A ``dsse serve`` worker's children are its estimation processes.
    """
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    own = (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    if not children:
        return own
    kids = [int(c) for t in Path(f"/proc/{pid}/task").iterdir()
            for c in (t / "children").read_text().split()]
    return own + sum(cpu_s(c) for c in kids if Path(f"/proc/{c}").exists())


@contextmanager
def serve_bare_echo(log: Path) -> Iterator[str]:
    """The bare echo app (:mod:`dsse.bench_echo`) under uvicorn in a subprocess; its URL."""
    port = _free_port()
    cmd = [sys.executable, "-m", "uvicorn", "dsse.bench_echo:app", "--host", "127.0.0.1",
           "--port", str(port), "--log-level", "warning", "--no-access-log"]
    with log.open("wb") as out:
        proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT)
    base = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 60
        while True:
            if proc.poll() is not None:
                raise RuntimeError(f"the bare echo app exited with {proc.returncode}; see {log}")
            try:
                httpx.post(base + "/echo", content=b"{}", timeout=1).raise_for_status()
                break
            except httpx.HTTPError:
                pass
            if time.monotonic() > deadline:
                raise RuntimeError(f"the bare echo app did not start; see {log}")
            time.sleep(0.2)
        yield base
    finally:
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def rss_mib(pid: int) -> float:
    """Resident set size of a process (Linux /proc)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise RuntimeError(f"no VmRSS for process {pid}")


# --- load generators -----------------------------------------------------------------------


def _wrk_ms(text: str) -> float:
    m = re.match(r"([\d.]+)(us|ms|s)$", text)
    if not m:
        raise ValueError(f"wrk latency {text!r}")
    return float(m[1]) * {"us": 1e-3, "ms": 1.0, "s": 1e3}[m[2]]


def load_wrk(url: str, body: Path, duration_s: float, connections: int = CONNECTIONS) -> Load:
    """Drive ``url`` with wrk (one thread, ``connections`` connections) for a duration."""
    script = body.with_suffix(".lua")
    script.write_text(_WRK_SCRIPT)
    env = {**os.environ, "DSSE_BENCH_BODY": str(body)}
    cmd = ["wrk", "-t1", f"-c{connections}", f"-d{max(1, round(duration_s))}s", "--latency",
           "-s", str(script), url]
    out = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True).stdout
    lat = dict(re.findall(r"^\s+(50|99)\.000%\s+(\S+)", out, re.M) or
               re.findall(r"^\s+(50|99)%\s+(\S+)", out, re.M))
    n = int(re.search(r"(\d+) requests in", out)[1])  # type: ignore[index]
    bad = re.search(r"Non-2xx or 3xx responses: (\d+)", out)
    sock = re.search(r"Socket errors: connect (\d+), read (\d+), write (\d+), timeout (\d+)", out)
    errors = (int(bad[1]) if bad else 0) + (sum(int(x) for x in sock.groups()) if sock else 0)
    rps = float(re.search(r"Requests/sec:\s+([\d.]+)", out)[1])  # type: ignore[index]
    return Load(n, errors, rps, _wrk_ms(lat["50"]), _wrk_ms(lat["99"]), "wrk",
                int(bad[1]) if bad else 0)


def load_httpx(url: str, body: bytes, duration_s: float, limit: int = 0) -> Load:
    """Drive ``url`` with CONNECTIONS async httpx workers, bounded by time and count."""

    async def run() -> tuple[list[float], int, float]:
        lat: list[float] = []
        errors = 0
        sent = 0
        stop_at = time.perf_counter() + duration_s
        limits = httpx.Limits(max_connections=CONNECTIONS, max_keepalive_connections=CONNECTIONS)
        headers = {"content-type": "application/json"}
        async with httpx.AsyncClient(limits=limits, timeout=30) as client:

            async def worker() -> None:
                nonlocal errors, sent
                while time.perf_counter() < stop_at and (not limit or sent < limit):
                    sent += 1
                    t0 = time.perf_counter()
                    try:
                        r = await client.post(url, content=body, headers=headers)
                        ok = r.status_code == 200
                    except httpx.HTTPError:
                        ok = False
                    lat.append(time.perf_counter() - t0)
                    errors += not ok

            t0 = time.perf_counter()
            await asyncio.gather(*(worker() for _ in range(CONNECTIONS)))
            return lat, errors, time.perf_counter() - t0

    lat, errors, wall = asyncio.run(run())
    q = statistics.quantiles(lat, n=100)
    return Load(len(lat), errors, len(lat) / wall, q[49] * 1e3, q[98] * 1e3, "httpx")


def load(url: str, body_path: Path, duration_s: float, limit: int = 0) -> Load:
    """Drive ``url`` with wrk where installed (bounded in time), else httpx (time, count)."""
    if shutil.which("wrk"):
        return load_wrk(url, body_path, duration_s)
    return load_httpx(url, body_path.read_bytes(), duration_s, limit)


def _median_load(runs: list[Load]) -> Load:
    """Requests and errors summed over rounds; rates and latencies their medians."""
    return Load(sum(r.requests for r in runs), sum(r.errors for r in runs),
                statistics.median(r.rps for r in runs), statistics.median(r.p50_ms for r in runs),
                statistics.median(r.p99_ms for r in runs), runs[0].generator)


def sequential_p50_ms(url: str, body_path: Path, n: int) -> tuple[float | None, str]:
    """Median latency of requests one after another on one connection, and the reason.

    wrk (where installed) posts them for ``SEQUENTIAL_S``; else httpx posts ``n``. The
    latency is None, with the error, if a request fails.
    """
    body = body_path.read_bytes()
    with httpx.Client(timeout=60, headers={"content-type": "application/json"}) as c:
        r = c.post(url, content=body)
        if r.status_code != 200:
            return None, f"{r.status_code}: {r.json()['error']['message'][:160]}"
        reason = r.json()["reason"]
    if shutil.which("wrk"):
        run = load_wrk(url, body_path, SEQUENTIAL_S, connections=1)
        if run.errors:
            return None, f"{run.errors} of {run.requests} requests failed"
        return run.p50_ms, reason
    try:
        times, _ = _post_times(url, body, n, warmup=3)
    except httpx.HTTPStatusError as exc:
        return None, f"{exc.response.status_code}: a later request failed"
    return statistics.median(times) * 1e3, reason


def _post_times(url: str, body: bytes, n: int, warmup: int = 1
                ) -> tuple[list[float], list[float]]:
    """Wall times (s) and the server's elapsed_ms of n POSTs on one connection.

    ``warmup`` POSTs go first and are not counted.

    Raises:
        httpx.HTTPStatusError: a POST was not answered with 200.
    """
    times, server_ms = [], []
    with httpx.Client(timeout=120, headers={"content-type": "application/json"}) as c:
        for k in range(n + warmup):
            t0 = time.perf_counter()
            r = c.post(url, content=body)
            dt = time.perf_counter() - t0
            r.raise_for_status()
            if k >= warmup:
                times.append(dt)
                server_ms.append(r.json()["elapsed_ms"])
    return times, server_ms


# --- the figures ---------------------------------------------------------------------------


def _snapshots(model_dir: Path, count: int) -> list[dict[str, Any]]:
    """Scenario-1 snapshots of one step (index 4242), each with its own noise."""
    from grid.measurements import load_scenario, make_plan
    from training.snapshots import snapshot_from_truth, step_truth

    feeder, truth = step_truth(model_dir, 4242)
    plan = make_plan(feeder, load_scenario("1"))
    return [snapshot_from_truth(plan, truth, 0, 4242, seed, False, False)
            for seed in range(count)]


def _compact(doc: Any) -> bytes:
    return json.dumps(doc, separators=(",", ":")).encode()


def columnar(snaps: list[dict[str, Any]], method: str | None = None,
             with_sigmas: bool = True) -> dict[str, Any]:
    """The columnar batch of snapshots that share one layout (the first one's).

    Channel values become rows, and their sigmas too (``with_sigmas``; else the layout
    keeps none and the service takes its defaults). A zero injection's ``sigma_i_pu``
    stays in the layout (it must then be the same in every snapshot).
    """
    from grid.measurements import CHANNELS

    channel_sigmas = {k: tuple(f"sigma_{c}" for c in v) for k, v in CHANNELS.items()}
    first = snaps[0]["measurements"]
    numbers = {k for m in first for k in CHANNELS[m["type"]] + channel_sigmas[m["type"]]}
    layout = [{k: v for k, v in m.items() if k not in numbers} for m in first]
    ids = [m["id"] for m in first]

    def rows(keys: dict[str, tuple[str, ...]]) -> list[list[float]]:
        out = []
        for snap in snaps:
            ms = snap["measurements"]
            if [m["id"] for m in ms] != ids:
                raise ValueError("the snapshots do not share one layout")
            out.append([m[k] for m in ms for k in keys[m["type"]]])
        return out

    doc: dict[str, Any] = {"layout": layout, "values": rows(CHANNELS)}
    if with_sigmas:
        doc["sigmas"] = rows(channel_sigmas)
    if method is not None:
        doc["method"] = method
    return doc


def _mean_batch(metrics_text: str) -> float | None:
    """Rows per P2N2 inference of the estimate route, from the server's ``/metrics``."""
    found = {}
    for name in ("dsse_p2n2_batched_inferences_total", "dsse_p2n2_batched_rows_total"):
        m = re.search(rf'^{name}{{feeder="{FEEDER}"}} (\S+)$', metrics_text, re.MULTILINE)
        found[name] = float(m.group(1)) if m else 0.0
    calls = found["dsse_p2n2_batched_inferences_total"]
    return round(found["dsse_p2n2_batched_rows_total"] / calls, 2) if calls else None


def request_breakdown_ms(models: Path, raw: bytes, repeats: int = 400) -> dict[str, float]:
    """Median ms of each step of a P2N2 estimate request, timed in this process.

    The steps the estimate route runs for ``method=p2n2`` beyond receiving the body, as
    it runs them for a body it has not seen: decode (orjson), the snapshot's header
    fields, parse and validate the measurements; and, for a body that repeats a known
    one with other numbers, ``template_read`` instead of those three
    (:mod:`service.templates`). Then the model's check, feature building (encode), the
    ONNX inference of one row and, per row, of the 8 rows of 8 concurrent requests the
    batcher stacks, building the estimate with its sigmas and the out-of-range guard,
    and the answer's JSON. ``sum`` is the steps of a known body, the inference batched.
    """
    import orjson

    from grid.util import median_ms
    from service.registry import Registry
    from service.routers.common import snapshot_header

    entry = Registry.load(models, 10_000).entries[FEEDER]
    model, parser = entry.model, entry.parser
    assert model is not None and parser is not None
    body = orjson.loads(raw)
    named, _ = snapshot_header(body, FEEDER)
    ms = parser.parse(body)
    for _ in range(2):  # a recurring body is kept as a template
        entry.templates.learn(raw, body, named, ms)
    if entry.templates.read(raw) is None:
        raise RuntimeError("the bench's snapshot body was not kept as a template")
    prep = model._prepare([ms])
    vm, va = model._run(prep.x)
    x8 = np.repeat(prep.x, 8, axis=0)
    (est,) = model._finish(prep, vm, va)
    steps: dict[str, Any] = {
        "decode_json": lambda: orjson.loads(raw),
        "snapshot_header": lambda: snapshot_header(body, FEEDER),
        "parse_validate": lambda: parser.parse(body),
        "template_read": lambda: entry.templates.read(raw),
        "model_check": lambda: model.check(ms, allow_unknown=False),
        "encode_features": lambda: model._prepare([ms]),
        "onnx_inference": lambda: model._run(prep.x),
        "onnx_inference_per_row_of_8": lambda: model._run(x8),
        "build_estimate": lambda: model._finish(model._prepare([ms]), vm, va),
        "answer_json": lambda: est.to_json_bytes(),
    }
    out = {k: median_ms(fn, repeats, warmup=20) for k, fn in steps.items()}
    out["onnx_inference_per_row_of_8"] /= 8
    out["build_estimate"] -= out["encode_features"]
    known = ("template_read", "model_check", "encode_features", "onnx_inference_per_row_of_8",
             "build_estimate", "answer_json")
    out["sum"] = sum(out[k] for k in known)
    return {k: round(v, 4) for k, v in out.items()}


@bench("http")
def bench_http(model_dir: Path) -> dict[str, Any]:
    """The service's figures over HTTP (see the module docstring)."""
    model_dir = Path(model_dir)
    tmp = Path(tempfile.mkdtemp(prefix="dsse-bench-http-"))
    try:
        models, which = _models_for(model_dir, tmp)
        snaps = _snapshots(model_dir, BATCH)
        body = tmp / "snapshot.json"
        body.write_bytes(_compact(snaps[0]))
        out: dict[str, Any] = {"http_model": which, "http_connections": CONNECTIONS}
        with serve(models, tmp / "server.log") as (base, _pid), \
                serve_bare_echo(tmp / "bare.log") as bare_base:
            est = f"{base}/v1/feeders/{FEEDER}/estimate"
            answer = httpx.post(est + "?method=p2n2", content=body.read_bytes(),
                                headers={"content-type": "application/json"})
            answer.raise_for_status()
            echo_url = f"{base}/echo?bytes={len(answer.content)}"
            bare_url = f"{bare_base}/echo?bytes={len(answer.content)}"
            load(est + "?method=p2n2", body, WARMUP_S)
            load(echo_url, body, WARMUP_S)
            load(bare_url, body, WARMUP_S)
            p2n2_runs, echo_runs, bare_runs = [], [], []
            for _ in range(ROUNDS):
                p2n2_runs.append(load(est + "?method=p2n2", body, ROUND_S))
                echo_runs.append(load(echo_url, body, ROUND_S))
                bare_runs.append(load(bare_url, body, ROUND_S))
            p2n2, echo = _median_load(p2n2_runs), _median_load(echo_runs)
            bare = _median_load(bare_runs)
            mean_batch = _mean_batch(httpx.get(base + "/metrics").text)
            wls_ms, wls_reason = sequential_p50_ms(est + "?method=wls", body, 30)
            auto_ms, auto_reason = sequential_p50_ms(est + "?method=auto", body, 30)
            batch = _compact(columnar(snaps, "p2n2"))
            batch_json = _compact({"snapshots": snaps, "method": "p2n2"})
            times, server_ms = _post_times(est + "/batch", batch, 6)
            batch_ms = statistics.median(times) * 1e3
            batch_by = "httpx"
            if shutil.which("wrk"):  # one connection, one batch after another
                (tmp / "batch.json").write_bytes(batch)
                run = load_wrk(est + "/batch", tmp / "batch.json", BATCH_ROUND_S, connections=1)
                if run.errors:
                    raise RuntimeError(f"{run.errors} of {run.requests} batches failed")
                batch_ms, batch_by = run.p50_ms, "wrk"
            json_times, json_server_ms = _post_times(est + "/batch", batch_json, 4)
        breakdown = request_breakdown_ms(models, body.read_bytes())
        out.update({
            "http_load_generator": p2n2.generator,
            "http_p2n2_us_per_request": round(1e6 / p2n2.rps, 1),
            "http_bare_echo_us_per_request": round(1e6 / bare.rps, 1),
            "http_p2n2_beyond_bare_echo_us": round(1e6 / p2n2.rps - 1e6 / bare.rps, 1),
            "p2n2_request_ms": breakdown,
            "http_p2n2_requests": p2n2.requests,
            "http_p2n2_errors": p2n2.errors,
            "http_p2n2_rps": round(p2n2.rps, 1),
            "http_p2n2_p50_ms": round(p2n2.p50_ms, 3),
            "http_p2n2_p99_ms": round(p2n2.p99_ms, 3),
            "http_echo_rps": round(echo.rps, 1),
            "http_echo_errors": echo.errors,
            "http_p2n2_vs_echo": round(p2n2.rps / echo.rps, 3),
            "http_bare_echo_rps": round(bare.rps, 1),
            "http_bare_echo_errors": bare.errors,
            "http_p2n2_vs_bare_echo": round(p2n2.rps / bare.rps, 3),
            "http_p2n2_vs_bare_echo_rounds": [round(p.rps / b.rps, 3)
                                              for p, b in zip(p2n2_runs, bare_runs, strict=True)],
            "http_echo_vs_bare_echo": round(echo.rps / bare.rps, 3),
            "http_p2n2_mean_batch": mean_batch,
            "http_request_bytes": body.stat().st_size,
            "http_answer_bytes": len(answer.content),
            "http_wls_p50_ms": None if wls_ms is None else round(wls_ms, 3),
            "http_wls_reason": wls_reason,
            "http_auto_p50_ms": None if auto_ms is None else round(auto_ms, 3),
            "http_auto_reason": auto_reason,
            "http_batch_1000_ms": round(batch_ms, 1),
            "http_batch_1000_load_generator": batch_by,
            "http_batch_1000_httpx_ms": round(statistics.median(times) * 1e3, 1),
            "http_batch_1000_server_ms": round(statistics.median(server_ms), 1),
            "http_batch_1000_request_mb": round(len(batch) / 2**20, 1),
            "http_batch_1000_json_ms": round(statistics.median(json_times) * 1e3, 1),
            "http_batch_1000_json_server_ms": round(statistics.median(json_server_ms), 1),
            "http_batch_1000_json_request_mb": round(len(batch_json) / 2**20, 1),
        })
        out["http_goals_met"] = {
            "p2n2_half_of_echo": out["http_p2n2_vs_echo"] >= 0.5,
            "p2n2_0.6_of_bare_echo": out["http_p2n2_vs_bare_echo"] >= 0.6,
            "p2n2_1000_rps_p99_10ms": p2n2.rps >= 1000 and p2n2.p99_ms <= 10,
            "wls_p50_10ms": wls_ms is not None and wls_ms <= 10,
            "batch_1000_100ms": out["http_batch_1000_ms"] <= 100,
        }
        return out
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


@bench("soak", opt_in=True)
def bench_soak(model_dir: Path) -> dict[str, Any]:
    """100,000 P2N2 requests on loopback: errors and the server's memory over the run."""
    model_dir = Path(model_dir)
    tmp = Path(tempfile.mkdtemp(prefix="dsse-bench-soak-"))
    try:
        models, which = _models_for(model_dir, tmp)
        body = tmp / "snapshot.json"
        body.write_bytes(_compact(_snapshots(model_dir, 1)[0]))
        with serve(models, tmp / "server.log") as (base, pid):
            url = f"{base}/v1/feeders/{FEEDER}/estimate?method=p2n2"
            warm = load(url, body, 10, limit=5000)  # warm-up: caches, allocator arenas
            rss_start = rss_mib(pid)
            t0 = time.perf_counter()
            rss_max = rss_start
            done = errors = 0
            rate = max(warm.rps, 50.0)
            while done < SOAK_REQUESTS:  # rounds of at most a minute, RSS read between
                left = SOAK_REQUESTS - done
                run = load(url, body, min(60.0, max(2.0, 1.05 * left / rate)), limit=left)
                done += run.requests
                errors += run.errors
                rate = max(run.rps, 50.0)
                rss_max = max(rss_max, rss_mib(pid))
            wall = time.perf_counter() - t0
            rss_end = rss_mib(pid)
        return {
            "soak_model": which,
            "soak_load_generator": run.generator,
            "soak_requests": done,
            "soak_errors": errors,
            "soak_rps": round(done / wall, 1),
            "soak_rss_start_mib": round(rss_start, 1),
            "soak_rss_end_mib": round(rss_end, 1),
            "soak_rss_max_mib": round(rss_max, 1),
            "soak_rss_growth": round(rss_end / rss_start - 1, 4),
            "soak_ok": errors == 0 and rss_end <= 1.1 * rss_start,
        }
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
