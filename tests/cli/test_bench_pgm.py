"""power-grid-model's estimate of the generated feeder against ours and the OpenDSS truth,
and the conversion's refusals."""

from __future__ import annotations

import numpy as np
import pytest

from grid.errors import FeederError

pgm = pytest.importorskip(
    "power_grid_model", reason="power-grid-model (the bench extra, pip install -e '.[bench]') "
                               "is not installed")


@pytest.fixture(scope="module")
def case(tmp_path_factory):
    import opendssdirect as dss

    from grid.measurements import load_scenario, make_plan
    from training.opendss import PowerFlow
    from training.simulate import TOLERANCE
    from training.synthetic import import_synthetic_feeder

    f = import_synthetic_feeder(tmp_path_factory.mktemp("syn121"))
    pf = PowerFlow(f)
    dss.Text.Command(f"Set Tolerance={TOLERANCE}")
    pf.solve()
    plan = make_plan(f, load_scenario("1"))
    truth, vals, sig = pf.sample(plan, None)
    _t, nvals, nsig = pf.sample(plan, np.random.default_rng(3))
    return f, truth, plan.to_measurements(vals, sig), plan.to_measurements(nvals, nsig)


def _pgm_estimate(f, ms, method):
    from power_grid_model import ComponentType, PowerGridModel

    from dsse.bench_pgm import pgm_feeder, pgm_sensors, pgm_voltages

    pf = pgm_feeder(f)
    model = PowerGridModel({**pf.input, **pgm_sensors(f, pf, ms)})
    out = model.calculate_state_estimation(symmetric=False, calculation_method=method,
                                           error_tolerance=1e-8, max_iterations=30)
    assert np.all(out[ComponentType.node]["energized"] == 1)
    return pgm_voltages(f, pf, out[ComponentType.node])


@pytest.mark.parametrize("method", ["newton_raphson", "iterative_linear"])
def test_pgm_matches_our_wls_on_noiseless_measurements(case, method):
    from power_grid_model import CalculationMethod

    from grid.wls import estimate_wls

    f, truth, exact, _noisy = case
    ours = estimate_wls(f, exact).v_pu
    theirs = _pgm_estimate(f, exact, CalculationMethod[method])
    assert np.abs(ours - truth).max() < 1e-8  # within the estimator's tolerance_pu
    assert np.abs(theirs - ours).max() < 1e-6


def test_pgm_power_flow_of_the_converted_feeder_is_opendss(case):
    from power_grid_model import ComponentType, PowerGridModel

    from dsse.bench_pgm import pgm_feeder, pgm_voltages

    f, truth, _exact, _noisy = case
    pf = pgm_feeder(f)
    out = PowerGridModel(pf.input).calculate_power_flow(symmetric=False, error_tolerance=1e-10)
    # OpenDSS's source has an impedance (MVAsc 2e6) that power-grid-model's stiff one lacks
    assert np.abs(pgm_voltages(f, pf, out[ComponentType.node]) - truth).max() < 2e-5


def test_noisy_snapshot_both_estimators_close_to_truth(case):
    from power_grid_model import CalculationMethod

    from grid.wls import estimate_wls

    f, truth, _exact, noisy = case
    ours = np.abs(estimate_wls(f, noisy).v_pu - truth).max()
    theirs = np.abs(_pgm_estimate(f, noisy, CalculationMethod.newton_raphson) - truth).max()
    assert ours < 0.02 and theirs < 0.02
    assert 0.33 < ours / theirs < 3.0


def test_conversion_refuses_single_phase_buses(ieee123):
    from dsse.bench_pgm import pgm_feeder

    with pytest.raises(FeederError, match=r"cannot be modelled for power-grid-model: .*phases"):
        pgm_feeder(ieee123)
