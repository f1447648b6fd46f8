"""The public OpenDSS test feeders (from ../shared/feeders where present).

Each imports with exactly OpenDSS's nodes and ``Y V = I`` at its solved point with taps
off neutral, and a noiseless scenario-1 snapshot of it is estimated by WLS at the
power-flow truth (EPRI ckt24, with its three-phase CVR loads, in a test of its own).
"""

from __future__ import annotations

import numpy as np
import opendssdirect as dss
import pytest

from grid.feeder import Feeder
from grid.measurements import load_scenario, make_plan
from grid.wls import estimate_wls
from tests.conftest import ROOT
from training.feeder_table import KNOWN_FEEDERS, middle_bus
from training.opendss import PowerFlow, import_feeder

SHARED = ROOT.parent / "shared" / "feeders"
EXACT = {"ieee13", "ieee34", "ieee37", "ieee123", "lv", "ckt5", "ieee8500"}


def _imported(name: str, entry: str, mid: str | None) -> Feeder:
    path = SHARED / entry
    if not path.is_file():
        pytest.skip(f"{path} not found (../shared is absent)")
    doc = import_feeder(path, ["sourcebus"], name=name)
    if mid is None:
        mid = middle_bus(Feeder(doc))
    return Feeder(import_feeder(path, ["sourcebus", mid], name=name))


@pytest.fixture(scope="module", params=[k for k in KNOWN_FEEDERS if k[0] != "ckt24"],
                ids=lambda k: k[0])
def public(request):
    return request.param[0], _imported(*request.param)


def test_nodes_and_ybus_are_opendss_own(public):
    _name, f = public
    assert f.n_nodes == f.data["opendss"]["ynode_count"]
    pf = PowerFlow(f)
    dss.Text.Command("Set Tolerance=1e-10")
    pf.solve()
    v, inj = pf.voltages_v(), pf.injections_a()
    y = f.ybus_s
    backward = (np.abs(y @ v - inj) / (abs(y) @ np.abs(v) + np.abs(inj))).max()
    assert backward < 1e-9
    if f.regulators:
        assert any(r.tap != 0 for r in f.regulators)  # a point with taps off neutral


def test_the_no_load_profile_is_opendss_own(public):
    """The source's voltages through the admittance LU the flat start and the start's
    sweeps solve with give OpenDSS's no-load power flow: the anti-float admittance on
    its diagonal is no load (one proportional to each node's own admittance put a shunt
    the size of a load on a switch's nodes: EPRI ckt5 0.62 p.u. off, IEEE 123 5e-3)."""
    from grid.wls import _network

    _name, f = public
    pf = PowerFlow(f)
    pf.set_loads(np.zeros(len(f.loads)), np.zeros(len(f.loads)))
    dss.Text.Command("Set ControlMode=Off")  # the taps as imported
    dss.Text.Command("Set Tolerance=1e-10")
    pf.solve()
    v = pf.voltages_v() / f.v_base_v
    net = _network(f)
    o, s = net.other, net.src
    no_load = net.y_oo_lu.solve(-(net.y[o][:, s] @ v[s]))
    assert np.abs(no_load - v[o]).max() < 1e-6


def assert_wls_is_the_power_flow_truth(f: Feeder) -> None:
    """A noiseless scenario-1 snapshot of OpenDSS's solution is estimated at it."""
    pf = PowerFlow(f)
    dss.Text.Command("Set Tolerance=1e-10")
    pf.solve()
    plan = make_plan(f, load_scenario("1"))
    v, vals, sig = pf.sample(plan)
    est = estimate_wls(f, plan.to_measurements(vals, sig), covariance=False)
    assert np.abs(np.abs(est.v_pu) - np.abs(v)).max() < 1e-6
    assert np.abs(np.degrees(np.angle(est.v_pu * np.conj(v)))).max() < 1e-4
    assert est.wls.objective < 1e-4  # the measurements fit the model: nothing spread


def test_wls_is_the_power_flow_truth(public):
    name, f = public
    if name not in EXACT:
        pytest.skip(f"{name}: exactness is checked on {', '.join(sorted(EXACT))}")
    assert_wls_is_the_power_flow_truth(f)


# feeders both formulations take (IEEE 123's PMU on a line that feeds no load asks the
# reduced one for more than its dense inverse holds: grid.wls._has_stiff_branch)
BOTH = [k for k in KNOWN_FEEDERS if k[0] in ("ieee13", "ieee34", "ieee37")]


@pytest.fixture(scope="module", params=BOTH, ids=lambda k: k[0])
def small(request):
    return _imported(*request.param)


@pytest.mark.parametrize("seed", [7, 8, 1093])
def test_both_formulations_reach_one_estimate(small, seed):
    f = small
    pf = PowerFlow(f)
    pf.solve()
    plan = make_plan(f, load_scenario("1"))
    _v, vals, sig = pf.sample(plan, np.random.default_rng(seed))
    ms = plan.to_measurements(vals, sig)
    sparse = estimate_wls(f, ms, formulation="sparse", covariance=False)
    reduced = estimate_wls(f, ms, formulation="reduced", covariance=False)
    # one model, one minimum: within the sparse system's round-off, far below the noise
    # (a Kirchhoff row held only to 1e-8 of its admittances let IEEE 37's zero-sequence
    # voltage fit the noise: 3.6e-3 p.u. apart, the objective 2 lower)
    assert np.abs(sparse.v_pu - reduced.v_pu).max() < 1e-5
    assert sparse.wls.objective == pytest.approx(reduced.wls.objective, rel=1e-3)
    # with Kirchhoff's law exact, a fresh factor's step on IEEE 37 is only good to some
    # 3e-6 p.u. (its zero-sequence direction): seed 1093 wandered there for 30 iterations
    # until the kept factor was kept below that floor
    assert sparse.wls.iterations <= 10


@pytest.mark.parametrize("seed", [7, 8])
def test_wls_converges_on_noisy_snapshots(public, seed):
    _name, f = public
    pf = PowerFlow(f)
    pf.solve()
    plan = make_plan(f, load_scenario("1"))
    v, vals, sig = pf.sample(plan, np.random.default_rng(seed))
    est = estimate_wls(f, plan.to_measurements(vals, sig), covariance=False)
    assert est.wls.iterations <= 10
    # pseudo loads of 10 % sigma and two PMUs: errors of the order of the noise
    assert np.abs(np.abs(est.v_pu) - np.abs(v)).max() < 0.03


def test_wls_is_the_power_flow_truth_on_ckt24():
    # 252 three-phase loads of OpenDSS model 4 with CVRwatts 0.8 and CVRvars 3: their
    # phase-split rows must take those exponents, not OpenDSS's defaults (1 and 2)
    (name, entry, _mid), = [k for k in KNOWN_FEEDERS if k[0] == "ckt24"]
    path = SHARED / entry
    if not path.is_file():
        pytest.skip(f"{path} not found (../shared is absent)")
    f = Feeder(import_feeder(path, ["sourcebus", "n292562"], name=name))
    cvr = [ld for ld in f.loads if ld.model == 4 and len(ld.terminals) == 3]
    assert len(cvr) >= 250 and {(ld.cvr_watts, ld.cvr_vars) for ld in cvr} == {(0.8, 3.0)}
    assert_wls_is_the_power_flow_truth(f)
