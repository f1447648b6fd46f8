"""PMU partitions and the connection masks of PAWNN and P2N2.

The bus graph (buses joined by branches) is cut at the PMU buses (a vertex cut). Each
connected component of what remains, together with the PMU buses adjacent to it, is a
*partition*; two adjacent PMU buses form a partition of their own. A partition's
*diameter* is the longest shortest path between two of its buses, in hops (branches).

Counting, made precise (the paper is not consistent, this is our choice)::

    depth of a partition     its diameter in hops, at least 1
    depth of a node          rule "partition" (the paper's): the largest depth of the
                             partitions holding its bus (a PMU bus lies in several)
                             rule "node": two more than the largest distance, in hops,
                             from its bus to a bus of a partition holding it (its
                             eccentricity there), capped at that partition's depth
    layers L                 the depth of the deepest partition (the same either way)

    input x --W_in--> h_1 --A_1--> h_2 --A_2--> ... h_L --R--> (vm_pu, va_deg)

``h_l`` is hidden layer ``l`` (1-based). It holds ``width`` neurons per bus-phase node.
``W_in`` follows the *input mask* (an input reaches the nodes of its measurement's bus;
a branch current reaches the nodes of both buses of its branch), so ``h_1`` only knows
what was measured at or next to a node. Every later connection, ``A_l`` between layers
``l`` and ``l + 1`` and the readout ``R`` from a layer to a node's outputs, follows the
*admittance mask*: a weight between two nodes exists only where their buses are the
same or adjacent. One such connection spans one hop, so a node's output read from
layer ``d`` has seen every measurement up to ``d`` hops away: exactly what a partition
of diameter ``d`` needs.

PAWNN uses the admittance mask between every pair of layers and reads every node out
of ``h_L``. P2N2 prunes: a node of depth ``d`` is *active* in layers ``1..d``, gives its
output from ``h_d``, and every connection into or out of it between deeper layers is
cut (``A_l[i, j]`` exists only where both nodes are active in layer ``l + 1``).

The *node* depth rule prunes further and still gives every node's output every
measurement of its partitions: a measurement at bus ``s`` enters ``h_1`` at ``s`` and
travels a shortest path inside the partition one hop a layer, so it is at the path's
bus ``m`` in layer ``dist(s, m) + 1`` and passes on to layer ``dist(s, m) + 2``, where
both ends of the connection must be active. A depth of the eccentricity plus two (or
the partition's depth, which no such path exceeds) is enough for that, and the readout
takes the last hop. Only the outermost buses of a partition (its periphery) need all of
its diameter; a bus at its centre is done after about half. The paper's rule keeps
every bus of a deep partition to the last layer, which on a feeder whose two PMUs leave
two deep partitions holding nearly every bus saves almost nothing.

*Boundary readout* (our addition to P2N2, :meth:`Topology.anchor_mask`): the paper's
separability argument says a partition's state follows from its own measurements once
the voltage of its PMU bus is known. A PMU knows it only to 1 % (a third of that as a
standard deviation, several times the error a linear estimator reaches from the whole
feeder's measurements), so a shallow partition that stops early cannot see the
upstream measurements that pin down its boundary voltage, and a node far from the
substation cannot see the substation's PMU. With the boundary readout the outputs of
every node that is not on a PMU bus also read the outputs of the PMU-bus nodes of its
partitions (a few weights per node; the PMU-bus nodes read none, so there is no cycle);
the hidden layers are pruned exactly as above.

The paper's 6-bus example, read as the chain 1-2-3-4 with buses 5 and 6 hanging off the
PMU bus 4: partitions {1,2,3,4} (diameter 3), {4,5} and {4,6} (diameter 1); 3 layers;
buses 5 and 6 are read out of ``h_1``, so P2N2 zeroes (4,5), (4,6), (5,4), (6,4) (and
the self connections of 5 and 6) between layers 1 and 2 *and* between layers 2 and 3.
The paper says partitions 2 and 3 "have the same diameter of 2" and reads them out
after two weight matrices; in hops {4,5} has diameter 1, and one hop is all the
information bus 5 needs beyond its own bus (the PMU at 4 measures bus 4's voltage and
the current of branch 4-5), so we count hops throughout, as for the number of layers.

Everything here is numpy and networkx; the torch models (``training.models``) only
multiply by these masks.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property
from typing import Any

import networkx as nx
import numpy as np

from grid.feeder import Feeder

ARCHS = ("p2n2", "pawnn")
DEPTH_RULES = ("partition", "node")

P2N2_DESIGN: dict[str, Any] = {"width": 1, "depth_rule": "node", "skip": "partition",
                               "bridge_rank": 16}
"""The P2N2 that ``dsse train`` builds (``training.train.default_config`` reads it): one
neuron per node, the node depth rule, the linear path inside each partition and a
rank-16 bridge across them. ``dsse describe`` counts its parameters from this."""


@dataclass(frozen=True)
class Partition:
    """One part of the PMU vertex cut.

    Attributes:
        buses: its buses, in the order the network lists them.
        pmu_buses: the PMU buses on its boundary.
        diameter_hops: longest shortest path between two of its buses, in hops.
        pmu_eccentricity_hops: largest distance from one of its PMU buses to any of its
            buses (the shortest such distance over its PMU buses); None without a PMU.
    """

    buses: tuple[str, ...]
    pmu_buses: tuple[str, ...]
    diameter_hops: int
    pmu_eccentricity_hops: int | None

    @property
    def depth(self) -> int:
        """Layers the partition needs: its diameter in hops, at least 1."""
        return max(self.diameter_hops, 1)

    def to_json(self) -> dict[str, Any]:
        """JSON form (buses listed)."""
        return {
            "buses": list(self.buses),
            "n_buses": len(self.buses),
            "pmu_buses": list(self.pmu_buses),
            "diameter_hops": self.diameter_hops,
            "depth": self.depth,
            "pmu_eccentricity_hops": self.pmu_eccentricity_hops,
        }


class Topology:
    """Partitions, depths and masks of a network of buses and bus-phase nodes.

    Args:
        buses: bus names in a fixed order.
        edges: branches as (bus1, bus2).
        node_bus: the bus of every node, in node order.
        pmu_buses: buses with a PMU.
        depth_rule: how P2N2 prunes, one of :data:`DEPTH_RULES` (see the module
            docstring): ``partition`` (the paper's rule) or ``node``.

    Raises:
        ValueError: an edge, node or PMU names a bus that is not in ``buses``, or the
            depth rule is unknown.
    """

    def __init__(self, buses: Sequence[str], edges: Sequence[tuple[str, str]],
                 node_bus: Sequence[str], pmu_buses: Sequence[str],
                 depth_rule: str = "partition") -> None:
        if depth_rule not in DEPTH_RULES:
            raise ValueError(f"unknown depth rule {depth_rule!r}; expected one of "
                             f"{', '.join(DEPTH_RULES)}")
        self.depth_rule = depth_rule
        self.buses = list(buses)
        index = {b: i for i, b in enumerate(self.buses)}
        unknown = sorted({b for e in edges for b in e if b not in index}
                         | {b for b in node_bus if b not in index}
                         | {b for b in pmu_buses if b not in index})
        if unknown:
            raise ValueError(f"unknown bus(es): {', '.join(unknown)}")
        self.bus_index = index
        self.edges = [(str(a), str(b)) for a, b in edges]
        self.node_bus = list(node_bus)
        self.pmu_buses = list(dict.fromkeys(pmu_buses))
        self.graph = nx.Graph()
        self.graph.add_nodes_from(self.buses)
        self.graph.add_edges_from(self.edges)

    @classmethod
    def from_feeder(cls, feeder: Feeder, pmu_buses: Sequence[str] | None = None,
                    depth_rule: str = "partition") -> Topology:
        """The topology of a feeder; its own PMU buses when ``pmu_buses`` is None."""
        pmus = list(pmu_buses) if pmu_buses is not None else [p.bus for p in feeder.pmus]
        return cls(feeder.bus_names, [(b.bus1, b.bus2) for b in feeder.branches],
                   feeder.node_bus, pmus, depth_rule)

    def with_depth_rule(self, depth_rule: str) -> Topology:
        """The same network and PMUs under another depth rule (self if it is the same)."""
        if depth_rule == self.depth_rule:
            return self
        return Topology(self.buses, self.edges, self.node_bus, self.pmu_buses, depth_rule)

    @property
    def n_nodes(self) -> int:
        """Number of bus-phase nodes."""
        return len(self.node_bus)

    # --- partitions ----------------------------------------------------------------------

    @cached_property
    def partitions(self) -> list[Partition]:
        """The PMU vertex-cut partitions, largest first (ties: first bus in order)."""
        g = self.graph
        pmus = set(self.pmu_buses)
        rest = g.subgraph([b for b in self.buses if b not in pmus])
        groups: list[set[str]] = []
        for comp in nx.connected_components(rest):
            boundary = {p for p in pmus if any(n in comp for n in g[p])}
            groups.append(set(comp) | boundary)
        for a, b in g.edges:
            if a in pmus and b in pmus:
                groups.append({a, b})
        for p in pmus:
            if g.degree[p] == 0:
                groups.append({p})
        out = []
        for grp in groups:
            sub = g.subgraph(grp)
            if not nx.is_connected(sub):  # cannot happen on a connected bus graph
                raise ValueError(f"partition {sorted(grp)} is not connected")
            diam = nx.diameter(sub) if len(grp) > 1 else 0
            its_pmus = [p for p in self.pmu_buses if p in grp]
            ecc = min(nx.eccentricity(sub, p) for p in its_pmus) if its_pmus else None
            out.append(Partition(
                buses=tuple(sorted(grp, key=self.bus_index.__getitem__)),
                pmu_buses=tuple(its_pmus), diameter_hops=int(diam),
                pmu_eccentricity_hops=None if ecc is None else int(ecc)))
        out.sort(key=lambda p: (-len(p.buses), self.bus_index[p.buses[0]]))
        return out

    @cached_property
    def n_layers(self) -> int:
        """Hidden layers: the depth of the deepest partition."""
        return max(p.depth for p in self.partitions)

    @cached_property
    def bus_depth(self) -> dict[str, int]:
        """Depth of every bus under the depth rule, at least 1.

        ``partition``: the largest depth of the partitions that hold it. ``node``: two
        more than the largest distance from it to a bus of a partition that holds it (its
        eccentricity there), but no more than that partition's depth.
        """
        out: dict[str, int] = {}
        for p in self.partitions:
            if self.depth_rule == "partition" or len(p.buses) == 1:
                depth = dict.fromkeys(p.buses, p.depth)
            else:
                ecc = nx.eccentricity(self.graph.subgraph(p.buses))
                depth = {b: min(e + 2, p.depth) for b, e in ecc.items()}
            for b in p.buses:
                out[b] = max(out.get(b, 0), depth[b], 1)
        return out

    def node_depth(self, arch: str = "p2n2") -> np.ndarray:
        """The layer (1-based) every node gives its output from.

        Raises:
            ValueError: unknown ``arch``.
        """
        _check_arch(arch)
        if arch == "pawnn":
            return np.full(self.n_nodes, self.n_layers, dtype=int)
        return np.array([self.bus_depth[b] for b in self.node_bus], dtype=int)

    def active(self, arch: str = "p2n2") -> np.ndarray:
        """(layers, nodes) bool: node ``i`` has neurons in hidden layer ``l + 1``."""
        depth = self.node_depth(arch)
        return np.arange(1, self.n_layers + 1)[:, None] <= depth[None, :]

    # --- masks ---------------------------------------------------------------------------

    @cached_property
    def adjacency(self) -> np.ndarray:
        """(nodes, nodes) bool admittance mask: the buses are the same or adjacent."""
        nb = np.array([self.bus_index[b] for b in self.node_bus])
        bus_adj = np.eye(len(self.buses), dtype=bool)
        for a, b in self.edges:
            i, j = self.bus_index[a], self.bus_index[b]
            bus_adj[i, j] = bus_adj[j, i] = True
        return bus_adj[np.ix_(nb, nb)]

    def hidden_masks(self, arch: str = "p2n2") -> list[np.ndarray]:
        """Masks between consecutive hidden layers, ``L - 1`` of them.

        ``masks[l - 1][i, j]`` (layers 1-based) is True where node ``j`` of layer ``l``
        feeds node ``i`` of layer ``l + 1``.
        """
        act = self.active(arch)
        adj = self.adjacency
        return [adj & act[j + 1][:, None] & act[j + 1][None, :]
                for j in range(self.n_layers - 1)]

    def readout_masks(self, arch: str = "p2n2") -> dict[int, np.ndarray]:
        """Masks from a hidden layer to the outputs, keyed by the (1-based) layer.

        ``masks[d][i, j]`` is True where node ``j`` of layer ``d`` feeds node ``i``'s
        outputs; only nodes whose depth is ``d`` have rows there.
        """
        depth = self.node_depth(arch)
        act = self.active(arch)
        adj = self.adjacency
        return {int(d): adj & (depth == d)[:, None] & act[d - 1][None, :]
                for d in sorted(set(depth.tolist()))}

    def anchor_mask(self, arch: str = "p2n2") -> np.ndarray:
        """(nodes, nodes) bool: node ``i``'s outputs also read node ``j``'s outputs.

        The boundary readout (our addition to P2N2, see the module docstring): a node
        that is not on a PMU bus reads the outputs of the PMU-bus nodes of its
        partitions. Empty for PAWNN, which has no partitions.
        """
        _check_arch(arch)
        out = np.zeros((self.n_nodes, self.n_nodes), dtype=bool)
        if arch == "pawnn":
            return out
        nodes_of: dict[str, list[int]] = {}
        for i, b in enumerate(self.node_bus):
            nodes_of.setdefault(b, []).append(i)
        pmus = set(self.pmu_buses)
        for p in self.partitions:
            targets = [i for b in p.buses if b not in pmus for i in nodes_of.get(b, [])]
            sources = [j for b in p.pmu_buses for j in nodes_of.get(b, [])]
            out[np.ix_(targets, sources)] = True
        return out

    def partition_field(self, input_mask: np.ndarray) -> np.ndarray:
        """(nodes, inputs) bool: the input is measured inside a partition of the node's bus.

        An input's buses are those of the nodes it feeds (``input_mask``); it lies inside
        a partition when all of them do. This is what the paper's separability asks of a
        node: its own partitions' measurements (the boundary readout brings the rest).
        """
        member = np.zeros((len(self.buses), len(self.partitions)), dtype=bool)
        for j, p in enumerate(self.partitions):
            member[[self.bus_index[b] for b in p.buses], j] = True
        nb = np.array([self.bus_index[b] for b in self.node_bus])
        node_member = member[nb]  # (nodes, partitions)
        # input k lies inside partition j when every node it feeds is a member of j
        outside = (input_mask.T.astype(np.int64) @ (~node_member).astype(np.int64)) > 0
        return (node_member.astype(np.int64) @ (~outside).T.astype(np.int64)) > 0

    def input_mask(self, input_buses: Sequence[Sequence[str]]) -> np.ndarray:
        """(nodes, inputs) bool: input ``k`` feeds the nodes of the buses it names.

        Args:
            input_buses: for every input column, the buses of its measurement (one bus,
                or the two buses of a branch for a current).

        Raises:
            ValueError: an input names an unknown bus or none at all.
        """
        nb = np.array([self.bus_index[b] for b in self.node_bus])
        out = np.zeros((self.n_nodes, len(input_buses)), dtype=bool)
        for k, buses in enumerate(input_buses):
            if not buses:
                raise ValueError(f"input {k} names no bus")
            for b in buses:
                if b not in self.bus_index:
                    raise ValueError(f"input {k} names unknown bus {b!r}")
                out[:, k] |= nb == self.bus_index[b]
        return out

    def receptive_field(self, arch: str, input_mask: np.ndarray, anchor: bool = False,
                        ) -> np.ndarray:
        """(nodes, inputs) bool: the inputs each node's outputs depend on.

        Args:
            arch: ``p2n2`` or ``pawnn``.
            input_mask: the (nodes, inputs) input mask.
            anchor: include what the boundary readout brings in.
        """
        act = self.active(arch)
        reach = input_mask & act[0][:, None]
        fields = {1: reach}
        for layer, m in enumerate(self.hidden_masks(arch), start=2):
            reach = (m.astype(np.int64) @ reach.astype(np.int64)) > 0
            fields[layer] = reach
        out = np.zeros(input_mask.shape, dtype=bool)
        for d, m in self.readout_masks(arch).items():
            out |= (m.astype(np.int64) @ fields[d].astype(np.int64)) > 0
        if anchor:
            out |= (self.anchor_mask(arch).astype(np.int64) @ out.astype(np.int64)) > 0
        return out

    # --- sizes ---------------------------------------------------------------------------

    def parameter_count(self, arch: str, n_inputs_mask: np.ndarray, width: int = 1,
                        n_outputs_per_node: int = 2, anchor: bool = False) -> int:
        """Weights and biases of a network of this topology.

        Args:
            arch: ``p2n2``, ``pawnn`` or ``dense`` (every layer fully connected, every
                node read out of the last layer, same width).
            n_inputs_mask: the (nodes, inputs) input mask.
            width: neurons per node.
            n_outputs_per_node: outputs of every node (magnitude and angle).
            anchor: count P2N2's boundary readout (every output of a node reads every
                output of its anchor nodes).
        """
        k, n_out = width, n_outputs_per_node
        n, n_in = n_inputs_mask.shape
        if arch == "dense":
            L = self.n_layers
            return (n * k * n_in + n * k) + (L - 1) * ((n * k) ** 2 + n * k) + \
                (n * k) * (n * n_out) + n * n_out
        act = self.active(arch)
        count = int(n_inputs_mask[act[0]].sum()) * k + int(act[0].sum()) * k
        for j, m in enumerate(self.hidden_masks(arch)):
            count += int(m.sum()) * k * k + int(act[j + 1].sum()) * k
        for m in self.readout_masks(arch).values():
            count += int(m.sum()) * k * n_out
        if anchor:
            count += int(self.anchor_mask(arch).sum()) * n_out * n_out
        return count + n * n_out

    def linear_path_mask(self, arch: str, input_mask: np.ndarray, skip: str) -> np.ndarray:
        """(nodes, inputs) bool: the inputs the linear input-to-output path reads per node.

        Args:
            arch: ``p2n2``, ``pawnn`` or ``dense``.
            input_mask: the (nodes, inputs) input mask.
            skip: ``none``, ``field`` (what the network itself sees), ``partition`` (P2N2:
                that, inside the node's own partitions) or ``dense`` (every input).
        """
        if skip == "none":
            return np.zeros(input_mask.shape, dtype=bool)
        if skip == "dense" or arch == "dense":
            return np.ones(input_mask.shape, dtype=bool)
        field = self.receptive_field(arch, input_mask)
        if skip == "partition" and arch == "p2n2":
            field &= self.partition_field(input_mask)
        return field

    def linear_path_count(self, arch: str, input_mask: np.ndarray, skip: str,
                          bridge_rank: int = 0, n_outputs_per_node: int = 2) -> int:
        """Weights of the linear input-to-output path of a network (and its bridge).

        Args:
            arch: ``p2n2``, ``pawnn`` or ``dense``.
            input_mask: the (nodes, inputs) input mask.
            skip: as :meth:`linear_path_mask`.
            bridge_rank: rank of the low-rank bridge beside the path.
            n_outputs_per_node: outputs of every node.
        """
        n, n_in = input_mask.shape
        path = int(self.linear_path_mask(arch, input_mask, skip).sum())
        return n_outputs_per_node * path + bridge_rank * (n_in + n_outputs_per_node * n)

    def describe(self) -> dict[str, Any]:
        """Partitions, depths and layer count (JSON-ready)."""
        return {
            "pmu_buses": self.pmu_buses,
            "buses": len(self.buses),
            "nodes": self.n_nodes,
            "partitions": [p.to_json() for p in self.partitions],
            "layers": self.n_layers,
            "depth_rule": self.depth_rule,
        }


def measurement_buses(feeder: Feeder, kind: str, bus: str, element: str | None) -> tuple[str, ...]:
    """The buses an input of a measurement reaches: its bus, or both ends of its branch."""
    if kind == "current_phasor" and element:
        br = feeder.branch(element)
        return (br.bus1, br.bus2)
    return (bus,)


def layout_input_buses(feeder: Feeder, plan: Any, layout: Any) -> list[tuple[str, ...]]:
    """Buses of every column of an :class:`~grid.features.InputLayout` vector.

    Feature columns and the indicator of a measurement reach the same buses.

    Args:
        feeder: the feeder.
        plan: the :class:`~grid.measurements.MeasurementPlan` the layout was made from.
        layout: the :class:`~grid.features.InputLayout`.
    """
    by_id = plan.by_id()
    per_meas = [measurement_buses(feeder, by_id[mid].kind, by_id[mid].bus, by_id[mid].element)
                for mid in layout.ids]
    index = {mid: i for i, mid in enumerate(layout.ids)}
    return [per_meas[index[mid]] for mid, _ in layout.features] + per_meas


def _check_arch(arch: str) -> None:
    if arch not in ARCHS:
        raise ValueError(f"unknown architecture {arch!r}; expected one of {', '.join(ARCHS)}")
