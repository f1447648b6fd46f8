"""The load bench's account of where the cores go."""

from __future__ import annotations

import os
import subprocess
import sys
import time

from dsse.bench_scale import _cores


def _spin(seconds: float) -> None:
    # this thread's CPU time: other threads of the test process may be busy meanwhile
    end = time.thread_time() + seconds
    while time.thread_time() < end:
        pass


def test_cores_count_the_server_the_children_and_the_machine() -> None:
    cores = dict.fromkeys(("server", "wrk", "wall", "busy", "all"), 0.0)
    with _cores(os.getpid(), cores):
        _spin(0.3)  # the "server": this process
        subprocess.run([sys.executable, "-c", "import time\nend = time.process_time() + 0.2\n"
                        "while time.process_time() < end: pass"], check=True)  # the "wrk"
    assert 0.25 <= cores["server"] <= (os.cpu_count() or 1) * cores["wall"] + 0.05
    assert 0.15 <= cores["wrk"] <= cores["wall"]
    assert cores["wall"] >= 0.45
    # the machine was busy at least while this process and its child ran
    assert 0 < cores["busy"] <= cores["all"]
    assert cores["busy"] >= 0.4 * os.sysconf("SC_CLK_TCK")
