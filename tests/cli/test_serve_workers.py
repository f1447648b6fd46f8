"""``dsse serve --workers 2``: two worker processes, each listening, both served; and
where each worker runs its short estimates."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

from dsse.bench_http import _free_port, cpu_s, listeners, worker_pids
from dsse.cmd_serve import estimate_inline
from tests.conftest import MODEL_DIR


def test_the_default_counts_the_cores_this_process_may_use() -> None:
    cores = len(os.sched_getaffinity(0))
    assert estimate_inline(1) == (cores == 1)


@pytest.mark.parametrize(("workers", "cores", "inline"), [
    (1, 1, True),  # the worker has the one core: a pool thread would only take turns
    (1, 2, False),
    (2, 2, True),
    (3, 4, False),
    (4, 4, True),
])
def test_short_estimates_run_on_the_event_loop_where_each_worker_has_one_core(
        workers: int, cores: int, inline: bool) -> None:
    assert estimate_inline(workers, cores) is inline


@pytest.mark.slow
def test_two_workers_listen_and_both_get_connections(tmp_path: Path) -> None:
    models = tmp_path / "models" / "ieee123"
    models.mkdir(parents=True)
    (models / "feeder.json").write_bytes((MODEL_DIR / "feeder.json").read_bytes())
    port = _free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith("DSSE_")}
    proc = subprocess.Popen(
        [sys.executable, "-c", "from dsse.cli import main; main()", "serve", "--models",
         str(tmp_path / "models"), "--port", str(port), "--workers", "2", "--log-level",
         "warning"], env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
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
        # a second server on the same port is refused, not admitted to the workers' group
        other = subprocess.run(
            [sys.executable, "-c", "from dsse.cli import main; main()", "serve", "--models",
             str(tmp_path / "models"), "--port", str(port), "--workers", "2"],
            env={**env, "COLUMNS": "200"}, capture_output=True, text=True, timeout=120)
        assert other.returncode == 1
        assert f"cannot listen on 127.0.0.1:{port}" in other.stdout + other.stderr
    finally:
        proc.terminate()
        proc.wait(30)
    assert listeners(port) == 0


@pytest.mark.slow
def test_a_server_held_to_one_cpu_runs_every_thread_there(tmp_path: Path) -> None:
    from dsse.bench_http import serve

    models = tmp_path / "models" / "ieee123"
    models.mkdir(parents=True)
    (models / "feeder.json").write_bytes((MODEL_DIR / "feeder.json").read_bytes())
    ours = os.sched_getaffinity(0)
    cpu = max(ours)
    with serve(tmp_path / "models", tmp_path / "server.log", cpus={cpu}) as (base, pid):
        assert httpx.get(f"{base}/readyz", timeout=10).status_code == 200
        tasks = list(Path(f"/proc/{pid}/task").iterdir())
        assert len(tasks) > 1  # threads the server started (loading, its pools)
        for task in tasks:
            assert os.sched_getaffinity(int(task.name)) == {cpu}, task.name
    assert os.sched_getaffinity(0) == ours  # only the server was held
