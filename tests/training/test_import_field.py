"""Import of what field feeders hold, each checked against OpenDSS's own solution.

The generated feeder (tests/feeders.py ``write_field_feeder``) has an LTC, a bank of
single-phase regulators, a switched capacitor, a loop closed by a switch and a normally
open switch, a split-phase service transformer with a triplex secondary, a single-phase
delta load given one node, a PV system and a CSV loadshape.
"""

from __future__ import annotations

import networkx as nx
import numpy as np
import opendssdirect as dss
import pytest

from grid.errors import FeederError
from grid.feeder import Feeder
from tests.feeders import write_field_feeder
from training.opendss import PowerFlow, compile_feeder, import_feeder


def backward_error(y, v: np.ndarray, inj: np.ndarray) -> float:
    """max |Y V - I| over the size of the terms summed (|Y| |V| + |I|), node by node."""
    return float((np.abs(y @ v - inj) / (abs(y) @ np.abs(v) + np.abs(inj))).max())


@pytest.fixture(scope="module")
def field(tmp_path_factory):
    path = write_field_feeder(tmp_path_factory.mktemp("field"))
    return Feeder(import_feeder(path, ["sourcebus", "m1"])), path


def test_every_opendss_node_is_a_node(field):
    f, path = field
    compile_feeder(path)
    assert f.n_nodes == len(dss.Circuit.YNodeOrder()) == f.data["opendss"]["ynode_count"]
    assert sorted(f.nodes) == sorted(
        f"{n.split('.')[0].lower()}.{'abc'[int(n.split('.')[1]) - 1]}"
        for n in dss.Circuit.YNodeOrder())


def test_elements_as_opendss_connects_them(field):
    f, _ = field
    loads = {ld.name: ld for ld in f.loads}
    # one-node delta load: between its node and ground, at the line-to-line voltage
    assert loads["d1"].terminals == [(f.node("m4", "c"), None)]
    assert loads["d1"].v_base_v == pytest.approx(4160.0)
    # split-phase service: 120 V halves to ground, the 240 V load between the two halves
    assert loads["h1a"].terminals == [(f.node("h1", "a"), None)]
    assert loads["h1ab"].terminals == [(f.node("h1", "a"), f.node("h1", "b"))]
    assert loads["h1ab"].v_base_v == pytest.approx(240.0)
    assert loads["PVSystem.pv1"].is_der and loads["PVSystem.pv1"].kw < 0
    assert [d["name"] for d in f.data["ders"]] == ["PVSystem.pv1"]
    ct = f.branch("Transformer.ct1")
    assert (ct.bus1, ct.bus2) == ("m4", "x1")
    assert [f.nodes[n] for n in ct.nodes2] == ["x1.a", "x1.b"]
    assert "shapes/day.csv" in f.data["opendss"]["files"]


def test_regulators_capacitors_and_switches_are_state(field):
    f, _ = field
    assert [r.name for r in f.regulators] == ["RegControl.ltc", "RegControl.crega",
                                              "RegControl.cregb", "RegControl.cregc"]
    assert all(r.tap_step_pu == pytest.approx(0.00625) for r in f.regulators)
    assert any(r.tap != 0 for r in f.regulators)  # the import's solve moved the taps
    assert [c.name for c in f.capacitors] == ["Capacitor.c1"] and f.capacitors[0].controlled
    assert {s.name: s.normally_open for s in f.switches} == {"Line.swopen": True,
                                                              "Line.swring": False}
    st = f.state_with({"crega": 5, "c1": 0, "swring": False})
    assert st.taps[1] == 5 and st.capacitors == (0,) and st.switches == (False, False)
    with pytest.raises(FeederError, match=r"tap 40 outside -16\.\.16"):
        f.state_with({"RegControl.ltc": 40})
    with pytest.raises(FeederError, match="no regulator, capacitor or switch named 'nope'"):
        f.state_with({"nope": 1})


def test_loop_and_bank_in_the_bus_graph(field):
    f, _ = field
    g = nx.MultiGraph()
    g.add_edges_from((a, b) for a, b, _ in f.bus_edges())
    assert g.number_of_edges("r0", "r1") == 3  # the bank: three units, one pair of buses
    simple = nx.Graph(g)
    assert len(nx.cycle_basis(simple)) == 1  # the ring through the closed switch
    assert not simple.has_edge("t1", "m4")  # the open switch is no branch
    opened = f.state_with({"swring": False})
    assert not nx.cycle_basis(nx.Graph([(a, b) for a, b, _ in f.bus_edges(opened)]))


@pytest.mark.parametrize("changes", [
    {},
    {"RegControl.ltc": -3, "crega": 7, "cregb": -2, "cregc": 11},
    {"c1": 0, "swring": False, "cregb": 9},
    {"swopen": True, "ltc": 5},
])
def test_y_v_equals_i_at_each_state(field, changes):
    f, _ = field
    st = f.state_with(changes)
    pf = PowerFlow(f)
    dss.Text.Command("Set Tolerance=1e-12")
    pf.set_state(st)
    pf.solve()
    v, inj = pf.voltages_v(), pf.injections_a()
    assert backward_error(f.ybus_s_at(st), v, inj) < 1e-9
    if changes:  # the state matters: the default state's matrix does not fit this point
        assert backward_error(f.ybus_s, v, inj) > 1e-6


def test_state_matrices_are_cached(field):
    f, _ = field
    st = f.state_with({"crega": 3})
    assert f.ybus_s_at(st) is f.ybus_s_at(f.state_with({"crega": 3}))
