"""The WLS state estimator against OpenDSS power flows.

Noiseless snapshots must give the power-flow state (IEEE 123 across the year, and
generated feeders with wye, delta and three-phase delta loads, laterals, two loads on
one node and a transformer); unobservable snapshots must name the right nodes; a gross
PMU error must be found and removed; and with scenario-1 noise the reported standard
deviations must match the actual errors (a chi-square test per node).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Iterator, Sequence

import numpy as np
import pytest
from scipy import stats

import grid.wls as wls  # loads the BLAS before the fixture below limits it
from grid.errors import ConvergenceError, InvalidMeasurement, NotObservableError
from grid.feeder import Feeder
from grid.measurements import (
    Measurement,
    MeasurementLayout,
    MeasurementPlan,
    load_scenario,
    make_plan,
)
from grid.wls import WlsEstimator, estimate_wls, estimate_wls_batch
from tests.feeders import write_generated_feeder

STEPS = (0, 8000, 17000, 26000, 34000)  # operating points across the year
VM_TOL_PU = 1e-6
VA_TOL_DEG = 1e-4


@pytest.fixture(scope="module", autouse=True)
def _one_blas_thread() -> Iterator[None]:
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=1, user_api="blas"):
        yield


@pytest.fixture(scope="module")
def truth123(ieee123):
    from training.simulate import solve_steps

    return solve_steps(ieee123, list(STEPS))


@pytest.fixture(scope="module", params=[7, 11], ids=["gen7", "gen11"])
def generated(request, tmp_path_factory):
    from training.opendss import import_feeder
    from training.simulate import solve_steps

    dss = write_generated_feeder(tmp_path_factory.mktemp(f"gen{request.param}"),
                                 seed=request.param)
    feeder = Feeder(import_feeder(dss, ["src", "m3"]))
    return feeder, solve_steps(feeder, [0, 9000, 21000])


def snapshot(plan: MeasurementPlan, truth, row: int,
             rng: np.random.Generator | None = None) -> list[Measurement]:
    vals, sigs = plan.sample(truth.voltages_pu[row], truth.pmu_currents_a[row],
                             truth.load_p_kw[row], truth.load_q_kvar[row], rng)
    return plan.to_measurements(vals[0], sigs[0])


def errors(v_est: np.ndarray, v_true: np.ndarray) -> tuple[float, float]:
    dvm = float(np.abs(np.abs(v_est) - np.abs(v_true)).max())
    dva = float(np.abs(np.degrees(np.angle(v_est / v_true))).max())
    return dvm, dva


def without(ms: Sequence[Measurement], ids: Sequence[str]) -> list[Measurement]:
    assert set(ids) <= {m.id for m in ms}
    return [m for m in ms if m.id not in ids]


# --- exactness ------------------------------------------------------------------------------


@pytest.mark.parametrize("row", range(len(STEPS)), ids=[f"step{s}" for s in STEPS])
def test_noiseless_ieee123_gives_the_power_flow_state(ieee123, truth123, row):
    plan = make_plan(ieee123, load_scenario("1"))
    est = estimate_wls(ieee123, snapshot(plan, truth123, row))
    dvm, dva = errors(est.v_pu, truth123.voltages_pu[row])
    assert dvm <= VM_TOL_PU
    assert dva <= VA_TOL_DEG
    assert est.method == "wls"
    assert est.wls.chi2_passed and est.wls.objective < 1e-3
    assert est.wls.bad_data_removed == []
    assert est.wls.degrees_of_freedom > 0


@pytest.mark.parametrize("row", range(3))
def test_noiseless_generated_feeder_gives_the_power_flow_state(generated, row):
    feeder, truth = generated
    delta = [ld for ld in feeder.loads if ld.conn == "delta"]
    assert any(len(ld.terminals) == 3 for ld in delta)  # a three-phase delta load
    assert any(len(ld.terminals) == 1 for ld in delta)  # a single-phase delta load
    shared = [ld.nodes for ld in feeder.loads if ld.conn == "wye" and len(ld.nodes) == 1]
    assert len(shared) > len(set(shared))  # two loads on one node
    assert any(b.kind == "transformer" for b in feeder.branches)
    plan = make_plan(feeder, load_scenario("1"))
    est = estimate_wls(feeder, snapshot(plan, truth, row))
    dvm, dva = errors(est.v_pu, truth.voltages_pu[row])
    assert dvm <= VM_TOL_PU
    assert dva <= VA_TOL_DEG


def test_voltage_magnitude_measurements_and_noiseless_exactness(generated):
    feeder, truth = generated
    sc = dataclasses.replace(load_scenario("1"), voltage_magnitude_nodes=("m5.a", "s2.c"))
    plan = make_plan(feeder, sc)
    ms = snapshot(plan, truth, 1)
    assert sum(m.kind == "voltage_magnitude" for m in ms) == 2
    dvm, dva = errors(estimate_wls(feeder, ms).v_pu, truth.voltages_pu[1])
    assert dvm <= VM_TOL_PU and dva <= VA_TOL_DEG


def test_jacobian_matches_finite_differences(generated):
    feeder, truth = generated
    sc = dataclasses.replace(load_scenario("1"), voltage_magnitude_nodes=("m5.a",))
    plan = make_plan(feeder, sc)
    ms = snapshot(plan, truth, 0, np.random.default_rng(5))
    est = WlsEstimator(feeder, ms)
    snap = est._snapshot(ms)
    weight = np.ones(est.n_rows)[est.n_lin_rows:]
    rng = np.random.default_rng(1)
    x = est._start(snap, None) + 1e-3 * rng.standard_normal(est.n_state)

    def residual(xv: np.ndarray) -> np.ndarray:  # x interleaves Re u and Im u
        return est._nonlinear(xv.view(complex), snap, weight)[1]

    h, _ = est._nonlinear(x.view(complex), snap, weight)
    eps = 1e-7
    numeric = np.empty_like(h)
    for j in range(est.n_state):
        dx = np.zeros(est.n_state)
        dx[j] = eps
        numeric[:, j] = -(residual(x + dx) - residual(x - dx)) / (2 * eps)
    scale = np.abs(h).max(axis=1, keepdims=True)
    assert np.abs(h - numeric).max() / scale.max() < 1e-6
    assert (np.abs(h - numeric) <= 1e-5 * scale + 1e-6).all()


# --- observability --------------------------------------------------------------------------


def test_scenario3_is_not_observable_and_names_nodes(ieee123, truth123):
    plan = make_plan(ieee123, load_scenario("3"))
    with pytest.raises(NotObservableError) as info:
        estimate_wls(ieee123, snapshot(plan, truth123, 0))
    nodes = info.value.nodes
    assert nodes and set(nodes) <= set(ieee123.nodes)
    assert not any(n.split(".")[0] in ("149", "60") for n in nodes)  # the PMU buses
    assert "not observable" in str(info.value)
    assert {"2.b", "111.a"} <= set(nodes)  # removed loads' nodes with no redundancy


@pytest.mark.parametrize(("removed", "unobservable"), [
    (("load-S4c", "load-S6c"), {"4.c", "5.c", "6.c"}),
    (("load-S5c", "load-S6c"), {"6.c"}),
    (("zi-3", "load-S4c"), {"4.c"}),
    (("load-S28a", "load-S29a"), {"29.a", "29.b", "29.c", "30.a", "30.b", "30.c", "250.a",
                                  "250.b", "250.c"}),
    (("load-S2b", "load-S6c"), None),  # different phases: the PMU currents separate them
    (("load-S1a",), None),  # one unknown injection: the PMU current at 149 gives it
    (("zi-13",), None),
    (("pmu-60-va",), None),
], ids=lambda v: "+".join(v) if isinstance(v, tuple) else "")
def test_observability_names_exactly_the_undetermined_nodes(ieee123, truth123, removed,
                                                           unobservable):
    plan = make_plan(ieee123, load_scenario("1"))
    ms = without(snapshot(plan, truth123, 2), removed)
    if unobservable is None:
        dvm, dva = errors(estimate_wls(ieee123, ms).v_pu, truth123.voltages_pu[2])
        assert dvm <= VM_TOL_PU and dva <= VA_TOL_DEG
    else:
        with pytest.raises(NotObservableError) as info:
            estimate_wls(ieee123, ms)
        assert set(info.value.nodes) == unobservable


# --- bad data -------------------------------------------------------------------------------


@pytest.mark.parametrize("mid", ["pmu-149-va", "pmu-60-vb", "pmu-60-vc"])
@pytest.mark.parametrize("seed", [0, 1])
def test_gross_pmu_magnitude_error_is_found_and_removed(ieee123, truth123, mid, seed):
    plan = make_plan(ieee123, load_scenario("1"))
    ms = snapshot(plan, truth123, 1, np.random.default_rng(seed))
    k = [m.id for m in ms].index(mid)
    m = ms[k]
    ms[k] = dataclasses.replace(m, values=(m.values[0] + 20 * m.sigmas[0], m.values[1]))
    kept = estimate_wls(ieee123, ms, bad_data=False)
    assert not kept.wls.chi2_passed
    assert kept.wls.largest_residual_id == mid
    est = estimate_wls(ieee123, ms)
    assert est.wls.bad_data_removed == [mid]
    assert est.wls.chi2_passed
    node = ieee123.node_index[f"{m.bus}.{m.phase}"]
    err = abs(abs(est.v_pu[node]) - abs(truth123.voltages_pu[1][node]))
    assert err <= 4 * est.sigma_vm_pu[node]


def test_clean_snapshot_removes_nothing(ieee123, truth123):
    plan = make_plan(ieee123, load_scenario("1"))
    est = estimate_wls(ieee123, snapshot(plan, truth123, 3, np.random.default_rng(9)))
    assert est.wls.chi2_passed and est.wls.bad_data_removed == []
    assert est.wls.largest_normalized_residual is not None
    assert est.wls.largest_residual_id in {m.id for m in plan.measurements}


# --- statistics -----------------------------------------------------------------------------


def test_reported_sigmas_match_the_errors(ieee123, truth123):
    """With the right sigmas the normalized errors (error / sigma) have unit variance.

    Per node: the sum over N independent snapshots of their squares is chi-square with
    N degrees of freedom (Bonferroni over all nodes and both quantities: 1% false
    alarms). Pooled: each snapshot's mean over the nodes of the squares has mean 1 and
    is independent across snapshots, so its average over N snapshots is within a few
    standard errors of 1 whatever the correlation between nodes (this catches a sigma
    off by 10%, which the per-node band alone would let through).
    """
    plan = make_plan(ieee123, load_scenario("1"))
    est = WlsEstimator(ieee123, plan.measurements)
    rows, draws = 4, 50
    z_vm, z_va, objectives = [], [], []
    for row in range(rows):
        batch = [snapshot(plan, truth123, row, np.random.default_rng([row, d]))
                 for d in range(draws)]
        v_true = truth123.voltages_pu[row]
        for e in est.estimate_batch(batch):
            assert not isinstance(e, Exception)
            z_vm.append((np.abs(e.v_pu) - np.abs(v_true)) / e.sigma_vm_pu)
            z_va.append(np.degrees(np.angle(e.v_pu / v_true)) / e.sigma_va_deg)
            objectives.append(e.wls.objective)
    n = rows * draws
    alpha = 0.01 / (2 * 2 * ieee123.n_nodes)
    lo, hi = stats.chi2.ppf(alpha, n), stats.chi2.ppf(1 - alpha, n)
    for z in (np.array(z_vm), np.array(z_va)):
        s = (z ** 2).sum(axis=0)
        assert (s > lo).all() and (s < hi).all(), (s.min() / n, s.max() / n)
        per_snapshot = (z ** 2).mean(axis=1)
        t = (per_snapshot.mean() - 1.0) / (per_snapshot.std(ddof=1) / np.sqrt(n))
        assert abs(t) < 4.0, (per_snapshot.mean(), t)
    dof = e.wls.degrees_of_freedom
    rejected = np.mean(np.array(objectives) > stats.chi2.ppf(0.99, dof))
    assert rejected <= stats.binom.ppf(0.999, n, 0.01) / n


# --- API ------------------------------------------------------------------------------------


def test_batch_and_start(ieee123, truth123):
    plan = make_plan(ieee123, load_scenario("1"))
    batch = [snapshot(plan, truth123, r, np.random.default_rng(r)) for r in range(3)]
    singles = [estimate_wls(ieee123, ms) for ms in batch]
    est = WlsEstimator(ieee123, batch[0])
    for a, b in zip(est.estimate_batch(batch), singles, strict=True):
        assert np.allclose(a.v_pu, b.v_pu, rtol=0, atol=1e-12)
    outs = estimate_wls_batch(ieee123, [*batch, without(batch[0], ["load-S4c", "load-S6c"])])
    assert isinstance(outs[-1], NotObservableError)
    assert np.allclose(outs[0].v_pu, singles[0].v_pu, rtol=0, atol=1e-12)
    warm = estimate_wls(ieee123, batch[1], start=truth123.voltages_pu[1])
    assert np.allclose(warm.v_pu, singles[1].v_pu, rtol=0, atol=1e-7)
    assert warm.wls.iterations <= singles[1].wls.iterations


def test_dense_and_sparse_factorizations_agree(ieee123, truth123):
    plan = make_plan(ieee123, load_scenario("1"))
    ms = snapshot(plan, truth123, 2, np.random.default_rng(4))
    dense = estimate_wls(ieee123, ms, factorization="dense")
    sparse = estimate_wls(ieee123, ms, factorization="sparse")
    assert np.allclose(dense.v_pu, sparse.v_pu, rtol=0, atol=1e-9)
    assert np.allclose(dense.sigma_vm_pu, sparse.sigma_vm_pu, rtol=1e-4)
    assert dense.wls.objective == pytest.approx(sparse.wls.objective, rel=1e-8)
    with pytest.raises(NotObservableError):
        estimate_wls(ieee123, without(ms, ["load-S4c", "load-S6c"]), factorization="sparse")


def test_estimate_json_shape(ieee123, truth123):
    plan = make_plan(ieee123, load_scenario("1"))
    doc = estimate_wls(ieee123, snapshot(plan, truth123, 0)).to_json()
    assert doc["method_used"] == "wls" and doc["observable"] is True
    assert len(doc["voltages"]) == ieee123.n_nodes
    v = doc["voltages"][0]
    assert v["sigma_vm_pu"] > 0 and v["sigma_va_deg"] > 0
    assert set(doc["wls"]) >= {"iterations", "objective", "chi2_threshold", "chi2_passed",
                               "largest_normalized_residual", "largest_residual_id",
                               "bad_data_removed", "converged"}


def test_errors_are_clear(ieee123, truth123):
    plan = make_plan(ieee123, load_scenario("1"))
    ms = snapshot(plan, truth123, 0)
    with pytest.raises(ConvergenceError, match="did not converge in 1 iterations"):
        estimate_wls(ieee123, ms, max_iterations=1)
    k = [m.id for m in ms].index("load-S1a")
    bad = list(ms)
    bad[k] = dataclasses.replace(ms[k], values=(float("nan"), 1.0))
    with pytest.raises(InvalidMeasurement, match="load-S1a"):
        estimate_wls(ieee123, bad)
    zi_at_load = Measurement(id="zi-1", kind="zero_injection", bus="1", phase=None,
                             element=None, source=None, values=(), sigmas=(1e-6,))
    with pytest.raises(InvalidMeasurement, match="cannot be a zero-injection bus"):
        estimate_wls(ieee123, [*ms, zi_at_load])
    with pytest.raises(ValueError, match="layout"):
        WlsEstimator(ieee123, ms).estimate(ms[1:])
    with pytest.raises(ValueError, match="start"):
        estimate_wls(ieee123, ms, start=np.ones(3))


def test_floating_delta_secondary_is_held_at_zero_sequence(ieee123):
    net = wls._network(ieee123)
    assert {ieee123.nodes[i].split(".")[0] for i in net.floating_nodes} == {"610"}


# --- the structural observability verdict ---------------------------------------------------


def test_unobservable_layout_is_answered_at_once_the_second_time(ieee123, truth123):
    plan = make_plan(ieee123, load_scenario("3"))
    first = snapshot(plan, truth123, 0)
    second = snapshot(plan, truth123, 3, np.random.default_rng(5))
    est = WlsEstimator(ieee123, first)
    assert est.structurally_unobservable is None
    with pytest.raises(NotObservableError) as a:
        est.estimate(first)
    assert est.structurally_unobservable == a.value.nodes
    t0 = time.perf_counter()
    with pytest.raises(NotObservableError) as b:
        est.estimate(second, start=truth123.voltages_pu[3])
    assert time.perf_counter() - t0 < 0.02
    assert b.value.nodes == a.value.nodes
    # what a fresh estimator finds on the second snapshot: the verdict is the layout's
    with pytest.raises(NotObservableError) as c:
        WlsEstimator(ieee123, second).estimate(second)
    assert c.value.nodes == a.value.nodes


@pytest.mark.parametrize(("removed", "structural"), [
    (("load-S4c", "load-S6c"), True),
    (("zi-3", "load-S4c"), True),
    # the PMU voltages see these two currents, if only just: how well depends on the
    # values (the sigmas), so every snapshot is examined on its own
    (("load-S28a", "load-S29a"), False),
], ids=lambda v: "+".join(v) if isinstance(v, tuple) else str(v))
def test_cached_verdict_names_what_each_snapshot_would(ieee123, truth123, removed, structural):
    plan = make_plan(ieee123, load_scenario("1"))
    rows = [without(snapshot(plan, truth123, r, np.random.default_rng(r)), removed)
            for r in (1, 2, 4)]
    est = WlsEstimator(ieee123, rows[0])
    for ms in rows:
        with pytest.raises(NotObservableError) as cached:
            est.estimate(ms)
        with pytest.raises(NotObservableError) as fresh:
            WlsEstimator(ieee123, ms).estimate(ms)
        assert cached.value.nodes == fresh.value.nodes
    assert est.structurally_unobservable == (cached.value.nodes if structural else [])


def test_observable_layout_keeps_no_verdict(ieee123, truth123):
    plan = make_plan(ieee123, load_scenario("1"))
    est = WlsEstimator(ieee123, plan.measurements)
    est.estimate(snapshot(plan, truth123, 1, np.random.default_rng(1)))
    assert est.structurally_unobservable is None


def test_measurement_block_estimates_as_its_list(ieee123, truth123):
    plan = make_plan(ieee123, load_scenario("1"))
    ms = snapshot(plan, truth123, 2, np.random.default_rng(3))
    layout = MeasurementLayout(ms)
    block = layout.block(np.array([v for m in ms for v in m.values]),
                         np.array([s for m in ms for s in m.sigmas]))
    assert block == ms and wls.layout_key(block) == wls.layout_key(ms)
    est = WlsEstimator(ieee123, ms)
    a, b = est.estimate(ms).to_json(), est.estimate(block).to_json()
    a.pop("elapsed_ms")
    b.pop("elapsed_ms")
    assert a == b


def _block(ms: Sequence[Measurement]):
    return MeasurementLayout(ms).block(np.array([v for m in ms for v in m.values]),
                                       np.array([s for m in ms for s in m.sigmas]))


@pytest.mark.parametrize(("scenario", "seed", "tamper", "start", "covariance", "removes"), [
    ("1", 0, None, False, True, False), ("2", 1, None, False, True, False),
    ("1", 2, "bad-pmu", False, True, True), ("1", 3, None, True, True, False),
    ("1", 2, "bad-pmu", False, False, False)],
    ids=["s1", "s2", "bad-pmu", "from-a-start", "no-covariance"])
def test_the_fused_kernel_gives_the_general_paths_answer_to_the_bit(
        ieee123, truth123, scenario, seed, tamper, start, covariance, removes):
    """A snapshot in block form takes one compiled call (structured_estimate); the same
    snapshot as a list takes the estimator's general path: the same answer, bit for bit,
    with the bad-data loop going on from the fused solution where chi-square fails (and
    without covariances, no sigmas and no bad data removed, as on the general path)."""
    plan = make_plan(ieee123, load_scenario(scenario))
    ms = snapshot(plan, truth123, 2, np.random.default_rng(seed))
    if tamper == "bad-pmu":
        ms = _bad_pmu(ms)
    block = _block(ms)
    est = WlsEstimator(ieee123, ms, wls.WlsOptions(covariance=covariance))
    v0 = truth123.voltages_pu[1] if start else None
    fused = est._estimate_fused(block, v0)
    assert fused is not None and est._estimate_fused(ms, v0) is None
    assert fused[1]["chi2_passed"] is not (tamper == "bad-pmu")
    a, b = est.estimate(ms, v0).to_json(), est.estimate(block, v0).to_json()
    a.pop("elapsed_ms")
    b.pop("elapsed_ms")
    assert a == b
    assert bool(b["wls"]["bad_data_removed"]) is removes
    assert (b["voltages"][0]["sigma_vm_pu"] is not None) is covariance


@pytest.mark.parametrize("sigma", [0.0, float("nan")])
def test_a_bad_sigma_is_named_in_block_and_list_form(ieee123, truth123, sigma):
    """The fused kernel leaves bad numbers to the general path, which names them; a zero
    sigma once divided by zero there."""
    plan = make_plan(ieee123, load_scenario("1"))
    ms = snapshot(plan, truth123, 2, np.random.default_rng(0))
    est = WlsEstimator(ieee123, ms)
    k = [m.id for m in ms].index("pmu-60-vb")
    ms[k] = dataclasses.replace(ms[k], sigmas=(sigma, *ms[k].sigmas[1:]))
    block = _block(ms)
    assert est._estimate_fused(block, None) is None
    for form in (block, ms):
        with pytest.raises(InvalidMeasurement, match="measurement 'pmu-60-vb'"):
            est.estimate(form)


# --- the structured gain --------------------------------------------------------------------


def _bad_pmu(ms: list[Measurement]) -> list[Measurement]:
    k = [m.id for m in ms].index("pmu-60-vb")
    m = ms[k]
    ms[k] = dataclasses.replace(m, values=(m.values[0] + 20 * m.sigmas[0], m.values[1]))
    return ms


@pytest.mark.parametrize(("scenario", "seed", "tamper"), [
    ("1", 0, None), ("1", 5, None), ("2", 1, None), ("1", 2, _bad_pmu),
    ("1", 3, lambda ms: without(ms, ["load-S1a", "load-S35a", "load-S47"]))],
    ids=["s1", "s1-seed5", "s2", "bad-pmu", "three-loads-missing"])
def test_structured_gain_gives_the_exact_gains_answer(ieee123, truth123, scenario, seed,
                                                       tamper):
    """Same estimate (within the tolerance), statistics and bad-data verdict as the dense
    gain; without a load's power its current moves to the dense part and still agrees."""
    plan = make_plan(ieee123, load_scenario(scenario))
    ms = snapshot(plan, truth123, 2, np.random.default_rng(seed))
    if tamper is not None:
        ms = tamper(ms)
    fast = estimate_wls(ieee123, ms)
    exact = estimate_wls(ieee123, ms, gain="exact")
    est = wls.estimator_for(ieee123, ms, wls.WlsOptions())
    assert est._partition(np.ones(est.n_rows)[est.n_lin_rows:]) is not None
    assert np.abs(fast.v_pu - exact.v_pu).max() < 2e-8
    assert np.allclose(fast.sigma_vm_pu, exact.sigma_vm_pu, rtol=2e-3)
    assert np.allclose(fast.sigma_va_deg, exact.sigma_va_deg, rtol=2e-3)
    assert fast.wls.bad_data_removed == exact.wls.bad_data_removed
    assert fast.wls.chi2_passed == exact.wls.chi2_passed
    assert fast.wls.largest_residual_id == exact.wls.largest_residual_id
    assert fast.wls.largest_normalized_residual == pytest.approx(
        exact.wls.largest_normalized_residual, rel=1e-2)
    assert fast.wls.objective == pytest.approx(exact.wls.objective, rel=1e-6)


def test_structured_gain_is_the_default_and_exact_is_an_option(ieee123, truth123):
    plan = make_plan(ieee123, load_scenario("1"))
    ms = snapshot(plan, truth123, 0, np.random.default_rng(4))
    assert wls.WlsOptions().gain == "structured"
    with pytest.raises(ValueError, match="gain must be one of"):
        wls.WlsOptions(gain="fast")
    est = wls.estimator_for(ieee123, ms, wls.WlsOptions())
    snap = est._snapshot(ms)
    w = np.ones(est.n_rows)
    sol = est._solve(snap, est._start(snap, None), w)
    assert isinstance(sol.factor, wls._StructuredGain)
    ex = wls.estimator_for(ieee123, ms, wls.WlsOptions(gain="exact"))
    sol = ex._solve(snap, ex._start(snap, None), w)
    assert not isinstance(sol.factor, wls._StructuredGain)


def test_sparse_formulation_sigmas_are_the_reduced_ones(ieee123, truth123):
    """Both formulations' node sigmas are the same WLS covariance (all positive)."""
    plan = make_plan(ieee123, load_scenario("1"))
    ms = snapshot(plan, truth123, 1, np.random.default_rng(21))
    red = estimate_wls(ieee123, ms, gain="exact")
    spa = estimate_wls(ieee123, ms, formulation="sparse")
    assert (spa.sigma_vm_pu > 0).all() and (spa.sigma_va_deg > 0).all()
    assert np.allclose(spa.sigma_vm_pu, red.sigma_vm_pu, rtol=2e-3)
    assert np.allclose(spa.sigma_va_deg, red.sigma_va_deg, rtol=2e-3)


def test_superlu_complaints_go_to_stderr_not_into_a_cli_s_json(capfd):
    """SuperLU's BLAS writes a singular pivot's complaint on C stdout (fd 1)."""
    import os

    with wls._c_stdout_to_stderr():
        os.write(1, b" ** On entry to DTRSV  parameter number  6 had an illegal value\n")
    os.write(1, b"{}\n")
    out, err = capfd.readouterr()
    assert "DTRSV" in err and "DTRSV" not in out
    assert out == "{}\n"


@pytest.mark.parametrize("factor", [100, 300, 1000])
def test_loads_no_feeder_could_carry_end_in_a_convergence_error(ieee123, truth123, factor):
    plan = make_plan(ieee123, load_scenario("1"))
    ms = [dataclasses.replace(m, values=tuple(v * factor for v in m.values))
          if m.kind == "power" else m for m in snapshot(plan, truth123, 0)]
    with pytest.raises(ConvergenceError, match=r"diverged at iteration \d+: a node voltage "
                                                r"moved|did not converge in 30 iterations"):
        estimate_wls(ieee123, ms)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_sparse_formulations_kept_patterns_give_scipys_matrices(seed: int) -> None:
    import scipy.sparse as sp

    rng = np.random.default_rng(seed)
    m, nx, nc = 30, 50, 20
    rows = rng.integers(0, m, 400)  # duplicates among them, summed as SciPy sums them
    cols = rng.integers(0, nx, 400)
    pattern = wls._CooPattern.of(rows, cols, (m, nx))
    assert pattern.matches(rows, cols) and not pattern.matches(rows, cols[::-1])
    c = sp.random(nc, nx, density=0.1, random_state=seed, format="csr")
    aug = None
    for _ in range(2):  # the same pattern with other values
        vals = rng.standard_normal(400)
        h = pattern.csr(vals)
        expect = sp.csr_matrix((vals, (rows, cols)), shape=(m, nx))
        np.testing.assert_allclose(h.toarray(), expect.toarray(), rtol=1e-15, atol=1e-15)
        # rows held to d (those a stiff element enters) beside exact ones
        d2 = np.where(np.arange(nc) % 3 == 0, wls._KIRCHHOFF_SIGMA ** 2, 0.0)
        aug = aug or wls._AugmentedPattern.of(h, c, d2)
        assert aug.fits(h)
        reg = sp.diags(-d2)
        ref = sp.bmat([[sp.identity(m), h, None], [h.T, None, c.T], [None, c, reg]])
        got = aug.matrix(h)
        assert got.has_sorted_indices
        np.testing.assert_array_equal(got.toarray(), ref.toarray())
    other = sp.csr_matrix((np.ones(3), ([0, 1, 2], [0, 1, 2])), shape=(m, nx))
    assert not aug.fits(other)


@pytest.mark.parametrize("seed", [3, 4])
def test_sparse_chord_steps_converge_to_the_gauss_newton_point(ieee123, truth123, seed,
                                                               monkeypatch):
    """Steps on a kept factor use this point's gradient: the answer is Gauss-Newton's."""
    plan = make_plan(ieee123, load_scenario("1"))
    ms = snapshot(plan, truth123, 2, np.random.default_rng(seed))
    factorizations = []
    factor = wls.SparseWlsEstimator._factor_kkt

    def counted(self, h, check):
        factorizations.append(1)
        return factor(self, h, check)

    monkeypatch.setattr(wls.SparseWlsEstimator, "_factor_kkt", counted)
    chord = estimate_wls(ieee123, ms, formulation="sparse")
    assert len(factorizations) < chord.wls.iterations  # some steps kept the factor
    monkeypatch.setattr(wls, "_CHORD_STEP_PU", 0.0)  # a new factor at every step
    fresh = estimate_wls(ieee123, ms, formulation="sparse")
    # to the tolerance, but on the floating delta secondary (bus 610, held at zero
    # sequence only), whose round-off floor is higher
    held = np.zeros(ieee123.n_nodes, dtype=bool)
    held[wls._network(ieee123).floating_nodes] = True
    np.testing.assert_allclose(chord.vm_pu[~held], fresh.vm_pu[~held], rtol=0, atol=1e-8)
    np.testing.assert_allclose(chord.va_deg[~held], fresh.va_deg[~held], rtol=0, atol=1e-6)
    np.testing.assert_allclose(chord.vm_pu[held], fresh.vm_pu[held], rtol=0, atol=1e-7)


@pytest.mark.parametrize("voltage_magnitude", [(), ("m5.a",)])
def test_sparse_formulation_jacobian_matches_finite_differences(generated, voltage_magnitude):
    """The compiled rows' Jacobian against central differences of their residual."""
    feeder, truth = generated
    sc = dataclasses.replace(load_scenario("1"), voltage_magnitude_nodes=voltage_magnitude)
    ms = snapshot(make_plan(feeder, sc), truth, 0, np.random.default_rng(5))
    est = wls.SparseWlsEstimator(feeder, ms)
    assert len(est.split_a) and len(est.lin_i) and len(est.pw_el)  # every kind of row
    snap = est._snapshot(ms)
    rng = np.random.default_rng(2)
    weight = np.ones(est.n_rows)
    weight[rng.integers(0, est.n_rows, 3)] = 0.0  # rows removed as bad data stay in place
    x = est._start(snap, None) * (1 + 1e-3 * rng.standard_normal(est.n_state_full))
    h, r = est._rows(x.view(complex), snap, weight)
    assert h.shape == (est.n_rows, est.n_state_full) and r.shape == (est.n_rows,)
    h = h.toarray()
    eps = 1e-7
    numeric = np.empty_like(h)
    for j in range(est.n_state_full):
        dx = np.zeros(est.n_state_full)
        dx[j] = eps
        numeric[:, j] = -(est._rows((x + dx).view(complex), snap, weight)[1]
                          - est._rows((x - dx).view(complex), snap, weight)[1]) / (2 * eps)
    scale = np.abs(h).max(axis=1, keepdims=True)
    assert np.abs(h - numeric).max() / scale.max() < 1e-6
    assert (np.abs(h - numeric) <= 1e-5 * scale + 1e-6).all()
    assert not h[weight == 0].any() and not r[weight == 0].any()
