"""``dsse bench``: performance figures as one JSON object.

Each figure group is a function registered under a name; ``--only`` picks groups or
figure names. Figures are medians over repeats, and every ratio is taken against a
baseline measured in the same run, because the machines are shared and noisy. A group
registered with ``feeder=True`` also measures any imported, simulated feeder folder
(``dsse bench --only wls --feeder DIR``): it is called with ``feeder=DIR``.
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

import numpy as np

from grid.errors import DsseError
from grid.measurements import Measurement, MeasurementBlock, MeasurementLayout

BenchFn = Callable[..., dict[str, Any]]
BENCHES: dict[str, BenchFn] = {}
OPT_IN: set[str] = set()  # groups that run only when named in --only (long ones)
TAKES_FEEDER: set[str] = set()  # groups that measure a feeder folder given by --feeder
_MODULES = ("dsse.bench_wls", "dsse.bench_p2n2", "dsse.bench_http", "dsse.bench_feeders",
            "dsse.bench_scale", "dsse.bench_pgm", "dsse.bench_nodes")


def bench(name: str, opt_in: bool = False, feeder: bool = False
          ) -> Callable[[BenchFn], BenchFn]:
    """Register a figure group.

    Args:
        name: the group's name (``--only NAME``).
        opt_in: only run when ``--only`` names it.
        feeder: the group takes ``feeder=DIR`` (``--feeder``) besides the model folder.
    """

    def deco(fn: BenchFn) -> BenchFn:
        BENCHES[name] = fn
        if opt_in:
            OPT_IN.add(name)
        if feeder:
            TAKES_FEEDER.add(name)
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


def parsed(measurements: list[Measurement], layout: MeasurementLayout | None = None
           ) -> MeasurementBlock:
    """A snapshot as the service parses it: a layout and its rows of values and sigmas.

    ``layout``: the one many snapshots of the same measurements share, as a parser interns
    it; made from ``measurements`` when None.
    """
    lay = layout or MeasurementLayout(measurements)
    return lay.block(np.asarray([v for m in measurements for v in m.values], dtype=float),
                     np.asarray([x for m in measurements for x in m.sigmas], dtype=float))


def run_benches(model_dir: Path, only: list[str], feeder: Path | None = None
                ) -> dict[str, Any]:
    """Run the registered groups (or those named in ``only``) and merge their figures.

    Args:
        model_dir: the model folder the groups measure (the shipped IEEE 123 by default).
        only: group or figure names; empty runs every group that is not opt-in.
        feeder: an imported, simulated feeder folder for the groups that take one; the
            others are not run (naming one of them in ``only`` is an error).

    Raises:
        DsseError: ``feeder`` is not a model folder, or ``only`` names a group that does
            not take one.
    """
    for mod in _MODULES:
        try:
            importlib.import_module(mod)
        except ModuleNotFoundError as exc:
            if exc.name != mod:
                raise
    if feeder is not None:
        if not (Path(feeder) / "feeder.json").is_file():
            raise DsseError(f"--feeder {feeder}: no feeder.json there (import a feeder with "
                            "dsse import-feeder, then dsse simulate it)")
        refused = sorted(n for n in BENCHES if n in only and n not in TAKES_FEEDER)
        if refused:
            raise DsseError(f"--feeder: bench group {', '.join(refused)} does not measure a "
                            f"feeder folder; groups that do: {', '.join(sorted(TAKES_FEEDER))}")
    out: dict[str, Any] = {}
    for name, fn in BENCHES.items():
        if only and name not in only and not any(o.startswith(name) for o in only):
            continue
        if name in OPT_IN and name not in only:
            continue
        if feeder is not None and name not in TAKES_FEEDER:
            continue
        figures = (fn(Path(model_dir), feeder=Path(feeder))
                   if feeder is not None else fn(Path(model_dir)))
        if only:
            figures = {k: v for k, v in figures.items()
                       if name in only or any(k == o for o in only)}
        out.update(figures)
    return out
