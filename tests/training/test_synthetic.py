"""The generated all-three-phase feeder: deterministic, imported as expected, and its
OpenDSS power flow reproduced by our WLS on noiseless measurements."""

from __future__ import annotations

import networkx as nx
import numpy as np
import pytest

from grid.errors import FeederError
from training.synthetic import SOURCE_BUS, import_synthetic_feeder, synthetic_feeder


@pytest.fixture(scope="module")
def feeder121(tmp_path_factory):
    return import_synthetic_feeder(tmp_path_factory.mktemp("syn121"))


def test_same_seed_same_file_other_seed_other_file():
    assert synthetic_feeder(seed=5).dss == synthetic_feeder(seed=5).dss
    assert synthetic_feeder(seed=5).dss != synthetic_feeder(seed=6).dss


def test_imports_with_the_expected_nodes_loads_and_pmus(feeder121):
    f = feeder121
    assert len(f.bus_names) == 121
    assert f.n_nodes == 363
    assert all(len(nodes) == 3 for nodes in f.bus_nodes.values())
    assert len(f.loads) == 237
    assert all(ld.conn == "wye" and len(ld.nodes) == 1 and ld.model == 1 for ld in f.loads)
    # at most one load per bus-phase, every phase used
    places = [ld.nodes[0] for ld in f.loads]
    assert len(set(places)) == 237
    assert {f.node_phase[n] for n in places} == {"a", "b", "c"}
    assert all(br.kind == "line" for br in f.branches) and len(f.branches) == 120
    assert not f.regulators and not f.capacitors and not f.switches
    # radial, and every leaf carries a load on each phase
    g = nx.Graph([(a, b) for a, b, _ in f.bus_edges()])
    assert nx.is_tree(g)
    loaded = {(ld.bus, f.node_phase[ld.nodes[0]]) for ld in f.loads}
    leaves = [b for b in g if g.degree(b) == 1 and b != SOURCE_BUS]
    assert leaves and all((b, p) in loaded for b in leaves for p in "abc")
    # zero-injection buses are exactly the non-source buses without a load
    assert set(f.zero_injection_buses) == set(f.bus_names) - {ld.bus for ld in f.loads} - {
        SOURCE_BUS}
    # PMUs: the source and the bus halfway along the longest path from it
    assert f.pmus[0].bus == SOURCE_BUS
    mid = f.pmus[1].bus
    far = max(nx.single_source_shortest_path(g, SOURCE_BUS).values(), key=len)
    assert mid == far[len(far) // 2]
    assert set(f.pmus[1].branches) == {br.name for br in f.branches if mid in br.buses}


def test_too_many_loads_is_refused():
    with pytest.raises(FeederError, match="cannot carry 400"):
        synthetic_feeder(n_buses=121, n_loads=400)
    with pytest.raises(FeederError, match="leaf"):
        synthetic_feeder(n_buses=121, n_loads=10)


def test_wls_reproduces_the_opendss_power_flow(feeder121):
    import opendssdirect as dss

    from grid.measurements import load_scenario, make_plan
    from grid.wls import estimate_wls
    from training.opendss import PowerFlow
    from training.simulate import TOLERANCE

    pf = PowerFlow(feeder121)
    dss.Text.Command(f"Set Tolerance={TOLERANCE}")
    pf.solve()
    plan = make_plan(feeder121, load_scenario("1"))
    truth, vals, sig = pf.sample(plan, None)
    assert 0.94 < np.abs(truth).min() < 0.99  # a feeder with a real voltage drop
    est = estimate_wls(feeder121, plan.to_measurements(vals, sig))
    assert est.wls is not None and est.wls.converged and est.wls.chi2_passed
    assert np.abs(est.v_pu - truth).max() < 1e-8  # within the estimator's tolerance_pu
    assert est.sigma_vm_pu is not None and np.all(est.sigma_vm_pu > 0)
