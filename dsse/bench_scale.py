"""``dsse bench --only load`` and ``--only many_feeders``: the service at scale.

Group ``load``: ``auto`` under concurrent load, a second worker, liveness under load.
Group ``many_feeders`` (opt-in, minutes): 100 feeders in one server (:func:`bench_feeders`).

Real servers (``dsse serve`` in subprocesses: one with one worker, one with two, the
two again with the other choice of estimation processes, and two workers with the other
choice of estimates on the event loop) driven
by wrk (required for this group) with the scenario-1 snapshot, ``method=auto``. Rounds
alternate between the loads so that each sees the same share of a noisy machine; each
figure is the median over rounds.

Figures::

    load_auto_rps_c1, load_auto_rps_c16        one worker, 1 and 16 connections
    load_auto_c16_vs_c1                        the ratio (goal >= 0.9)
    load_auto_p50_ms_c16, load_auto_p99_ms_c16
    load_auto_rps_c16_workers2                 two workers, 16 connections
    load_workers2_vs_1                         the ratio (goal >= 1.6 on two cores)
    load_workers2_vs_1_rounds                  each round's two-worker rate over its
                                               one-worker rate (16 connections)
    load_p2n2_rps_c16, ..._workers2, load_p2n2_workers2_vs_1
                                               the same for p2n2 (rounds of half the time)
    load_workers2_cpu_share                    each worker's share (with its estimation
                                               process) of the CPU time the two spent in
                                               those rounds (both serve)
    http_healthz_p99_under_load_ms             /healthz (and /readyz) from a second client
    http_readyz_p99_under_load_ms              while wrk runs auto at 16 connections
    http_probes_p99_under_load_ms_workers2     the same on the two-worker server
    load_auto_non2xx_c16                       non-2xx answers (503: queue full) in those
                                               runs; load_auto_socket_errors_c16 wrk's
                                               socket errors (timeouts, 2 s)
    load_auto_cores_c16                        where the cores went while one worker
                                               served auto at 16 connections: the
                                               server with its estimation process, wrk,
                                               and the machine's busy share (/proc/stat);
                                               its workers2_ceiling (cores over the
                                               server's) bounds what a second worker
                                               of the same kind could add
    load_estimate_processes                    DSSE_ESTIMATE_PROCESSES of the default
                                               servers (Settings' default) for one
                                               worker and for two
    load_auto_rps_c16_other_choice             auto at 16 connections with the other
                                               choice, one worker and two (rounds of half
                                               the time)
    load_estimate_inline,                      DSSE_ESTIMATE_INLINE that dsse serve chose
    load_auto_rps_c16_workers2_other_inline,   (:func:`dsse.cmd_serve.estimate_inline`),
    load_workers2_vs_other_inline              and two workers at 16 connections with
                                               the other choice (rounds of half the
                                               time): what the event-loop seam saves
    load_auto_rps_c16_one_core,                one worker held to one CPU, its threads
    load_workers2_vs_one_core                  too (sched_setaffinity: a pod given one
                                               exclusive CPU by Kubernetes' static CPU
                                               manager), at 16 connections (rounds of
                                               half the time), and two workers on the
                                               machine's cores against it
    load_auto_rps_c16_beside_p2n2,             auto at 16 connections while a second
    load_p2n2_rps_beside_auto                  client posts P2N2 requests (4 connections)
                                               to the same worker, with each choice of
                                               estimation process, and that P2N2 rate
    load_auto_cpu_ms_per_request,              a request's CPU seconds (server and its
    load_auto_cores_used                       estimation processes) and the cores used,
                                               one worker, one with the other choice,
                                               two workers (16 connections)
    load_cpus, load_loadavg_start              what the machine had
"""

from __future__ import annotations

import os
import resource
import shutil
import statistics
import tempfile
import threading
import time
from collections.abc import Iterator
from contextlib import ExitStack, contextmanager
from pathlib import Path
from typing import Any

import httpx

from dsse.bench import bench
from dsse.bench_http import (
    FEEDER,
    _compact,
    _models_for,
    _snapshots,
    cpu_s,
    load_wrk,
    rss_mib,
    serve,
    worker_pids,
)
from dsse.cmd_serve import estimate_inline
from service.settings import Settings

ROUNDS = 3
ROUND_S = 5.0
PROBE_EVERY_S = 0.01
MANY = 100  # feeders in one server (group many_feeders)


def _probe(url: str, stop: threading.Event, out: list[float]) -> None:
    """GET ``url`` on one keep-alive connection until ``stop``; latencies in ms."""
    with httpx.Client(timeout=10) as c:
        while not stop.is_set():
            t0 = time.perf_counter()
            r = c.get(url)
            out.append((time.perf_counter() - t0) * 1e3)
            if r.status_code != 200:
                raise RuntimeError(f"{url} answered {r.status_code} under load")
            time.sleep(PROBE_EVERY_S)


def _p99(xs: list[float]) -> float:
    return statistics.quantiles(xs, n=100)[98]


def probes_under_load(base: str, url: str, body: Path, seconds: float
                      ) -> tuple[dict[str, list[float]], Any]:
    """Probe /healthz and /readyz from two threads while wrk drives ``url`` (16 conns)."""
    stop = threading.Event()
    lat: dict[str, list[float]] = {"healthz": [], "readyz": []}
    threads = [threading.Thread(target=_probe, args=(f"{base}/{k}", stop, v))
               for k, v in lat.items()]
    result: dict[str, Any] = {}

    def drive() -> None:
        result["load"] = load_wrk(url, body, seconds, connections=16)

    driver = threading.Thread(target=drive)
    driver.start()
    time.sleep(0.5)  # the load running first
    for t in threads:
        t.start()
    driver.join()
    stop.set()
    for t in threads:
        t.join()
    return lat, result["load"]


def beside_p2n2(auto_url: str, p2n2_url: str, body: Path) -> tuple[Any, Any]:
    """The (auto, p2n2) loads of ``auto`` beside a second client's P2N2 requests.

    ``auto`` at 16 connections while P2N2 requests come at 4 connections to the same server.
    """
    result: dict[str, Any] = {}
    other = threading.Thread(target=lambda: result.setdefault(
        "p2n2", load_wrk(p2n2_url, body, ROUND_S + 1, connections=4)))
    other.start()
    time.sleep(0.5)  # the P2N2 load running first
    auto = load_wrk(auto_url, body, ROUND_S, connections=16)
    other.join()
    return auto, result["p2n2"]


@bench("load")
def bench_load(model_dir: Path) -> dict[str, Any]:
    """``auto`` at 1 and 16 connections, with one and two workers; probes under load."""
    if not shutil.which("wrk"):
        return {"load_skipped": "wrk is not installed (apt-get install wrk)"}
    model_dir = Path(model_dir)
    tmp = Path(tempfile.mkdtemp(prefix="dsse-bench-load-"))
    try:
        models, which = _models_for(model_dir, tmp)
        body = tmp / "snapshot.json"
        body.write_bytes(_compact(_snapshots(model_dir, 1)[0]))
        path = f"/v1/feeders/{FEEDER}/estimate?method=auto"
        out: dict[str, Any] = {"load_model": which, "load_cpus": os.cpu_count(),
                               "load_loadavg_start": round(os.getloadavg()[0], 2)}
        # the defaults of dsse serve, and the other choice of each (estimation processes)
        default = Settings.model_fields["estimate_processes"].default
        chosen = {"workers1": default, "workers2": default}
        inline = {"workers1": estimate_inline(1), "workers2": estimate_inline(2)}
        one_cpu = sorted(os.sched_getaffinity(0))[:1]
        with serve(models, tmp / "one.log") as (one, one_pid), \
                serve(models, tmp / "two.log", workers=2) as (two, two_pid), \
                serve(models, tmp / "one-other.log", estimate_processes=str(
                    1 - chosen["workers1"])) as (one_other, one_other_pid), \
                serve(models, tmp / "two-other.log", workers=2, estimate_processes=str(
                    1 - chosen["workers2"])) as (two_other, _), \
                serve(models, tmp / "two-inline-other.log", workers=2, estimate_inline=str(
                    int(not inline["workers2"]))) as (two_inl, two_inl_pid), \
                serve(models, tmp / "one-core.log", cpus=one_cpu) as (one_core, _):
            reason = httpx.post(one + path, content=body.read_bytes(),
                                headers={"content-type": "application/json"}).json()["reason"]
            for base in (one, two, one_other, two_other, two_inl, one_core):  # warm-up
                load_wrk(base + path, body, 2, connections=16)
            c1, c16, w2, p1, p2, o1, o2, i2, k1 = [], [], [], [], [], [], [], [], []
            p2n2 = path.replace("method=auto", "method=p2n2")
            workers = worker_pids(two_pid)
            cpu = dict.fromkeys(workers, 0.0)
            cores = dict.fromkeys(("server", "wrk", "wall", "busy", "all"), 0.0)
            other_cpu = other_wall = w2_wall = inl_cpu = 0.0
            for _ in range(ROUNDS):
                c1.append(load_wrk(one + path, body, ROUND_S, connections=1))
                with _cores(one_pid, cores):
                    c16.append(load_wrk(one + path, body, ROUND_S, connections=16))
                before, t0 = {p: cpu_s(p, children=True) for p in workers}, time.perf_counter()
                w2.append(load_wrk(two + path, body, ROUND_S, connections=16))
                w2_wall += time.perf_counter() - t0
                for p in workers:
                    cpu[p] += cpu_s(p, children=True) - before[p]
                p1.append(load_wrk(one + p2n2, body, ROUND_S / 2, connections=16))
                p2.append(load_wrk(two + p2n2, body, ROUND_S / 2, connections=16))
                before_other, t0 = cpu_s(one_other_pid, children=True), time.perf_counter()
                o1.append(load_wrk(one_other + path, body, ROUND_S / 2, connections=16))
                other_wall += time.perf_counter() - t0
                other_cpu += cpu_s(one_other_pid, children=True) - before_other
                o2.append(load_wrk(two_other + path, body, ROUND_S / 2, connections=16))
                before_inl = cpu_s(two_inl_pid, children=True)
                i2.append(load_wrk(two_inl + path, body, ROUND_S / 2, connections=16))
                inl_cpu += cpu_s(two_inl_pid, children=True) - before_inl
                k1.append(load_wrk(one_core + path, body, ROUND_S / 2, connections=16))
            lat, under = probes_under_load(one, one + path, body, 2 * ROUND_S)
            lat2, under2 = probes_under_load(two, two + path, body, 2 * ROUND_S)
            beside = {k: beside_p2n2(base + path, base + p2n2, body)
                      for k, base in (("workers1", one), ("workers1_other_choice", one_other))}
            auto_runs = [*c16, *w2, *o1, *o2, *i2, *k1, under, under2,
                         *(v[0] for v in beside.values())]
        rps1 = statistics.median(r.rps for r in c1)
        rps16 = statistics.median(r.rps for r in c16)
        rps_w2 = statistics.median(r.rps for r in w2)
        p2n2_1, p2n2_2, other_1, other_2, inl_2, core_1 = (
            statistics.median(r.rps for r in runs) for runs in (p1, p2, o1, o2, i2, k1))
        total_cpu = sum(cpu.values()) or 1.0
        out.update({
            "load_auto_reason": reason,
            "load_auto_rps_c1": round(rps1, 1),
            "load_auto_rps_c16": round(rps16, 1),
            "load_auto_c16_vs_c1": round(rps16 / rps1, 3),
            "load_auto_p50_ms_c1": round(statistics.median(r.p50_ms for r in c1), 2),
            "load_auto_p50_ms_c16": round(statistics.median(r.p50_ms for r in c16), 2),
            "load_auto_p99_ms_c16": round(statistics.median(r.p99_ms for r in c16), 2),
            "load_auto_rps_c16_workers2": round(rps_w2, 1),
            "load_workers2_vs_1": round(rps_w2 / rps16, 3),
            "load_workers2_vs_1_rounds": [round(w.rps / c.rps, 3)
                                          for c, w in zip(c16, w2, strict=True)],
            "load_workers2_processes": len(workers),
            "load_p2n2_rps_c16": round(p2n2_1, 1),
            "load_p2n2_rps_c16_workers2": round(p2n2_2, 1),
            "load_p2n2_workers2_vs_1": round(p2n2_2 / p2n2_1, 3),
            "load_estimate_processes": chosen,
            "load_auto_rps_c16_other_choice": {"workers1": round(other_1, 1),
                                               "workers2": round(other_2, 1)},
            # the event-loop seam (service.executor.EstimationPool.run_short): two workers
            # with DSSE_ESTIMATE_INLINE the other way
            "load_estimate_inline": inline,
            "load_auto_rps_c16_workers2_other_inline": round(inl_2, 1),
            "load_workers2_vs_other_inline": round(rps_w2 / inl_2, 3),
            "load_auto_rps_c16_one_core": round(core_1, 1),
            "load_workers2_vs_one_core": round(rps_w2 / core_1, 3),
            "load_workers2_cpu_share": [round(c / total_cpu, 3) for c in cpu.values()],
            # a request's CPU (server, estimation processes) in each set-up: the rate
            # follows the cores a set-up uses where these agree
            "load_auto_cpu_ms_per_request": {
                "workers1": round(cores["server"] / sum(r.requests for r in c16) * 1e3, 2),
                "workers1_other_choice": round(other_cpu / sum(r.requests for r in o1) * 1e3,
                                               2),
                "workers2": round(total_cpu / sum(r.requests for r in w2) * 1e3, 2),
                "workers2_other_inline": round(inl_cpu / sum(r.requests for r in i2) * 1e3, 2)},
            "load_auto_cores_used": {
                "workers1": round(cores["server"] / cores["wall"], 2),
                "workers1_other_choice": round(other_cpu / other_wall, 2),
                "workers2": round(total_cpu / w2_wall, 2)},
            "load_auto_cores_c16": {
                "server": round(cores["server"] / cores["wall"], 2),
                "wrk": round(cores["wrk"] / cores["wall"], 2),
                "machine_busy_share": round(cores["busy"] / (cores["all"] or 1.0), 3),
                # what a second worker could add at most: the cores one does not use
                "workers2_ceiling": round((os.cpu_count() or 1) * cores["wall"]
                                          / (cores["server"] or 1.0), 2)},
            "load_auto_non2xx_c16": sum(r.non2xx for r in auto_runs),
            "load_auto_socket_errors_c16": sum(r.errors - r.non2xx for r in auto_runs),
            "load_p2n2_errors_c16": sum(r.errors for r in p1 + p2),
            "load_auto_rps_under_probes": round(under.rps, 1),
            "http_healthz_p99_under_load_ms": round(_p99(lat["healthz"]), 2),
            "http_healthz_p50_under_load_ms": round(statistics.median(lat["healthz"]), 2),
            "http_readyz_p99_under_load_ms": round(_p99(lat["readyz"]), 2),
            "http_probes_p99_under_load_ms_workers2": {
                k: round(_p99(v), 2) for k, v in lat2.items()},
            "http_probes_under_load": sum(len(v) for v in [*lat.values(), *lat2.values()]),
            "load_auto_rps_c16_beside_p2n2": {k: round(v[0].rps, 1) for k, v in beside.items()},
            "load_p2n2_rps_beside_auto": {k: round(v[1].rps, 1) for k, v in beside.items()},
            "load_loadavg_end": round(os.getloadavg()[0], 2),
        })
        out["load_goals_met"] = {
            "auto_c16_at_least_0.9_of_c1": out["load_auto_c16_vs_c1"] >= 0.9,
            "workers2_at_least_1.6": out["load_workers2_vs_1"] >= 1.6,
            "probes_p99_50ms": max(out["http_healthz_p99_under_load_ms"],
                                   out["http_readyz_p99_under_load_ms"],
                                   *out["http_probes_p99_under_load_ms_workers2"].values()) <= 50,
        }
        return out
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _machine_jiffies() -> tuple[int, int]:
    """All CPUs' busy and total jiffies since boot (``/proc/stat``; idle and iowait idle)."""
    ticks = [int(x) for x in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:]]
    total = sum(ticks[:8])  # user nice system idle iowait irq softirq steal
    return total - ticks[3] - ticks[4], total


@contextmanager
def _cores(server_pid: int, into: dict[str, float]) -> Iterator[None]:
    """Add the CPU seconds of a server (with its children), of wrk and of the machine."""
    t0, s0 = time.perf_counter(), cpu_s(server_pid, children=True)
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    b0, a0 = _machine_jiffies()
    yield
    b1, a1 = _machine_jiffies()
    kids1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    into["server"] += cpu_s(server_pid, children=True) - s0
    into["wrk"] += (kids1.ru_utime + kids1.ru_stime) - (kids.ru_utime + kids.ru_stime)
    into["wall"] += time.perf_counter() - t0
    into["busy"] += b1 - b0
    into["all"] += a1 - a0


def make_feeder_copies(src: Path, root: Path, count: int, prefix: str = "feeder") -> list[str]:
    """``count`` renamed copies of the model folder ``src`` under ``root``: their names.

    Each copy's ``feeder.json`` names it ``{prefix}-{k:03d}`` and its manifest is re-keyed
    to that feeder (its name and content hash); the ONNX file is the same bytes.
    """
    import json

    from grid.feeder import Feeder

    doc = json.loads((src / "feeder.json").read_text())
    manifest = (json.loads((src / "manifest.json").read_text())
                if (src / "manifest.json").is_file() else None)
    names = []
    for k in range(count):
        name = f"{prefix}-{k:03d}"
        dst = root / name
        dst.mkdir(parents=True)
        doc["name"] = name
        (dst / "feeder.json").write_text(json.dumps(doc))
        if manifest is not None:
            manifest["feeder"] = name
            manifest["feeder_sha256"] = Feeder(doc).sha256
            (dst / "manifest.json").write_text(json.dumps(manifest))
            shutil.copy(src / manifest["onnx"]["file"], dst / manifest["onnx"]["file"])
        names.append(name)
    return names


@bench("many_feeders", opt_in=True)
def bench_many_feeders(model_dir: Path) -> dict[str, Any]:
    """100 feeders in one server: start-up, memory per feeder, one feeder's latency.

    Copies of the model folder, renamed (:func:`make_feeder_copies`), served by one
    ``dsse serve`` worker, against a server of one copy in the same run: the start-up
    time to ready, the RSS after warm-up (memory per feeder: the difference over 99),
    and the median latency of P2N2 and ``auto`` requests for the first feeder (wrk, one
    connection, rounds alternating between the two servers).
    """
    import json

    if not shutil.which("wrk"):
        return {"many_feeders_skipped": "wrk is not installed (apt-get install wrk)"}
    model_dir = Path(model_dir)
    tmp = Path(tempfile.mkdtemp(prefix="dsse-bench-feeders-"))
    try:
        one_root, many_root = tmp / "one", tmp / "many"
        (name,) = make_feeder_copies(model_dir, one_root, 1)
        make_feeder_copies(model_dir, many_root, MANY)
        snap = _snapshots(model_dir, 1)[0]
        snap["feeder"] = name
        body = tmp / "snapshot.json"
        body.write_bytes(_compact(snap))
        with ExitStack() as stack:
            t0 = time.perf_counter()
            one, one_pid = stack.enter_context(serve(one_root, tmp / "one.log"))
            one_start_s = time.perf_counter() - t0
            t0 = time.perf_counter()
            many, many_pid = stack.enter_context(serve(many_root, tmp / "many.log"))
            many_start_s = time.perf_counter() - t0
            ready = json.loads(httpx.get(many + "/readyz").text)
            served = sum(f["available"] for f in ready["feeders"])
            lat: dict[str, dict[str, list[float]]] = {"one": {}, "many": {}}
            for base in (one, many):  # warm-up
                for method in ("p2n2", "auto"):
                    load_wrk(f"{base}/v1/feeders/{name}/estimate?method={method}", body, 1,
                             connections=1)
            for _ in range(ROUNDS):
                for key, base in (("one", one), ("many", many)):
                    for method in ("p2n2", "auto"):
                        url = f"{base}/v1/feeders/{name}/estimate?method={method}"
                        run = load_wrk(url, body, 3, connections=1)
                        if run.errors:
                            raise RuntimeError(f"{run.errors} requests to {url} failed")
                        lat[key].setdefault(method, []).append(run.p50_ms)
            rss_one, rss_many = rss_mib(one_pid), rss_mib(many_pid)
        med = {k: {m: statistics.median(v) for m, v in d.items()} for k, d in lat.items()}
        return {
            "many_feeders_served": served,
            "many_feeders_start_s_1": round(one_start_s, 1),
            "many_feeders_start_s_100": round(many_start_s, 1),
            "many_feeders_start_s_per_feeder": round((many_start_s - one_start_s) / (MANY - 1), 3),
            "many_feeders_rss_mib_1": round(rss_one, 1),
            "many_feeders_rss_mib_100": round(rss_many, 1),
            "many_feeders_mib_per_feeder": round((rss_many - rss_one) / (MANY - 1), 2),
            "many_feeders_p2n2_p50_ms_1": round(med["one"]["p2n2"], 3),
            "many_feeders_p2n2_p50_ms_100": round(med["many"]["p2n2"], 3),
            "many_feeders_p2n2_100_vs_1": round(med["many"]["p2n2"] / med["one"]["p2n2"], 3),
            "many_feeders_auto_p50_ms_1": round(med["one"]["auto"], 3),
            "many_feeders_auto_p50_ms_100": round(med["many"]["auto"], 3),
            "many_feeders_auto_100_vs_1": round(med["many"]["auto"] / med["one"]["auto"], 3),
        }
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
