"""PMU partitions, depths and the PAWNN/P2N2 masks (grid.topology)."""

from __future__ import annotations

import math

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
        adj = six.adjacency.toarray()
        np.testing.assert_array_equal(m[np.ix_(keep, keep)], adj[np.ix_(keep, keep)])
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


# --- meshed graphs, zero-injection chains, hop stride ---------------------------------


def _own_partition_inputs(topo: Topology, cols) -> np.ndarray:
    """(nodes, inputs): the input lies inside a partition of the node's bus."""
    own = np.zeros((topo.n_nodes, len(cols)), dtype=bool)
    for p in topo.partitions:
        rows = np.isin(topo.node_bus, p.buses)
        inside = np.array([all(b in p.buses for b in c) for c in cols])
        own[np.ix_(rows, inside)] = True
    return own


def test_meshed_graph_partitions_count_shortest_paths_and_merge_parallel_branches():
    # a ring 1-2-3-4-5-6-1 with a tail 4-7-8, PMU at 1; 2-3 doubled, 5-6 given twice and
    # reversed, a branch from 8 to itself
    buses = [str(i) for i in range(1, 9)]
    edges = [("1", "2"), ("2", "3"), ("2", "3"), ("3", "4"), ("4", "5"), ("5", "6"),
             ("6", "5"), ("6", "1"), ("4", "7"), ("7", "8"), ("8", "8")]
    t = Topology(buses, edges, buses, ["1"], "node")
    assert t.graph.number_of_edges() == 8
    (p,) = t.partitions
    assert set(p.buses) == set(buses)
    # the ring's far side is 3 hops from 1 either way round; 8 is 5 hops from 1
    assert p.pmu_eccentricity_hops == 5
    assert p.diameter_hops == 5  # 8 to 1: 8-7-4-3-2-1 (or round the other side)
    # two PMUs on the ring cut it in two arcs, and the tail hangs off the second arc
    t2 = Topology(buses, edges, buses, ["1", "4"], "node")
    parts = sorted(tuple(p.buses) for p in t2.partitions)
    assert parts == [("1", "2", "3", "4"), ("1", "4", "5", "6"), ("4", "7", "8")]
    assert [p.diameter_hops for p in t2.partitions] == [3, 3, 2]
    cols = [(b,) for b in buses] + [("3", "4"), ("1", "6")]
    im = t2.input_mask(cols)
    field = t2.receptive_field("p2n2", im).toarray()
    own = _own_partition_inputs(t2, cols)
    off_pmu = ~np.isin(t2.node_bus, t2.pmu_buses)
    assert (field[off_pmu] >= own[off_pmu]).all()
    assert not field[buses.index("8"), buses.index("2")]  # the other side of the cut
    # a PMU bus's own voltage is measured: as in the paper, the shallow partition's
    # nodes stop early and the PMU bus reading out later no longer hears them
    assert not field[buses.index("4"), buses.index("8")]


def test_a_bus_graph_in_pieces_is_refused_naming_the_cut_off_buses():
    from grid.errors import PartitionError

    t = Topology(["1", "2", "3", "4"], [("1", "2"), ("3", "4")], ["1", "2", "3", "4"], ["1"])
    with pytest.raises(PartitionError, match=r"2 pieces, buses 3, 4 are not connected to 1"):
        _ = t.partitions


def _random_meshed(rng: np.random.Generator, n: int, extra: int):
    buses = [f"b{i}" for i in range(n)]
    edges = [(buses[i], buses[int(rng.integers(0, i))]) for i in range(1, n)]
    for _ in range(extra):
        a, b = rng.choice(n, 2, replace=False)
        edges.append((buses[a], buses[b]))
    phases = rng.integers(1, 4, n)
    node_bus = [b for b, k in zip(buses, phases, strict=True) for _ in range(k)]
    return buses, edges, node_bus


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
@pytest.mark.parametrize("stride", [1, 2, 3])
def test_every_node_sees_its_partitions_on_meshed_graphs_at_any_stride(seed, stride):
    rng = np.random.default_rng(seed)
    buses, edges, node_bus = _random_meshed(rng, 40, extra=4)
    pmus = [buses[int(i)] for i in rng.choice(40, 3, replace=False)]
    cols = [(b,) for b in buses] + [(a, b) for a, b in edges[:10]]
    paper_field = None
    for rule in ("partition", "node"):
        t = Topology(buses, edges, node_bus, pmus, rule, hop_stride=stride)
        im = t.input_mask(cols)
        own = _own_partition_inputs(t, cols)
        field = t.receptive_field("p2n2", im).toarray()
        off_pmu = ~np.isin(t.node_bus, pmus)
        assert (field[off_pmu] >= own[off_pmu]).all()
        if paper_field is None:
            paper_field = field
        else:  # the node rule prunes only what the paper's rule does not use
            assert (field >= own & paper_field).all() and (field <= paper_field).all()
        assert t.n_layers == math.ceil(max(p.depth for p in t.partitions) / stride)
        # the counts are the masks' sizes
        lp = t.linear_path_mask("p2n2", im, "partition").toarray()
        assert (lp == (field & t.partition_field(im).toarray())).all()
        assert t.linear_path_count("p2n2", im, "partition") == 2 * int(lp.sum())
        # describe's quick count (partition fields off the PMU buses) is the same
        assert t.linear_path_count("p2n2", im, "partition", exact=False) == 2 * int(lp.sum())
        hm = t.hidden_masks("p2n2")
        ro = t.readout_masks("p2n2")
        act = t.active("p2n2")
        n_in_active = int(im.toarray()[act[0]].sum())
        expected = (n_in_active + int(act[0].sum())
                    + sum(int(m.sum()) + int(act[j + 1].sum()) for j, m in enumerate(hm))
                    + 2 * sum(int(m.sum()) for m in ro.values()) + 2 * t.n_nodes)
        assert t.parameter_count("p2n2", im) == expected
    # a stride-s connection joins buses at most s hops apart, and nothing else
    t = Topology(buses, edges, node_bus, pmus, hop_stride=stride)
    import networkx as nx

    dist = dict(nx.all_pairs_shortest_path_length(t.graph))
    bi = [buses.index(b) for b in node_bus]
    adj = t.adjacency.toarray()
    want = np.array([[dist[buses[i]].get(buses[j], 99) <= stride for j in bi] for i in bi])
    np.testing.assert_array_equal(adj, want)


def test_chain_reduction_folds_chains_and_dead_ends_and_keeps_junctions():
    from grid.topology import reduce_chains

    # 1 - 2 - 3 - 4 - 5 with a dead end 3 - 6 - 7, a zero-injection loop 5 - 8 - 9 - 5
    # and a junction 10 off 4 leading to 11 and 12; loads at 1, 3, 5, 11, 12
    buses = [str(i) for i in range(1, 13)]
    edges = [("1", "2"), ("2", "3"), ("3", "4"), ("4", "5"), ("3", "6"), ("6", "7"),
             ("5", "8"), ("8", "9"), ("9", "5"), ("4", "10"), ("10", "11"), ("10", "12"),
             ("1", "2")]
    red = reduce_chains(buses, edges, {"1", "3", "5", "11", "12"})
    assert red.kept == ("1", "3", "4", "5", "10", "11", "12")  # 4 and 10 are junctions
    assert set(red.edges) == {("1", "3"), ("3", "4"), ("4", "5"), ("4", "10"), ("10", "11"),
                              ("10", "12")}
    assert red.through == {"2": ("1", "3"), "6": ("3",), "7": ("3",), "8": ("5",),
                           "9": ("5",)}
    # nothing to keep but the ends: the whole line folds onto them
    line = reduce_chains(["a", "b", "c", "d"], [("a", "b"), ("b", "c"), ("c", "d")],
                         {"a", "d"})
    assert line.kept == ("a", "d") and line.edges == (("a", "d"),)
    assert line.through == {"b": ("a", "d"), "c": ("a", "d")}


def _long_feeder(n: int = 120, every: int = 10):
    """A three-phase main line of n buses with a load every ``every`` buses and a
    one-phase lateral of four buses ending in a load at every load bus."""
    from grid.topology import Construction

    buses = [f"m{i}" for i in range(n)]
    edges = [(buses[i - 1], buses[i]) for i in range(1, n)]
    loads = {buses[-1]}
    for i in range(every, n, every):
        loads.add(buses[i])
        lat = [f"l{i}_{k}" for k in range(4)]
        buses += lat
        edges += [(f"m{i}", lat[0])] + [(lat[k - 1], lat[k]) for k in range(1, 4)]
        loads.add(lat[-1])
    node_bus = [b for b in buses for _ in range(3 if b.startswith("m") else 1)]
    return Construction, buses, edges, node_bus, loads


def test_construction_auto_reduces_only_beyond_the_layer_cap_and_strides_the_rest():
    construction, buses, edges, node_bus, loads = _long_feeder()
    inj = loads | {"m0"}
    full = construction.build(buses, edges, node_bus, ["m0"], inj, "node", "none", None)
    assert full.n_layers == 119 and not full.reduced and full.hop_stride == 1
    auto = construction.build(buses, edges, node_bus, ["m0"], inj, "node", "auto", 40)
    assert auto.reduced and auto.hop_stride == 1
    # kept: the source, the 12 load buses of the main line and the 11 lateral ends
    assert len(auto.core.buses) == 1 + 12 + 11 and auto.n_layers == 12
    assert auto.describe()["construction"]["layers_unreduced"] == 119
    # eliminated nodes are the line buses between loads and the lateral's first three
    assert auto.eliminated_nodes.size == (120 - 13) * 3 + 11 * 3
    strided = construction.build(buses, edges, node_bus, ["m0"], inj, "node", "none", 40)
    assert not strided.reduced and strided.hop_stride == 3 and strided.n_layers == 40
    # a short feeder keeps the paper's construction under auto
    few = construction.build(buses[:30], edges[:29], [b for b in node_bus if b in buses[:30]],
                             ["m0"], inj, "node", "auto", 40)
    assert not few.reduced and few.n_layers == 29
    # reduced and a cap below its depth: both
    both = construction.build(buses, edges, node_bus, ["m0"], inj, "node", "chains", 5)
    assert both.reduced and both.hop_stride == 3 and both.n_layers == 4


def test_eliminated_nodes_are_read_through_their_chain_ends_and_see_their_partition():
    construction, buses, edges, node_bus, loads = _long_feeder(60)
    c = construction.build(buses, edges, node_bus, ["m0", "m30"], loads | {"m0"}, "node",
                           "chains", 40)
    tm = c.through_mask().toarray()
    core_bus = c.core.node_bus
    for i, node in enumerate(c.eliminated_nodes):
        bus = node_bus[node]
        ends = c.through[bus]
        assert {core_bus[j] for j in np.flatnonzero(tm[i])} == set(ends)
        if bus.startswith("m"):  # a main-line bus between two loads (or a PMU)
            k = int(bus[1:])
            assert ends == (f"m{k // 10 * 10}", f"m{min((k // 10 + 1) * 10, 59)}")
        else:  # the lateral's first buses hang between the main line and its end
            j = bus[1:].split("_")[0]
            assert ends == (f"m{j}", f"l{j}_3")
    # inputs at every bus, also at eliminated ones (they reach the chain ends)
    cols = [(b,) for b in buses]
    mapped = c.map_input_buses(cols)
    assert mapped[buses.index("m5")] == ("m0", "m10")
    im = c.input_mask(cols)
    field = c.node_field("p2n2", im, anchor=True).toarray()
    # every node, eliminated or not, sees every input measured in its partition (a PMU
    # bus's own voltage is measured, see the meshed test)
    full = c.full
    for p in full.partitions:
        rows = np.isin(node_bus, p.buses) & ~np.isin(node_bus, ["m0", "m30"])
        inside = np.array([all(b in p.buses for b in col) for col in cols])
        assert field[np.ix_(rows, inside)].all()


def test_ieee123_is_the_papers_network_under_auto_and_loses_eight_buses_to_chains(ieee123):
    from grid.topology import Construction, injection_buses

    plan = make_plan(ieee123, load_scenario("1"))
    layout = InputLayout.from_plan(plan)
    cols = layout_input_buses(ieee123, plan, layout)
    paper = Topology.from_feeder(ieee123, depth_rule="node")
    auto = Construction.from_feeder(ieee123, depth_rule="node", reduce="auto", max_layers=40)
    assert auto.core is not paper and not auto.reduced and auto.hop_stride == 1
    assert auto.core.describe() == paper.describe()
    im_paper, im_auto = paper.input_mask(cols), auto.input_mask(cols)
    assert (im_paper != im_auto).nnz == 0
    assert auto.parameter_count("p2n2", im_auto, 1, anchor=True) == \
        paper.parameter_count("p2n2", im_paper, 1, anchor=True)
    chains = Construction.from_feeder(ieee123, depth_rule="node", reduce="chains")
    assert chains.reduced and len(chains.core.buses) == 112 and chains.n_layers == 17
    assert sorted(chains.through) == sorted(set(ieee123.bus_names) - set(chains.core.buses))
    assert len(chains.through) == 8 and chains.eliminated_nodes.size == 23
    keep = injection_buses(ieee123)
    assert not keep & set(chains.through)
    assert {"149", "60", ieee123.source_bus} <= set(chains.core.buses)


@pytest.mark.parametrize("seed", range(6))
def test_eccentricities_of_meshed_graphs_by_bounds_equal_networkx(seed):
    import networkx as nx

    from grid.topology import _eccentricities

    rng = np.random.default_rng(seed)
    buses, edges, _ = _random_meshed(rng, 60, extra=int(rng.integers(1, 8)))
    t = Topology(buses, edges, buses, [])
    ecc = _eccentricities(t.bus_adjacency)
    want = nx.eccentricity(t.graph)
    assert ecc.tolist() == [want[b] for b in buses]
