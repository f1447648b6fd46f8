"""``dsse serve --workers 2``: two worker processes, each listening, both served, and
no estimation process of their own unless asked for."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

from dsse.bench_http import _free_port, cpu_s, listeners, worker_pids
from tests.conftest import MODEL_DIR, ROOT


def _serve(models: Path, port: int, workers: int) -> subprocess.Popen[bytes]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("DSSE_")}
    return subprocess.Popen(
        [sys.executable, "-c", "from dsse.cli import main; main()", "serve", "--models",
         str(models), "--port", str(port), "--workers", str(workers), "--log-level",
         "warning"], env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)


def _feeder_folder(tmp_path: Path) -> Path:
    models = tmp_path / "models" / "ieee123"
    models.mkdir(parents=True)
    (models / "feeder.json").write_bytes((MODEL_DIR / "feeder.json").read_bytes())
    return models.parent


@pytest.mark.slow
def test_one_worker_estimates_on_its_own_threads_by_default(tmp_path: Path) -> None:
    port = _free_port()
    proc = _serve(_feeder_folder(tmp_path), port, 1)
    try:
        deadline = time.monotonic() + 180
        while True:
            assert proc.poll() is None, proc.stdout.read().decode()  # type: ignore[union-attr]
            assert time.monotonic() < deadline, "the server did not get ready"
            try:
                if httpx.get(f"http://127.0.0.1:{port}/readyz", timeout=2).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            time.sleep(0.2)
        # no estimation process (DSSE_ESTIMATE_PROCESSES is 0 unless set), on any machine
        assert worker_pids(proc.pid) == [proc.pid]
        r = httpx.post(f"http://127.0.0.1:{port}/v1/feeders/ieee123/estimate?method=wls",
                       content=(ROOT / "examples" / "snapshot-scenario1.json").read_bytes(),
                       headers={"content-type": "application/json"}, timeout=60)
        assert r.status_code == 200 and r.json()["method_used"] == "wls", r.text
    finally:
        proc.terminate()
        proc.wait(30)


@pytest.mark.slow
def test_two_workers_listen_and_both_get_connections(tmp_path: Path) -> None:
    port = _free_port()
    proc = _serve(_feeder_folder(tmp_path), port, 2)
    try:
        deadline = time.monotonic() + 180
        while listeners(port) < 2:
            assert proc.poll() is None, proc.stdout.read().decode()  # type: ignore[union-attr]
            assert time.monotonic() < deadline, "the two workers did not listen"
            time.sleep(0.2)
        workers = worker_pids(proc.pid)
        assert len(workers) == 2 and proc.pid not in workers
        before = {p: cpu_s(p) for p in workers}
        for _ in range(60):  # a new connection each: the kernel hashes them over the two
            assert httpx.get(f"http://127.0.0.1:{port}/readyz", timeout=10).status_code == 200
        spent = {p: cpu_s(p) - before[p] for p in workers}
        assert all(s > 0 for s in spent.values()), spent
        # DSSE_ESTIMATE_PROCESSES is 0 unless set: each worker estimates on its own threads
        assert all(worker_pids(p) == [p] for p in workers), [worker_pids(p) for p in workers]
        # a second server on the same port is refused, not admitted to the workers' group
        other = subprocess.run(
            [sys.executable, "-c", "from dsse.cli import main; main()", "serve", "--models",
             str(tmp_path / "models"), "--port", str(port), "--workers", "2"],
            env={**{k: v for k, v in os.environ.items() if not k.startswith("DSSE_")},
                 "COLUMNS": "200"}, capture_output=True, text=True, timeout=120)
        assert other.returncode == 1
        assert f"cannot listen on 127.0.0.1:{port}" in other.stdout + other.stderr
    finally:
        proc.terminate()
        proc.wait(30)
    assert listeners(port) == 0
