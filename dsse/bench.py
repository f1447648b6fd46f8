"""``dsse bench``: performance figures as one JSON object.

Each figure group is a function registered under a name; ``--only`` picks groups or
figure names. Figures are medians over repeats, and every ratio is taken against a
baseline measured in the same run, because the machines are shared and noisy.
"""

from __future__ import annotations

import importlib
import shutil
import statistics
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

BenchFn = Callable[[Path], dict[str, Any]]
BENCHES: dict[str, BenchFn] = {}
OPT_IN: set[str] = set()  # groups that run only when named in --only (long ones)
_MODULES = ("dsse.bench_wls", "dsse.bench_p2n2", "dsse.bench_http", "dsse.bench_feeders",
            "dsse.bench_scale", "dsse.bench_pgm")


def bench(name: str, opt_in: bool = False) -> Callable[[BenchFn], BenchFn]:
    """Register a figure group (``opt_in``: only run when ``--only`` names it)."""

    def deco(fn: BenchFn) -> BenchFn:
        BENCHES[name] = fn
        if opt_in:
            OPT_IN.add(name)
        return fn

    return deco


@bench("simulate")
def bench_simulate(model_dir: Path) -> dict[str, Any]:
    """``simulate_overhead_ratio``: dsse simulate over a bare OpenDSS loop, same steps."""
    from grid.feeder import Feeder
    from training.profiles import make_profiles
    from training.simulate import bare_loop, simulate

    steps = 10_000
    feeder = Feeder.load(model_dir)
    profiles = make_profiles(feeder)
    tmp = Path(tempfile.mkdtemp(prefix="dsse-bench-"))
    try:
        shutil.copy(Path(model_dir) / "feeder.json", tmp / "feeder.json")
        bare = [bare_loop(feeder, profiles.p_kw[:steps], profiles.q_kvar[:steps])
                for _ in range(3)]
        sim = []
        for _ in range(3):
            t0 = time.perf_counter()
            simulate(tmp, snapshots=steps, progress=False)
            sim.append(time.perf_counter() - t0)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    b, s = statistics.median(bare), statistics.median(sim)
    return {
        "simulate_steps": steps,
        "simulate_s_median": round(s, 3),
        "bare_opendss_loop_s_median": round(b, 3),
        "simulate_overhead_ratio": round(s / b, 3),
    }


def run_benches(model_dir: Path, only: list[str]) -> dict[str, Any]:
    """Run the registered groups (or those named in ``only``) and merge their figures."""
    for mod in _MODULES:
        try:
            importlib.import_module(mod)
        except ModuleNotFoundError as exc:
            if exc.name != mod:
                raise
    out: dict[str, Any] = {}
    for name, fn in BENCHES.items():
        if only and name not in only and not any(o.startswith(name) for o in only):
            continue
        if name in OPT_IN and name not in only:
            continue
        figures = fn(Path(model_dir))
        if only:
            figures = {k: v for k, v in figures.items()
                       if name in only or any(k == o for o in only)}
        out.update(figures)
    return out
