"""Import of generated feeders: delta loads, single- and two-phase laterals, a transformer."""

from __future__ import annotations

import json

import numpy as np
import opendssdirect as dss
import pytest

from grid.errors import FeederError
from grid.feeder import Feeder
from tests.feeders import write_generated_feeder
from training.opendss import PowerFlow, import_feeder, write_feeder


@pytest.fixture(scope="module")
def generated(tmp_path_factory):
    path = write_generated_feeder(tmp_path_factory.mktemp("gen"))
    return Feeder(import_feeder(path, ["m3"]))


def test_generated_feeder_structure(generated):
    f = generated
    conns = {ld.name: (ld.conn, len(ld.nodes)) for ld in f.loads}
    assert conns["d3"] == ("delta", 3)
    assert conns["dt1"] == ("delta", 2)
    assert conns["dm5"] == ("delta", 2)
    assert conns["w3"] == ("wye", 3)
    assert [f.nodes[n] for n in f.load_by_name["dt1"].nodes] == ["t1.a", "t1.c"]
    assert {"s0.a", "s1.b", "s2.c", "lv1.a"} <= set(f.nodes)
    assert "t1.b" not in f.node_index
    assert f.zero_injection_buses == ["m1", "m3", "m6"]
    kinds = {b.name: b.kind for b in f.branches}
    assert kinds["Transformer.tx1"] == "transformer"
    assert [s.name for s in f.shunts] == ["Capacitor.cap1"]
    base = dict(zip(f.nodes, f.node_base_kv, strict=True))
    assert base["lv1.a"] == pytest.approx(0.48 / np.sqrt(3), rel=1e-6)
    assert base["m1.a"] == pytest.approx(4.16 / np.sqrt(3), rel=1e-6)
    assert f.pmus[0].bus == "m3"
    assert set(f.pmus[0].branches) == {"Line.main3", "Line.main4", "Line.lat2", "Line.lat1_1"}


def test_generated_ybus_matches_solution(generated):
    pf = PowerFlow(generated)
    dss.Text.Command("Set Tolerance=1e-12")
    pf.solve()
    v, inj = pf.voltages_v(), pf.injections_a()
    assert np.linalg.norm(generated.ybus_s @ v - inj) / np.linalg.norm(inj) <= 1e-8


def test_branch_primitive_gives_measured_current(generated):
    pf = PowerFlow(generated)
    pf.solve()
    v = pf.voltages_v()
    got = []
    for _bus, name, term in pf.pmu_currents:
        br = generated.branch(name)
        i_all = br.yprim_s @ v[list(br.nodes)]
        got.extend(i_all[: len(br.nodes1)] if term == 1 else i_all[len(br.nodes1):])
    np.testing.assert_allclose(np.asarray(got), pf.branch_currents_a(), rtol=1e-9, atol=1e-9)


def test_feeder_json_round_trip(generated, tmp_path):
    path = write_feeder(generated.data, tmp_path)
    again = Feeder.load(path)
    assert again.sha256 == generated.sha256
    assert (again.ybus_s != generated.ybus_s).nnz == 0
    assert json.loads(path.read_text())["opendss"]["entry"] == "gen.dss"


def test_meshed_feeder_imports(tmp_path):
    path = write_generated_feeder(tmp_path, meshed=True)
    f = Feeder(import_feeder(path, ["m3"]))
    assert ("m2", "m5", "Line.tie") in f.bus_edges()
    pf = PowerFlow(f)
    dss.Text.Command("Set Tolerance=1e-12")
    pf.solve()
    v, inj = pf.voltages_v(), pf.injections_a()
    assert np.linalg.norm(f.ybus_s @ v - inj) / np.linalg.norm(inj) <= 1e-8


def test_unknown_element_kind_is_refused_by_name(tmp_path):
    path = write_generated_feeder(tmp_path)
    path.write_text(path.read_text().replace(
        "Set VoltageBases", "New Isource.inj bus1=m2 amps=5\nSet VoltageBases"))
    with pytest.raises(FeederError, match=r"Isource\.inj: element kind 'isource' cannot be "
                                          "modelled"):
        import_feeder(path, ["m3"])


def test_simulate_runs_from_a_copied_folder(generated, tmp_path):
    from training.simulate import simulate

    write_feeder(generated.data, tmp_path)
    truth = simulate(tmp_path, snapshots=20, workers=1, progress=False)
    assert truth.voltages_pu.shape == (20, generated.n_nodes)
    assert 0.9 < np.abs(truth.voltages_pu).min() <= np.abs(truth.voltages_pu).max() < 1.1
