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

``dsse bench --only wls --feeder DIR`` measures an imported, simulated feeder folder
instead: up to ``FOLDER_SNAPSHOTS`` of its stored steps (spread over the simulation;
``FOLDER_SNAPSHOTS_LARGE`` above 1,500 nodes), each a noisy scenario-1 snapshot in the
step's own taps, capacitors and switches as the service parses it, timed once in each
of ``ROUNDS`` rounds right after an untimed estimate of it (which builds its state's
estimator or finds it in the cache, which keeps the latest 64, as the service does);
``wls_ms_median`` is the median over snapshots of each snapshot's median, the ratio's
power flow sets the step's load powers, solves and reads the voltages.
``wls_new_state_ms_median``: each snapshot once more with the feeder's estimators dropped
before it, as a state the service has not seen.
``wls_stream_ms_median`` and ``_mean``: as many consecutive steps from the middle of the
simulation, in order, after the as many steps before them (untimed, from an empty
cache): what a SCADA posting every step costs, state changes included
(``wls_stream_states`` states among them).
"""

from __future__ import annotations

import statistics
import time
from pathlib import Path
from typing import Any

import numpy as np

from dsse.bench import bench
from grid.errors import DsseError
from grid.util import median_ms

REPEATS = 100
ROUNDS = 5
BATCH = 100
STEP = 17000  # a 15-minute step in the middle of the year
FOLDER_SNAPSHOTS = 100
FOLDER_SNAPSHOTS_LARGE = 10  # above _LARGE_NODES nodes an estimate takes about a second
_LARGE_NODES = 1500


@bench("wls", feeder=True)
def bench_wls(model_dir: Path, feeder: Path | None = None) -> dict[str, Any]:
    """WLS time per snapshot, against an OpenDSS power flow of the same feeder."""
    if feeder is not None:
        return bench_wls_folder(feeder)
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


def bench_wls_folder(folder: Path) -> dict[str, Any]:
    """The wls figures of an imported, simulated feeder folder (its scenario-1 snapshots).

    Raises:
        DsseError: the folder has no simulated truth, or one of another feeder version.
    """
    import opendssdirect as dss

    from dsse.bench import parsed
    from dsse.cmd_estimate import one_blas_thread
    from grid.feeder import Feeder
    from grid.measurements import MeasurementLayout, feeder_state, load_scenario, make_plan
    from grid.wls import estimate_wls, estimator_for, forget_estimators
    from training.opendss import PowerFlow
    from training.simulate import TOLERANCE, Truth
    from training.snapshots import noise_rng, truth_states

    f = Feeder.load(folder)
    truth = Truth.load(folder)
    if truth.metadata.get("feeder_sha256") != f.sha256:
        raise DsseError(f"{folder}: the simulated truth is of another version of the feeder; "
                        f"run 'dsse simulate {folder}' again")
    cap = FOLDER_SNAPSHOTS_LARGE if f.n_nodes > _LARGE_NODES else FOLDER_SNAPSHOTS
    rows = np.unique(np.linspace(0, truth.steps - 1, min(cap, truth.steps)).astype(int))
    plan = make_plan(f, load_scenario("1"))
    layout: MeasurementLayout | None = None

    def snapshot(k: int) -> Any:
        nonlocal layout
        sl = slice(k, k + 1)
        vals, sig = plan.sample(truth.voltages_pu[sl], truth.pmu_currents_a[sl],
                                truth.load_p_kw[sl], truth.load_q_kvar[sl],
                                noise_rng(0, k), states=truth_states(truth, sl))
        ms = plan.to_measurements(vals[0], sig[0])
        layout = layout or MeasurementLayout(ms)  # one layout, as the service interns it
        return parsed(ms, layout)

    snapshots = [snapshot(int(k)) for k in rows]
    # a stretch of consecutive steps from the middle, after the stretch before it
    n_stream = min(cap, truth.steps // 2)
    first = truth.steps // 2
    before = [snapshot(k) for k in range(first - n_stream, first)]
    consecutive = [snapshot(k) for k in range(first, first + n_stream)]
    pf = PowerFlow(f)
    dss.Text.Command(f"Set Tolerance={TOLERANCE}")
    p_kw = np.asarray(truth.load_p_kw[rows])
    q_kvar = np.asarray(truth.load_q_kvar[rows])

    def power_flow(j: int) -> float:
        pf.set_loads(p_kw[j], q_kvar[j])
        t0 = time.perf_counter()
        pf.solve()
        pf.voltages_v()
        return (time.perf_counter() - t0) * 1e3

    def timed(ms: Any) -> float:
        t0 = time.perf_counter()
        estimate_wls(f, ms)
        return (time.perf_counter() - t0) * 1e3

    with one_blas_thread():
        iterations = []
        wls = np.zeros((ROUNDS, len(snapshots)))
        flows = np.zeros((ROUNDS, len(snapshots)))
        for r in range(ROUNDS):
            for j, ms in enumerate(snapshots):
                # its state's estimator in the cache (which keeps the latest 64 of them)
                untimed = estimate_wls(f, ms)
                if r == 0:
                    iterations.append(untimed.wls)
                wls[r, j] = timed(ms)
                flows[r, j] = power_flow(j)
        new_state = []
        for ms in snapshots:
            forget_estimators(f)
            new_state.append(timed(ms))
        forget_estimators(f)
        for ms in before:  # the cache as the stretch before leaves it
            estimate_wls(f, ms)
        stream = [timed(ms) for ms in consecutive]
        stream_states = len({feeder_state(f, ms) for ms in consecutive})
    per_snapshot = np.median(wls, axis=0)
    per_flow = np.median(flows, axis=0)
    est = estimator_for(f, snapshots[0])
    return {
        "wls_feeder": f.name,
        "wls_nodes": f.n_nodes,
        "wls_snapshots": len(snapshots),
        "wls_formulation": type(est).__name__,
        "wls_ms_median": round(float(np.median(per_snapshot)), 3),
        "wls_vs_powerflow_ratio": round(float(np.median(per_snapshot / per_flow)), 3),
        "wls_powerflow_ms_median": round(float(np.median(per_flow)), 3),
        "wls_new_state_ms_median": round(float(np.median(new_state)), 3),
        "wls_stream_ms_median": round(float(np.median(stream)), 3),
        "wls_stream_ms_mean": round(float(np.mean(stream)), 3),
        "wls_stream_steps": len(stream),
        "wls_stream_states": stream_states,
        "wls_iterations": int(np.median([d.iterations for d in iterations if d])),
        "wls_state_size": est.n_state,
        "wls_measurement_rows": est.n_rows,
    }
