"""PMU partitions, depths and the PAWNN/P2N2 masks (grid.topology)."""

from __future__ import annotations

import numpy as np
import pytest

from grid.features import InputLayout
from grid.measurements import load_scenario, make_plan
from grid.topology import Topology, layout_input_buses

# The paper's 6-bus example: the chain 1-2-3-4 with 5 and 6 hanging off the PMU bus 4.
SIX_BUSES = ["1", "2", "3", "4", "5", "6"]
SIX_EDGES = [("1", "2"), ("2", "3"), ("3", "4"), ("4", "5"), ("4", "6")]


@pytest.fixture(scope="module")
def six() -> Topology:
    return Topology(SIX_BUSES, SIX_EDGES, SIX_BUSES, ["4"])


def _n(bus: str) -> int:
    return SIX_BUSES.index(bus)


def test_six_bus_partitions_depths_and_layers(six):
    parts = six.partitions
    assert [set(p.buses) for p in parts] == [{"1", "2", "3", "4"}, {"4", "5"}, {"4", "6"}]
    assert [p.diameter_hops for p in parts] == [3, 1, 1]
    assert [p.depth for p in parts] == [3, 1, 1]
    assert all(p.pmu_buses == ("4",) for p in parts)
    assert [p.pmu_eccentricity_hops for p in parts] == [3, 1, 1]
    assert six.n_layers == 3
    assert six.node_depth("p2n2").tolist() == [3, 3, 3, 3, 1, 1]
    assert six.node_depth("pawnn").tolist() == [3] * 6


def test_six_bus_admittance_mask_is_same_or_adjacent_bus(six):
    adj = six.adjacency.toarray()
    expected = np.eye(6, dtype=bool)
    for a, b in SIX_EDGES:
        expected[_n(a), _n(b)] = expected[_n(b), _n(a)] = True
    np.testing.assert_array_equal(adj, expected)


def test_six_bus_pawnn_uses_the_admittance_mask_in_every_layer(six):
    masks = [m.toarray() for m in six.hidden_masks("pawnn")]
    assert len(masks) == 2  # between layers 1-2 and 2-3
    for m in masks:
        np.testing.assert_array_equal(m, six.adjacency.toarray())
    ro = {d: m.toarray() for d, m in six.readout_masks("pawnn").items()}
    assert list(ro) == [3]
    np.testing.assert_array_equal(ro[3], six.adjacency.toarray())


def test_six_bus_p2n2_prunes_the_finished_partitions(six):
    pawnn = [m.toarray() for m in six.hidden_masks("pawnn")]
    p2n2 = [m.toarray() for m in six.hidden_masks("p2n2")]
    cut = [("4", "5"), ("4", "6"), ("5", "4"), ("6", "4")]
    # the paper: zeroed between layers 2 and 3 ...
    for i, j in cut:
        assert pawnn[1][_n(i), _n(j)]
        assert not p2n2[1][_n(i), _n(j)]
    # ... and, with depth counted in hops ({4,5} has one), already between layers 1 and 2
    for i, j in cut:
        assert not p2n2[0][_n(i), _n(j)]
    for m in p2n2:
        assert not m[_n("5")].any() and not m[:, _n("5")].any()
        assert not m[_n("6")].any() and not m[:, _n("6")].any()
        keep = [_n(b) for b in "1234"]
        np.testing.assert_array_equal(m[np.ix_(keep, keep)], six.adjacency.toarray()[np.ix_(keep, keep)])
    # exactly the cut connections plus the finished nodes' self connections go
    removed = {(int(i), int(j)) for i, j in zip(*np.nonzero(pawnn[1] & ~p2n2[1]), strict=True)}
    assert removed == {(_n(i), _n(j)) for i, j in cut} | {(_n("5"), _n("5")),
                                                          (_n("6"), _n("6"))}


def test_six_bus_p2n2_readouts_and_activity(six):
    act = six.active("p2n2")
    assert act.tolist() == [[True] * 6, [True] * 4 + [False] * 2, [True] * 4 + [False] * 2]
    ro = {d: m.toarray() for d, m in six.readout_masks("p2n2").items()}
    assert sorted(ro) == [1, 3]
    # buses 5 and 6 give their output from layer 1, reading themselves and bus 4
    assert set(np.flatnonzero(ro[1][_n("5")])) == {_n("4"), _n("5")}
    assert set(np.flatnonzero(ro[1][_n("6")])) == {_n("4"), _n("6")}
    assert not ro[1][: _n("5")].any()
    assert not ro[3][_n("5")].any() and not ro[3][:, _n("5")].any()
    np.testing.assert_array_equal(ro[3][:4, :4], six.adjacency.toarray()[:4, :4])


def test_six_bus_anchor_mask(six):
    am = six.anchor_mask("p2n2").toarray()
    # every node off the PMU bus reads the PMU bus; the PMU bus reads nothing
    assert set(zip(*np.nonzero(am), strict=True)) == {(_n(b), _n("4")) for b in "12356"}
    assert not six.anchor_mask("pawnn").toarray().any()


def test_six_bus_parameter_counts(six):
    im = np.eye(6, dtype=bool)  # one input per bus
    adj_nnz = int(six.adjacency.toarray().sum())  # 6 + 2 * 5
    assert adj_nnz == 16
    n, out = 6, 2
    pawnn = (6 + n) + 2 * (adj_nnz + n) + adj_nnz * out + n * out
    assert six.parameter_count("pawnn", im) == pawnn
    inner = int(six.adjacency.toarray()[:4, :4].sum())  # 4 + 2 * 3
    ro1 = 2 + 2  # 5 <- {4, 5}, 6 <- {4, 6}
    ro3 = inner
    p2n2 = (6 + n) + 2 * (inner + 4) + (ro1 + ro3) * out + n * out
    assert six.parameter_count("p2n2", im) == p2n2
    assert six.parameter_count("p2n2", im) < six.parameter_count("pawnn", im)
    assert six.parameter_count("p2n2", im, anchor=True) == p2n2 + 5 * out * out
    width = 3
    assert six.parameter_count("pawnn", im, width=width) == (
        6 * width + n * width + 2 * (adj_nnz * width**2 + n * width)
        + adj_nnz * width * out + n * out)
    dense = (n * 6 + n) + 2 * (n * n + n) + n * n * out + n * out
    assert six.parameter_count("dense", im) == dense


def test_input_mask_by_measurement_location(six):
    m = six.input_mask([("2",), ("4", "5"), ("6",)]).toarray()
    assert m.shape == (6, 3)
    assert set(np.flatnonzero(m[:, 0])) == {_n("2")}
    assert set(np.flatnonzero(m[:, 1])) == {_n("4"), _n("5")}
    assert set(np.flatnonzero(m[:, 2])) == {_n("6")}
    with pytest.raises(ValueError, match="unknown bus"):
        six.input_mask([("7",)])
    with pytest.raises(ValueError, match="names no bus"):
        six.input_mask([()])


def test_multi_phase_nodes_share_their_bus_mask():
    buses = ["a", "b", "c"]
    nodes = ["a", "a", "a", "b", "b", "c"]  # three-, two- and one-phase buses
    t = Topology(buses, [("a", "b"), ("b", "c")], nodes, [])
    assert len(t.partitions) == 1 and t.partitions[0].diameter_hops == 2
    assert t.partitions[0].pmu_eccentricity_hops is None
    adj = t.adjacency.toarray()
    assert adj[:3, :3].all() and adj[:3, 3:5].all() and not adj[:3, 5].any()
    assert adj[5, 3:].all()


def test_adjacent_pmu_buses_and_unknown_buses():
    t = Topology(["1", "2", "3", "4"], [("1", "2"), ("2", "3"), ("3", "4")],
                 ["1", "2", "3", "4"], ["2", "3"])
    assert sorted(tuple(p.buses) for p in t.partitions) == [("1", "2"), ("2", "3"), ("3", "4")]
    assert t.n_layers == 1
    with pytest.raises(ValueError, match="unknown bus"):
        Topology(["1"], [("1", "9")], ["1"], [])
    with pytest.raises(ValueError, match="unknown architecture"):
        t.node_depth("mlp")


def test_ieee123_partitions_and_layers(ieee123):
    t = Topology.from_feeder(ieee123)
    assert t.pmu_buses == ["149", "60"]
    parts = t.partitions
    assert [len(p.buses) for p in parts] == [63, 51, 6, 3]
    assert [p.diameter_hops for p in parts] == [16, 18, 5, 2]
    assert parts[0].pmu_buses == ("149", "60")
    assert all(p.pmu_buses == ("60",) for p in parts[1:])
    # the paper's "14" for the area of the PMU at 149 is the farthest bus from 149 (151)
    assert parts[0].pmu_eccentricity_hops == 14
    assert parts[1].pmu_eccentricity_hops == 10
    assert t.n_layers == 18
    covered = set().union(*(p.buses for p in parts))
    assert covered == set(ieee123.bus_names)
    depth = t.node_depth("p2n2")
    assert depth.shape == (247,)
    assert set(depth.tolist()) == {18, 16, 5, 2}
    assert (depth[ieee123.bus_nodes["60"]] == 18).all()
    assert (depth[ieee123.bus_nodes["149"]] == 16).all()
    act = t.active("p2n2").sum(axis=1)
    assert act[0] == 247 and act[-1] == int((depth == 18).sum()) == 103


def test_ieee123_input_mask_and_parameter_ratio(ieee123):
    t = Topology.from_feeder(ieee123)
    plan = make_plan(ieee123, load_scenario("1"))
    layout = InputLayout.from_plan(plan)
    cols = layout_input_buses(ieee123, plan, layout)
    assert len(cols) == layout.size
    by = dict(zip([f"{m}/{f}" for m, f in layout.features] + list(layout.ids), cols,
                  strict=True))
    assert by["pmu-149-va/v_re_pu"] == ("149",)
    assert set(by["pmu-60-L58-ia/i_re_a"]) == {"57", "60"}
    im = t.input_mask(cols).toarray()
    assert im.shape == (247, layout.size)
    assert im.any(axis=0).all()
    p2n2 = t.parameter_count("p2n2", im, width=2)
    pawnn = t.parameter_count("pawnn", im, width=2)
    dense = t.parameter_count("dense", im, width=2)
    assert p2n2 < pawnn < dense
    assert 0.8 < p2n2 / pawnn < 0.95  # two deep partitions hold 229 of the 247 nodes


def test_six_bus_node_depth_rule(six):
    node = six.with_depth_rule("node")
    # chain 1-2-3-4 (PMU at 4) plus 4-5 and 4-6: eccentricities 3, 2, 2, 3 and 1, 1,
    # plus one, capped at the partition depths 3 and 1: nothing left to prune here
    assert node.node_depth("p2n2").tolist() == [3, 3, 3, 3, 1, 1]
    assert node.n_layers == six.n_layers == 3
    assert node.node_depth("pawnn").tolist() == [3] * 6


@pytest.mark.parametrize("anchor", [False, True])
def test_node_rule_keeps_every_partition_measurement_in_view(ieee123, anchor):
    plan = make_plan(ieee123, load_scenario("1"))
    layout = InputLayout.from_plan(plan)
    cols = layout_input_buses(ieee123, plan, layout)
    part = Topology.from_feeder(ieee123)
    node = part.with_depth_rule("node")
    im = part.input_mask(cols).toarray()
    # every input measured inside a partition of a node's bus reaches that node
    own = np.zeros(im.shape, dtype=bool)
    for p in part.partitions:
        rows = np.isin(ieee123.node_bus, p.buses)
        inside = np.array([all(b in p.buses for b in c) for c in cols])
        own[np.ix_(rows, inside)] = True
    field_node = node.receptive_field("p2n2", im, anchor).toarray()
    field_part = part.receptive_field("p2n2", im, anchor).toarray()
    assert (field_node >= own & field_part).all() and (field_node <= field_part).all()
    assert own.sum() > 0.4 * im.size
    d_node, d_part = node.node_depth("p2n2"), part.node_depth("p2n2")
    assert (d_node <= d_part).all() and d_node.max() == d_part.max() == 18
    assert d_node.mean() < 0.9 * d_part.mean()
    ratio = node.parameter_count("p2n2", im, 2) / node.parameter_count("pawnn", im, 2)
    assert ratio < 0.78  # the paper's rule: 0.90
