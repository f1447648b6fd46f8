"""WLS on field feeders: taps, capacitors and switches as state, loops, DERs, and the
sparse formulation, each checked against OpenDSS's solution (noiseless snapshots)."""

from __future__ import annotations

import numpy as np
import opendssdirect as dss
import pytest

from grid.errors import InvalidMeasurement
from grid.feeder import Feeder
from grid.measurements import feeder_state, load_scenario, make_plan, parse_snapshot
from grid.wls import SparseWlsEstimator, estimate_wls, estimator_for, forget_estimators
from tests.feeders import write_field_feeder
from training.opendss import PowerFlow, import_feeder


@pytest.fixture(scope="module")
def field(tmp_path_factory):
    path = write_field_feeder(tmp_path_factory.mktemp("wlsfield"))
    return Feeder(import_feeder(path, ["sourcebus", "m1"]))


def solved(f: Feeder, changes: dict) -> tuple[np.ndarray, list]:
    """OpenDSS's solution at a state, and its noiseless scenario-1 snapshot."""
    st = f.state_with(changes)
    pf = PowerFlow(f)
    dss.Text.Command("Set Tolerance=1e-12")
    pf.set_state(st)
    pf.solve()
    plan = make_plan(f, load_scenario("1"))
    v, vals, sig = pf.sample(plan, state=st)
    return v, plan.to_measurements(vals, sig)


def errors(est_v: np.ndarray, v: np.ndarray) -> tuple[float, float]:
    return (float(np.abs(np.abs(est_v) - np.abs(v)).max()),
            float(np.abs(np.degrees(np.angle(est_v * np.conj(v)))).max()))


# Every state keeps the three-phase loads within their Vminpu..Vmaxpu band: beyond it
# OpenDSS serves a constant-power load as a constant impedance, which the phase-split rows
# (the load model's exponents) do not follow (the test after this one).
@pytest.mark.parametrize("changes", [
    {},
    {"ltc": 1, "crega": 4, "cregb": -2, "cregc": 5},
    {"c1": 0, "swring": False, "cregb": 6},
    {"swopen": True, "ltc": 7},
])
def test_wls_is_exact_at_each_state(field, changes):
    v, ms = solved(field, changes)
    est = estimate_wls(field, ms)
    dvm, dva = errors(est.v_pu, v)
    assert dvm < 1e-6 and dva < 1e-4
    assert est.wls.chi2_passed
    assert feeder_state(field, ms) == field.state_with(changes)


def test_beyond_its_voltage_band_a_load_breaks_the_phase_split_and_the_answer_shows_it(field):
    # crega 9 puts phase a of the three-phase loads at 1.063 p.u., above their Vmaxpu
    # (1.05). With Kirchhoff's law held to 1e-8 p.u. of current, the split rows' model
    # error cannot hide in invented injections beside a stiff element: it shows
    v, ms = solved(field, {"crega": 9})
    est = estimate_wls(field, ms)
    dvm, _ = errors(est.v_pu, v)
    assert 1e-4 < dvm < 5e-3
    assert est.wls.objective > 1.0  # not the noiseless fit of a consistent model


def test_the_reported_state_is_what_makes_it_exact(field):
    v, ms = solved(field, {"crega": 10, "ltc": -5})
    stale = [m for m in ms if m.kind != "tap_position"]  # taps not reported: imported ones
    dvm, _ = errors(estimate_wls(field, stale).v_pu, v)
    assert dvm > 1e-3


def test_estimators_are_cached_by_state(field):
    _, a = solved(field, {"crega": 2})
    _, b = solved(field, {"crega": 3})
    assert estimator_for(field, a) is estimator_for(field, a)
    assert estimator_for(field, a) is not estimator_for(field, b)
    assert isinstance(estimator_for(field, a), SparseWlsEstimator)  # regulators: sparse
    kept = estimator_for(field, a)
    forget_estimators(field)
    assert estimator_for(field, a) is not kept


def test_sparse_and_reduced_agree_on_a_feeder_both_take(field):
    import tempfile
    from pathlib import Path

    from tests.feeders import write_generated_feeder

    path = write_generated_feeder(Path(tempfile.mkdtemp()))
    f = Feeder(import_feeder(path, ["src", "m3"]))
    pf = PowerFlow(f)
    dss.Text.Command("Set Tolerance=1e-12")
    pf.solve()
    plan = make_plan(f, load_scenario("1"))
    _v, vals, sig = pf.sample(plan, np.random.default_rng(3))
    ms = plan.to_measurements(vals, sig)
    red = estimate_wls(f, ms, formulation="reduced")
    spa = estimate_wls(f, ms, formulation="sparse")
    # the sparse system holds Kirchhoff's law to a relative 1e-8 (not exactly) in the rows
    # its stiff elements enter: against noisy measurements that leaves a few 1e-6 p.u.,
    # far below the noise (~1e-3)
    np.testing.assert_allclose(spa.v_pu, red.v_pu, atol=1e-5)
    np.testing.assert_allclose(spa.sigma_vm_pu, red.sigma_vm_pu, rtol=1e-3)
    assert spa.wls.objective == pytest.approx(red.wls.objective, rel=2e-2)
    assert spa.wls.degrees_of_freedom == red.wls.degrees_of_freedom


def test_the_kirchhoff_basis_gives_the_covariance_of_an_orthonormal_one(field):
    import scipy.linalg as sla

    _v, ms = solved(field, {"crega": 5, "ltc": 1})
    est = estimator_for(field, ms)
    basis = est._kirchhoff_null
    assert np.abs(est.c_real @ basis).max() < 1e-9
    assert basis.shape[1] == est.c_real.shape[1] - np.linalg.matrix_rank(est.c_real.toarray())
    a = est.estimate(ms)
    est.__dict__["_kirchhoff_null"] = sla.null_space(est.c_real.toarray())
    b = est.estimate(ms)
    np.testing.assert_allclose(a.sigma_vm_pu, b.sigma_vm_pu, rtol=2e-3)
    np.testing.assert_allclose(a.sigma_va_deg, b.sigma_va_deg, rtol=2e-3)


def test_discrete_measurements_are_checked(field):
    body = {"measurements": [
        {"id": "t1", "type": "tap_position", "element": "RegControl.crega", "tap": 40},
        {"id": "t2", "type": "tap_position", "element": "nosuch", "tap": 1},
        {"id": "c1", "type": "capacitor_state", "element": "Capacitor.c1", "closed": 2},
        {"id": "s1", "type": "switch_state", "element": "Line.swopen", "closed": "yes"},
        {"id": "s2", "type": "switch_state", "element": "Capacitor.c1", "closed": True},
        {"id": "t3", "type": "tap_position", "element": "crega", "tap": 1.5},
    ]}
    with pytest.raises(InvalidMeasurement) as exc:
        parse_snapshot(field, body)
    text = "\n".join(exc.value.problems)
    for part in ("tap 40 outside RegControl.crega's range -16..16", "unknown regulator 'nosuch'",
                 "2 closed steps outside Capacitor.c1's 0..1", "'closed' must be true or false",
                 "unknown switch 'Capacitor.c1'", "'tap' must be a whole number"):
        assert part in text
    ok = parse_snapshot(field, {"measurements": [
        {"id": "t1", "type": "tap_position", "element": "Transformer.rega", "tap": -3},
        {"id": "c1", "type": "capacitor_state", "element": "c1", "closed": False},
        {"id": "s1", "type": "switch_state", "element": "swring", "closed": False}]})
    st = feeder_state(field, ok)
    assert st.taps[1] == -3 and st.capacitors == (0,) and st.switches == (False, False)
    assert ok[2].to_json() == {"id": "s1", "type": "switch_state", "element": "Line.swring",
                               "closed": False}


def test_sigmas_beyond_the_basis_come_from_the_selected_inverse(field, monkeypatch):
    """Where the dense Kirchhoff basis would not fit, the sigmas come from the selected
    inverse of the exact-constraint augmented matrix: the same sigmas."""
    from grid import wls

    _v, ms = solved(field, {})
    est = estimator_for(field, ms)
    e = est.estimate(ms)
    assert e.sigma_vm_pu is not None and e.warnings == []
    monkeypatch.setattr(wls, "_SPARSE_BASIS_MAX_ENTRIES", 10)
    big = wls.make_estimator(field, ms, state=est.state)
    assert big._kirchhoff_null is None
    e2 = big.estimate(ms)
    assert e2.warnings == [] and e2.wls.chi2_passed
    np.testing.assert_allclose(e2.sigma_vm_pu, e.sigma_vm_pu, rtol=1e-3)
    np.testing.assert_allclose(e2.sigma_va_deg, e.sigma_va_deg, rtol=1e-3)
    np.testing.assert_array_equal(e2.v_pu, e.v_pu)  # the estimate itself is untouched
    # the normalized residuals: every row's there, the largest residuals' here
    assert e2.wls.largest_normalized_residual >= e.wls.largest_normalized_residual * (1 - 1e-3)
    if e2.wls.largest_residual_id == e.wls.largest_residual_id:
        assert e2.wls.largest_normalized_residual == pytest.approx(
            e.wls.largest_normalized_residual, rel=1e-3)


def test_the_kept_column_order_changes_no_answer(field, monkeypatch):
    """The second estimate of a snapshot factors in the first's kept column order: the
    same answer to the bit as factoring with the ordering each time."""
    from grid import wls

    monkeypatch.setattr(wls, "_SPARSE_BASIS_MAX_ENTRIES", 10)  # the exact system too
    _v, ms = solved(field, {})
    est = wls.make_estimator(field, ms, state=estimator_for(field, ms).state)
    first = est.estimate(ms)
    assert all(pattern.order is not None for pattern in est._patterns.values())
    assert len(est._patterns) == 2
    kept = est.estimate(ms)
    monkeypatch.setattr(wls._AugmentedPattern, "factor", lambda self, a: wls.spla.splu(a))
    fresh = est.estimate(ms)
    for e in (kept, fresh):
        np.testing.assert_array_equal(e.v_pu, first.v_pu)
        np.testing.assert_array_equal(e.sigma_vm_pu, first.sigma_vm_pu)


def test_an_answer_without_sigmas_says_why(field, monkeypatch):
    from grid import wls

    _v, ms = solved(field, {})
    monkeypatch.setattr(wls, "_SPARSE_BASIS_MAX_ENTRIES", 10)
    monkeypatch.setattr(wls.SparseWlsEstimator, "_selected_covariance",
                        lambda self, h, v: None)
    est = wls.make_estimator(field, ms, state=estimator_for(field, ms).state)
    e = est.estimate(ms)
    assert e.sigma_vm_pu is None and e.wls.chi2_passed  # the test stays, the sigmas go
    (w,) = e.warnings
    assert w["code"] == "no_sigmas" and "singular" in w["message"]


def test_kirchhoff_holds_beside_stiff_switches_on_noisy_snapshots(field):
    """No injection is invented at a switch's ends to fit the noise (1e-8 p.u., not 1e-2)."""
    f = field
    st = f.state_with({})
    pf = PowerFlow(f)
    pf.set_state(st)
    pf.solve()
    plan = make_plan(f, load_scenario("1"))
    for seed in range(3):
        _v, vals, sig = pf.sample(plan, np.random.default_rng(seed), state=st)
        ms = plan.to_measurements(vals, sig)
        est = estimator_for(f, ms)
        snap = est._snapshot(ms)
        sol = est._solve(snap, est._start(snap, None), np.ones(est.n_rows))
        u = sol.u.view(complex)
        net, cons = est.net, est.cons_nodes
        kcl = net.y[cons] @ u[:net.n] - net.inc[cons] @ u[net.n:]
        assert np.abs(kcl).max() < 1e-6


@pytest.mark.parametrize(("load_model", "exponents"), [
    ("model=1", None),
    ("model=2", None),
    ("model=5", None),
    ("model=4", (1.0, 2.0)),  # OpenDSS's default CVR factors
    ("model=4 cvrwatts=0.8 cvrvars=3", (0.8, 3.0)),  # EPRI ckt5's and ckt24's
])
def test_a_three_phase_load_splits_by_its_own_model(tmp_path, load_model, exponents):
    from tests.feeders import write_generated_feeder

    path = write_generated_feeder(tmp_path)
    text = path.read_text()
    wye = "New Load.w3 bus1=m2 phases=3 conn=wye model=1"
    assert wye in text
    path.write_text(text.replace(wye, f"New Load.w3 bus1=m2 phases=3 conn=wye {load_model}"))
    f = Feeder(import_feeder(path, ["m3"]))
    w3 = f.load_by_name["w3"]
    if exponents is not None:
        assert (w3.cvr_watts, w3.cvr_vars) == exponents
    pf = PowerFlow(f)
    dss.Text.Command("Set Tolerance=1e-12")
    pf.solve()
    plan = make_plan(f, load_scenario("1"))
    v, vals, sig = pf.sample(plan)
    est = estimate_wls(f, plan.to_measurements(vals, sig))
    dvm, dva = errors(est.v_pu, v)
    assert dvm < 1e-7 and dva < 1e-5
    assert est.wls.objective < 1e-6
