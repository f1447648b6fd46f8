"""``dsse bench --only nodes``: WLS milliseconds a snapshot against the node count.

Rows: IEEE 123 as the lab study ships it (the bench's model folder, ``models/ieee123``),
the generated all-three-phase 121-bus feeder (:mod:`training.synthetic`), and EPRI ckt5
and IEEE 8500 from ``DSSE_BENCH_FEEDERS`` (default ``data/feeders``, written by ``dsse
feeder-table --only ckt5 --only ieee8500``; a feeder not found there is listed in
``nodes_missing``). Each row: a noisy scenario-1 snapshot (noise seed 7) of one OpenDSS
power flow at the feeder's imported point, as the service parses it, estimated through
:func:`grid.wls.estimate_wls` with BLAS on one thread, once untimed (the estimator is
built and cached) and then ``REPEATS`` times (``REPEATS_LARGE`` above 1,500 nodes): the
median with the default options (sigmas, chi-square and bad-data test; where its
Kirchhoff basis would exceed 4 million numbers the sparse formulation's sigmas come from
the selected inverse of its exact-constraint augmented matrix) and without covariance.
``nodes_loglog_slope`` is the least-squares slope of log ms against log nodes over the
rows (1: linear, 3: cubic). The small feeders' default is the dense reduced formulation,
an order of magnitude faster there than the sparse one the large feeders need, so each row
also times the sparse formulation (``sparse_ms``, ``sparse_nocov_ms``; the default's
figures where that is already sparse), and ``nodes_loglog_slope_sparse`` is how the sparse
algebra alone grows with the node count.
"""

from __future__ import annotations

import os
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from dsse.bench import bench, parsed

REPEATS = 30
REPEATS_LARGE = 5
_LARGE_NODES = 1500
PUBLIC_FEEDERS = ("ckt5", "ieee8500")


def wls_row(folder: Path) -> dict[str, Any]:
    """One feeder folder's WLS times (default options and without covariance)."""
    from threadpoolctl import threadpool_limits

    from dsse.bench_feeders import nominal_snapshot
    from grid.wls import SparseWlsEstimator, estimate_wls, estimator_for

    f, _pf, listed = nominal_snapshot(folder)
    ms = parsed(listed)
    repeats = REPEATS_LARGE if f.n_nodes > _LARGE_NODES else REPEATS

    def median_ms(**options: Any) -> float:
        estimate_wls(f, ms, **options)  # the estimator built and cached, untimed
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            estimate_wls(f, ms, **options)
            times.append((time.perf_counter() - t0) * 1e3)
        return round(statistics.median(times), 3)

    with threadpool_limits(1):
        est = estimate_wls(f, ms)
        row: dict[str, Any] = {
            "nodes": f.n_nodes, "formulation": type(estimator_for(f, ms)).__name__,
            "sigmas": est.sigma_vm_pu is not None,
            "iterations": est.wls.iterations if est.wls else None,
            "wls_ms": median_ms(covariance=True), "wls_nocov_ms": median_ms(covariance=False)}
        if row["formulation"] == SparseWlsEstimator.__name__:
            row["sparse_ms"], row["sparse_nocov_ms"] = row["wls_ms"], row["wls_nocov_ms"]
        else:
            row["sparse_ms"] = median_ms(covariance=True, formulation="sparse")
            row["sparse_nocov_ms"] = median_ms(covariance=False, formulation="sparse")
    row["repeats"] = repeats
    return row


def loglog_slope(nodes: list[int], ms: list[float]) -> float | None:
    """Least-squares slope of log(ms) against log(nodes); None below two distinct sizes."""
    if len(set(nodes)) < 2:
        return None
    return float(np.polyfit(np.log(nodes), np.log(ms), 1)[0])


@bench("nodes", opt_in=True)
def bench_nodes(model_dir: Path) -> dict[str, Any]:
    """WLS ms against nodes: IEEE 123 (lab), the generated feeder, EPRI ckt5, IEEE 8500."""
    from training.synthetic import import_synthetic_feeder

    rows: dict[str, dict[str, Any]] = {"ieee123": wls_row(Path(model_dir))}
    with tempfile.TemporaryDirectory(prefix="dsse-nodes-") as tmp:
        syn = import_synthetic_feeder(Path(tmp))
        rows[syn.name] = wls_row(Path(tmp))
    root = Path(os.environ.get("DSSE_BENCH_FEEDERS", "data/feeders"))
    missing = []
    for name in PUBLIC_FEEDERS:
        if (root / name / "feeder.json").is_file():
            rows[name] = wls_row(root / name)
        else:
            missing.append(name)
    table = dict(sorted(rows.items(), key=lambda kv: kv[1]["nodes"]))
    nodes = [r["nodes"] for r in table.values()]
    out: dict[str, Any] = {
        "nodes_wls": table,
        "nodes_wls_ms_by_nodes": [[r["nodes"], r["wls_ms"]] for r in table.values()],
        "nodes_loglog_slope": _round(loglog_slope(nodes, [r["wls_ms"] for r in table.values()])),
        "nodes_loglog_slope_nocov": _round(
            loglog_slope(nodes, [r["wls_nocov_ms"] for r in table.values()])),
        "nodes_loglog_slope_sparse": _round(
            loglog_slope(nodes, [r["sparse_ms"] for r in table.values()])),
        "nodes_loglog_slope_sparse_nocov": _round(
            loglog_slope(nodes, [r["sparse_nocov_ms"] for r in table.values()])),
    }
    if missing:
        out["nodes_missing"] = {
            "feeders": missing,
            "hint": f"not under {root}: dsse feeder-table "
                    + " ".join(f"--only {m}" for m in missing) + f" --out {root}"}
    return out


def _round(x: float | None) -> float | None:
    return None if x is None else round(x, 3)
