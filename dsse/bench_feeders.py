"""``dsse bench --only feeders``: WLS on the public test feeders against a power flow.

For each feeder folder under ``DSSE_BENCH_FEEDERS`` (default ``data/feeders``, written by
``dsse feeder-table``; IEEE 123 reference, EPRI ckt5 and IEEE 8500 among them): the
median time of one WLS estimate of a noisy scenario-1 snapshot (covariance included up
to 1,000 nodes, larger feeders timed without it; ``wls_with_sigmas_ms_median`` with it on
every feeder) beside the median of
one OpenDSS power flow of the same feeder at the same point, and WLS milliseconds
against the node count.
"""

from __future__ import annotations

import os
import statistics
import time
from pathlib import Path
from typing import Any

import numpy as np

from dsse.bench import bench
from grid.errors import DsseError

REPEATS = 5
_COV_MAX_NODES = 1000


def nominal_snapshot(folder: Path) -> tuple[Any, Any, list[Any]]:
    """A feeder folder's power flow at its nominal loads and a noisy scenario-1 snapshot.

    Returns:
        ``(feeder, power_flow, measurements)``.
    """
    from grid.feeder import Feeder
    from grid.measurements import load_scenario, make_plan
    from training.opendss import PowerFlow

    f = Feeder.load(folder)
    pf = PowerFlow(f)
    pf.solve()
    plan = make_plan(f, load_scenario("1"))
    _v, vals, sig = pf.sample(plan, np.random.default_rng(7))
    return f, pf, plan.to_measurements(vals, sig)


def _one(folder: Path) -> dict[str, Any]:
    import opendssdirect as dss
    from threadpoolctl import threadpool_limits

    from grid.wls import estimator_for

    f, pf, ms = nominal_snapshot(folder)
    pf_ms = []
    p0 = np.array([ld.kw for ld in f.loads])
    q0 = np.array([ld.kvar for ld in f.loads])
    for k in range(REPEATS):  # a power flow that has work to do: the loads moved
        pf.set_loads(p0 * (1.0 + 0.02 * (k + 1)), q0 * (1.0 + 0.02 * (k + 1)))
        t0 = time.perf_counter()
        dss.Solution.Solve()
        pf_ms.append((time.perf_counter() - t0) * 1e3)
    cov = f.n_nodes <= _COV_MAX_NODES
    from grid.wls import WlsOptions

    def median_ms(covariance: bool) -> tuple[Any, float]:
        est = estimator_for(f, ms, WlsOptions(covariance=covariance))
        est.estimate(ms)
        wls = []
        for _ in range(REPEATS):
            t0 = time.perf_counter()
            est.estimate(ms)
            wls.append((time.perf_counter() - t0) * 1e3)
        return est, statistics.median(wls)

    with threadpool_limits(1):
        est, w = median_ms(cov)
        cov_w = w if cov else median_ms(True)[1]
    p = statistics.median(pf_ms)
    return {"nodes": f.n_nodes, "formulation": type(est).__name__, "covariance": cov,
            "wls_ms_median": round(w, 2), "powerflow_ms_median": round(p, 3),
            "wls_vs_powerflow_ratio": round(w / p, 1),
            "wls_with_sigmas_ms_median": round(cov_w, 2)}


@bench("feeders", opt_in=True)
def bench_feeders(model_dir: Path) -> dict[str, Any]:
    """WLS ms and the ratio to one power flow, per imported test feeder, by node count."""
    root = Path(os.environ.get("DSSE_BENCH_FEEDERS", "data/feeders"))
    rows = {}
    for folder in sorted(p for p in root.iterdir() if (p / "feeder.json").is_file()) \
            if root.is_dir() else []:
        try:
            rows[folder.name] = _one(folder)
        except DsseError as exc:  # a feeder that fails says why, the others are measured
            rows[folder.name] = {"nodes": 0, "error": str(exc)}
    table = sorted(rows.items(), key=lambda kv: kv[1]["nodes"])
    return {"feeders_wls": dict(table),
            "feeders_wls_ms_by_nodes": [[r["nodes"], r["wls_ms_median"]] for _, r in table
                                        if "wls_ms_median" in r]}
