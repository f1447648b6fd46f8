"""``dsse bench`` figures of the WLS estimator.

``wls_ms_median``: one scenario-1 snapshot of the feeder as the service parses it (a
:class:`~grid.measurements.MeasurementBlock`), estimated from the flat start (statistics
and bad-data test included) with the default, structured gain, BLAS limited to one thread:
the median over interleaved rounds of each round's median of 100 repeats.
``wls_exact_gain_ms_median``: the same snapshot with the dense exact gain (``gain="exact"``),
what the structured gain saves, and ``wls_structured_vs_exact_max_dv_pu`` how far the two
answers are apart (both stop within ``tolerance_pu`` of the same estimate).
``wls_vs_powerflow_ratio``:
per round, that time over one OpenDSS power flow of the same feeder (set every load,
solve, read the voltages; the tolerance the project's simulation uses) measured right
after it, and the median over rounds. ``wls_batch_ms_per_snapshot``:
:meth:`grid.wls.WlsEstimator.estimate_batch` over 100 snapshots of one measurement set
(different noise), per snapshot.
"""

from __future__ import annotations

import statistics
import time
from pathlib import Path
from typing import Any

import numpy as np

from dsse.bench import bench
from grid.util import median_ms

REPEATS = 100
ROUNDS = 5
BATCH = 100
STEP = 17000  # a 15-minute step in the middle of the year


@bench("wls")
def bench_wls(model_dir: Path) -> dict[str, Any]:
    """WLS time per snapshot, against an OpenDSS power flow of the same feeder."""
    import opendssdirect as dss

    from dsse.cmd_estimate import one_blas_thread
    from grid.measurements import MeasurementLayout, load_scenario, make_plan
    from grid.wls import WlsEstimator, estimate_wls
    from training.opendss import PowerFlow
    from training.profiles import make_profiles
    from training.simulate import TOLERANCE
    from training.snapshots import noise_rng, step_truth

    feeder, truth = step_truth(model_dir, STEP)
    plan = make_plan(feeder, load_scenario("1"))
    reps = BATCH
    vals, sigs = plan.sample(np.repeat(truth.voltages_pu, reps, axis=0),
                             np.repeat(truth.pmu_currents_a, reps, axis=0),
                             np.repeat(truth.load_p_kw, reps, axis=0),
                             np.repeat(truth.load_q_kvar, reps, axis=0), noise_rng(0, STEP))
    snapshots = [plan.to_measurements(vals[k], sigs[k]) for k in range(reps)]
    # the snapshot as the service parses it: a layout and two rows of numbers
    layout = MeasurementLayout(snapshots[0])
    one = layout.block(np.asarray([v for m in snapshots[0] for v in m.values]),
                       np.asarray([s for m in snapshots[0] for s in m.sigmas]))
    profiles = make_profiles(feeder)
    p_kw = profiles.p_kw[STEP:STEP + 64]
    q_kvar = profiles.q_kvar[STEP:STEP + 64]
    pf = PowerFlow(feeder)
    dss.Text.Command(f"Set Tolerance={TOLERANCE}")
    state = {"k": 0}

    def power_flow() -> None:
        k = state["k"] = (state["k"] + 1) % len(p_kw)
        pf.set_loads(p_kw[k], q_kvar[k])
        pf.solve()
        pf.voltages_v()

    with one_blas_thread():
        est = estimate_wls(feeder, one)  # builds and caches the estimator
        power_flow()
        exact = estimate_wls(feeder, one, gain="exact")
        wls_rounds: list[float] = []
        exact_rounds: list[float] = []
        pf_rounds: list[float] = []
        # interleaved rounds, so that a busy spell of the (shared) machine hits all three
        for _ in range(ROUNDS):
            wls_rounds.append(median_ms(lambda: estimate_wls(feeder, one), REPEATS))
            exact_rounds.append(median_ms(lambda: estimate_wls(feeder, one, gain="exact"),
                                          REPEATS // 4))
            pf_rounds.append(median_ms(power_flow, REPEATS))
        estimator = WlsEstimator(feeder, one)
        batch_runs = []
        for _ in range(ROUNDS):
            t0 = time.perf_counter()
            estimator.estimate_batch(snapshots)
            batch_runs.append((time.perf_counter() - t0) * 1e3 / len(snapshots))
    ratios = [w / p for w, p in zip(wls_rounds, pf_rounds, strict=True)]
    d = est.wls
    return {
        "wls_ms_median": round(statistics.median(wls_rounds), 3),
        "wls_vs_powerflow_ratio": round(statistics.median(ratios), 3),
        "wls_batch_ms_per_snapshot": round(statistics.median(batch_runs), 3),
        "wls_powerflow_ms_median": round(statistics.median(pf_rounds), 3),
        "wls_exact_gain_ms_median": round(statistics.median(exact_rounds), 3),
        "wls_structured_vs_exact_max_dv_pu": float(np.abs(est.v_pu - exact.v_pu).max()),
        "wls_iterations": d.iterations if d else None,
        "wls_state_size": estimator.n_state,
        "wls_measurement_rows": estimator.n_rows,
    }
