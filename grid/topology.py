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

*Meshed feeders.* Nothing above needs a tree. Parallel branches (a bank of single-phase
units between two buses) are one edge of the bus graph and a branch from a bus to itself
is none; loops are allowed: a partition's diameter and eccentricities are shortest paths
inside it, so a loop only shortens them. A bus graph in several pieces (an island cut off
by open switches) has no P2N2: :class:`PartitionError` names the buses cut off.

*Zero-injection chains* (our addition for real feeders, :class:`Construction`): a public
feeder has most of its buses without load or generation (851 of the European LV
feeder's 907), so the paper's depth rule makes the network as deep as the feeder is long
in line sections (165 layers there). Such a bus with two neighbours carries the same
current in as out: Kron reduction eliminates it exactly (its voltage is a fixed linear
combination of its two neighbours', ``V_e = -Y_ee^-1 Y_eT V_T``) and joins its neighbours
by one edge; a bus without injection and a single neighbour (a dead end) is eliminated
likewise. Repeated until nothing changes, this leaves the buses that matter (loads,
generators, capacitors, regulator ends, the source and the PMU buses) and the junctions
between them, and depth counts hops between those. The network is built on that reduced
graph only; an eliminated node has no neurons and takes its outputs (``vm_pu`` and
``va_deg``) from a linear map, the *through readout*, of the outputs of the nodes of the
kept buses it was eliminated onto (the two ends of its chain, all their phases): the
physics of the elimination itself, fitted by least squares on the training truth and
trained with the rest. Reduction is ``auto`` by default: used only where the paper's
construction would exceed ``max_layers`` (40), so IEEE 123 (18 layers) keeps the paper's
network exactly.

*Hop stride*: where even the reduced graph is deeper than ``max_layers`` hops, every
connection spans ``s = ceil(depth / max_layers)`` hops (the admittance mask becomes
"buses at most ``s`` hops apart", the structure of ``(I + A)^s``); a partition of
diameter ``D`` then needs ``ceil(D / s)`` layers and a node under the node rule
``min(ceil(ecc / s) + 2, ceil(D / s))``, by the argument above taken ``s`` hops a layer.

Masks are scipy sparse matrices and receptive fields are propagated bus by bus (the
nodes of a bus share its connections and depth), never as dense node-by-node products.

Everything here is numpy, scipy and networkx; the torch models (``training.models``)
only multiply by these masks.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property
from typing import Any

import networkx as nx
import numpy as np
import scipy.sparse as sp
from scipy.sparse import csgraph

from grid.errors import PartitionError
from grid.feeder import Feeder

ARCHS = ("p2n2", "pawnn")
DEPTH_RULES = ("partition", "node")
REDUCE_MODES = ("auto", "chains", "none")
MAX_LAYERS = 40
"""The most hidden layers ``auto`` construction builds (see the module docstring)."""

P2N2_DESIGN: dict[str, Any] = {"width": 1, "depth_rule": "node", "skip": "partition",
                               "bridge_rank": 16, "reduce": "auto", "max_layers": MAX_LAYERS}
"""The P2N2 that ``dsse train`` builds (``training.train.default_config`` reads it): one
neuron per node, the node depth rule, the linear path inside each partition, a rank-16
bridge across them, zero-injection chains eliminated where the paper's construction
would exceed 40 layers. ``dsse describe`` counts its parameters from this."""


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
        """Hops the partition needs: its diameter in hops, at least 1."""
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


def _as_csr(mask: Any) -> sp.csr_matrix:
    """A boolean mask (dense or sparse) as a CSR matrix of bools."""
    return sp.csr_matrix(mask).astype(bool)


def _bool_product(a: sp.spmatrix, b: sp.spmatrix) -> sp.csr_matrix:
    """The boolean product of two sparse masks (no integer counts kept)."""
    out = (sp.csr_matrix(a, dtype=np.int32) @ sp.csr_matrix(b, dtype=np.int32)).tocsr()
    out.data = np.ones_like(out.data, dtype=np.int32)
    return out.astype(bool)


def _pack(mask: np.ndarray) -> np.ndarray:
    """(rows, n) bool as (rows, words) uint64 bit sets."""
    b = np.packbits(mask, axis=1)
    pad = (-b.shape[1]) % 8
    if pad:
        b = np.concatenate([b, np.zeros((b.shape[0], pad), dtype=np.uint8)], axis=1)
    return np.ascontiguousarray(b).view(np.uint64)


def _unpack(bits: np.ndarray, n: int) -> np.ndarray:
    """The inverse of :func:`_pack`."""
    return np.unpackbits(np.ascontiguousarray(bits).view(np.uint8), axis=1,
                         count=n).astype(bool)


def _or_product(mask: sp.spmatrix, bits: np.ndarray) -> np.ndarray:
    """Row ``i`` of the result: the OR of the rows ``j`` of ``bits`` where ``mask[i, j]``.

    Args:
        mask: (rows, n) sparse mask.
        bits: (n, words) bit sets.
    """
    m = mask if isinstance(mask, sp.csr_matrix) and mask.has_sorted_indices else \
        sp.csr_matrix(mask, copy=True)
    m.sort_indices()
    out = np.zeros((m.shape[0], bits.shape[1]), dtype=bits.dtype)
    lengths = np.diff(m.indptr)
    # one pass per entry of the fullest row, each over the rows that have that many
    for k in range(int(lengths.max()) if lengths.size else 0):
        rows = np.flatnonzero(lengths > k)
        out[rows] |= bits[m.indices[m.indptr[rows] + k]]
    return out


def _bfs_distances(adj: sp.csr_matrix, source: int) -> np.ndarray:
    return csgraph.shortest_path(adj, unweighted=True, directed=False, indices=[source])[0]


def _eccentricities(adj: sp.csr_matrix) -> np.ndarray:
    """Hop eccentricity of every vertex of a connected graph (symmetric, no loops).

    A tree takes three breadth-first searches (every farthest vertex is an end of a
    diameter). A meshed graph takes the bounding algorithm of Takes and Kosters (2011):
    searches from vertices of extreme bounds tighten every vertex's lower and upper
    bound until they meet, a few dozen searches on a feeder with a few loops.
    """
    n = adj.shape[0]
    if n == 1:
        return np.zeros(1, dtype=int)
    if adj.nnz // 2 == n - 1:
        d0 = _bfs_distances(adj, 0)
        a = int(np.argmax(d0))
        da = _bfs_distances(adj, a)
        b = int(np.argmax(da))
        db = _bfs_distances(adj, b)
        return np.maximum(da, db).astype(int)
    lower = np.zeros(n, dtype=np.int64)
    upper = np.full(n, np.iinfo(np.int64).max)
    open_ = np.ones(n, dtype=bool)
    pick_high = False
    while open_.any():
        cand = np.flatnonzero(open_)
        w = int(cand[np.argmax(upper[cand])] if pick_high else cand[np.argmin(lower[cand])])
        pick_high = not pick_high
        d = _bfs_distances(adj, w).astype(np.int64)
        e = int(d.max())
        lower = np.maximum(lower, np.maximum(d, e - d))
        upper = np.minimum(upper, e + d)
        lower[w] = upper[w] = e
        open_ &= lower != upper
    return lower.astype(int)


class Topology:
    """Partitions, depths and masks of a network of buses and bus-phase nodes.

    Args:
        buses: bus names in a fixed order.
        edges: branches as (bus1, bus2); parallel branches are one edge and a branch
            from a bus to itself is none. Loops are allowed.
        node_bus: the bus of every node, in node order.
        pmu_buses: buses with a PMU.
        depth_rule: how P2N2 prunes, one of :data:`DEPTH_RULES` (see the module
            docstring): ``partition`` (the paper's rule) or ``node``.
        hop_stride: hops one connection spans (1: the paper's admittance mask).

    Raises:
        ValueError: an edge, node or PMU names a bus that is not in ``buses``, the
            depth rule is unknown or the stride is below 1.
    """

    def __init__(self, buses: Sequence[str], edges: Sequence[tuple[str, str]],
                 node_bus: Sequence[str], pmu_buses: Sequence[str],
                 depth_rule: str = "partition", hop_stride: int = 1) -> None:
        if depth_rule not in DEPTH_RULES:
            raise ValueError(f"unknown depth rule {depth_rule!r}; expected one of "
                             f"{', '.join(DEPTH_RULES)}")
        if hop_stride < 1:
            raise ValueError(f"hop stride must be at least 1, got {hop_stride}")
        self.depth_rule = depth_rule
        self.hop_stride = int(hop_stride)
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
        self.graph.add_edges_from((a, b) for a, b in self.edges if a != b)
        self._node_bus_idx = np.array([index[b] for b in self.node_bus], dtype=int)

    @classmethod
    def from_feeder(cls, feeder: Feeder, pmu_buses: Sequence[str] | None = None,
                    depth_rule: str = "partition") -> Topology:
        """The topology of a feeder (not reduced); its own PMU buses when ``pmu_buses`` is None."""
        pmus = list(pmu_buses) if pmu_buses is not None else [p.bus for p in feeder.pmus]
        return cls(feeder.bus_names, feeder_edges(feeder), feeder.node_bus, pmus, depth_rule)

    def with_depth_rule(self, depth_rule: str) -> Topology:
        """The same network and PMUs under another depth rule (self if it is the same)."""
        if depth_rule == self.depth_rule:
            return self
        return self._sibling(depth_rule, self.hop_stride)

    def with_hop_stride(self, hop_stride: int) -> Topology:
        """The same network and PMUs with another hop stride (self if it is the same)."""
        if hop_stride == self.hop_stride:
            return self
        return self._sibling(self.depth_rule, hop_stride)

    def _sibling(self, depth_rule: str, hop_stride: int) -> Topology:
        """The same graph under other rules, sharing what does not depend on them."""
        out = Topology(self.buses, self.edges, self.node_bus, self.pmu_buses, depth_rule,
                       hop_stride)
        for key in ("partitions", "bus_adjacency", "incidence", "nodes_per_bus", "_step"):
            if key in self.__dict__:
                out.__dict__[key] = self.__dict__[key]
        if "partitions" in self.__dict__:
            out._ecc = self._ecc
        return out

    @property
    def n_nodes(self) -> int:
        """Number of bus-phase nodes."""
        return len(self.node_bus)

    # --- bus-level structure -------------------------------------------------------------

    @cached_property
    def bus_adjacency(self) -> sp.csr_matrix:
        """(buses, buses) symmetric 0/1 adjacency of the bus graph, no self loops."""
        n = len(self.buses)
        rows, cols = [], []
        for a, b in self.graph.edges:
            i, j = self.bus_index[a], self.bus_index[b]
            rows += [i, j]
            cols += [j, i]
        return sp.csr_matrix((np.ones(len(rows), dtype=np.int8), (rows, cols)), shape=(n, n))

    @cached_property
    def bus_reach(self) -> sp.csr_matrix:
        """(buses, buses) bool: at most ``hop_stride`` hops apart (the same bus included)."""
        step = (sp.identity(len(self.buses), dtype=np.int8, format="csr")
                + self.bus_adjacency).astype(bool)
        out = step
        for _ in range(self.hop_stride - 1):
            out = _bool_product(out, step)
        return sp.csr_matrix(out)

    @cached_property
    def incidence(self) -> sp.csr_matrix:
        """(nodes, buses) bool: the bus of every node."""
        n = self.n_nodes
        return sp.csr_matrix((np.ones(n, dtype=bool), (np.arange(n), self._node_bus_idx)),
                             shape=(n, len(self.buses)))

    @cached_property
    def nodes_per_bus(self) -> np.ndarray:
        """(buses,) how many nodes every bus has."""
        return np.bincount(self._node_bus_idx, minlength=len(self.buses))

    def _expand(self, bus_mask: sp.spmatrix) -> sp.csr_matrix:
        """A (buses, buses) mask as the (nodes, nodes) mask of their nodes."""
        p = sp.csr_matrix(self.incidence, dtype=np.int8)
        return _bool_product(_bool_product(p, bus_mask), p.T)

    # --- partitions ----------------------------------------------------------------------

    @cached_property
    def partitions(self) -> list[Partition]:
        """The PMU vertex-cut partitions, largest first (ties: first bus in order).

        Raises:
            PartitionError: the bus graph is in several pieces.
        """
        g = self.graph
        n_comp, labels = csgraph.connected_components(self.bus_adjacency, directed=False)
        if n_comp > 1:
            main = int(labels[self.bus_index[self.pmu_buses[0]]]) if self.pmu_buses else \
                int(np.bincount(labels).argmax())
            cut = [b for b, lab in zip(self.buses, labels, strict=True) if lab != main]
            shown = ", ".join(cut[:8]) + (f", … ({len(cut)} buses)" if len(cut) > 8 else "")
            raise PartitionError(
                f"no P2N2 partitions: the bus graph is in {n_comp} pieces, buses {shown} "
                f"are not connected to {self.buses[int(np.flatnonzero(labels == main)[0])]}"
                " (an island left by an open switch?); P2N2 needs one connected network")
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
        self._ecc: dict[tuple[str, ...], np.ndarray] = {}
        for grp in groups:
            buses = tuple(sorted(grp, key=self.bus_index.__getitem__))
            idx = np.array([self.bus_index[b] for b in buses])
            ecc = _eccentricities(self.bus_adjacency[idx][:, idx].tocsr())
            self._ecc[buses] = ecc
            its_pmus = [p for p in self.pmu_buses if p in grp]
            pe = min(int(ecc[buses.index(p)]) for p in its_pmus) if its_pmus else None
            out.append(Partition(buses=buses, pmu_buses=tuple(its_pmus),
                                 diameter_hops=int(ecc.max()), pmu_eccentricity_hops=pe))
        out.sort(key=lambda p: (-len(p.buses), self.bus_index[p.buses[0]]))
        return out

    def _layers_for(self, hops: int) -> int:
        return max(1, math.ceil(hops / self.hop_stride))

    @cached_property
    def depth_hops(self) -> int:
        """Depth of the deepest partition, in hops."""
        return max(p.depth for p in self.partitions)

    @cached_property
    def n_layers(self) -> int:
        """Hidden layers: the depth of the deepest partition (in strides of hops)."""
        return self._layers_for(self.depth_hops)

    @cached_property
    def bus_depth(self) -> dict[str, int]:
        """The layer every bus gives its output from (depth rule and stride), at least 1.

        ``partition``: the largest depth of the partitions that hold it. ``node``: two
        more than the largest distance from it to a bus of a partition that holds it (its
        eccentricity there), but no more than that partition's depth; distances and
        depths in strides of ``hop_stride`` hops, rounded up.
        """
        out: dict[str, int] = {}
        parts = self.partitions
        for p in parts:
            full = self._layers_for(p.depth)
            if self.depth_rule == "partition" or len(p.buses) == 1:
                depth = np.full(len(p.buses), full)
            else:
                ecc = self._ecc[p.buses]
                depth = np.minimum(np.ceil(ecc / self.hop_stride).astype(int) + 2, full)
            for b, d in zip(p.buses, depth.tolist(), strict=True):
                out[b] = max(out.get(b, 0), int(d), 1)
        return out

    def _bus_depth_vec(self, arch: str) -> np.ndarray:
        _check_arch(arch)
        if arch == "pawnn":
            return np.full(len(self.buses), self.n_layers, dtype=int)
        return np.array([self.bus_depth[b] for b in self.buses], dtype=int)

    def node_depth(self, arch: str = "p2n2") -> np.ndarray:
        """The layer (1-based) every node gives its output from.

        Raises:
            ValueError: unknown ``arch``.
        """
        return self._bus_depth_vec(arch)[self._node_bus_idx]

    def _bus_active(self, arch: str) -> np.ndarray:
        depth = self._bus_depth_vec(arch)
        return np.arange(1, self.n_layers + 1)[:, None] <= depth[None, :]

    def active(self, arch: str = "p2n2") -> np.ndarray:
        """(layers, nodes) bool: node ``i`` has neurons in hidden layer ``l + 1``."""
        return self._bus_active(arch)[:, self._node_bus_idx]

    # --- masks (sparse) ------------------------------------------------------------------

    @cached_property
    def adjacency(self) -> sp.csr_matrix:
        """(nodes, nodes) sparse bool admittance mask: same or adjacent buses.

        Adjacent: at most ``hop_stride`` hops apart.
        """
        return self._expand(self.bus_reach)

    @staticmethod
    def _restrict(mask: sp.spmatrix, rows: np.ndarray, cols: np.ndarray) -> sp.csr_matrix:
        left = sp.diags(rows.astype(np.int8), dtype=np.int8)
        right = sp.diags(cols.astype(np.int8), dtype=np.int8)
        return sp.csr_matrix(left @ sp.csr_matrix(mask, dtype=np.int8) @ right).astype(bool)

    def hidden_masks(self, arch: str = "p2n2") -> list[sp.csr_matrix]:
        """Masks between consecutive hidden layers, ``L - 1`` sparse (nodes, nodes) bools.

        ``masks[l - 1][i, j]`` (layers 1-based) is True where node ``j`` of layer ``l``
        feeds node ``i`` of layer ``l + 1``.
        """
        act = self.active(arch)
        adj = self.adjacency
        out = []
        for j in range(self.n_layers - 1):
            m = self._restrict(adj, act[j + 1], act[j + 1])
            m.eliminate_zeros()
            out.append(m)
        return out

    def readout_masks(self, arch: str = "p2n2") -> dict[int, sp.csr_matrix]:
        """Masks from a hidden layer to the outputs, keyed by the (1-based) layer.

        ``masks[d][i, j]`` is True where node ``j`` of layer ``d`` feeds node ``i``'s
        outputs; only nodes whose depth is ``d`` have rows there.
        """
        depth = self.node_depth(arch)
        act = self.active(arch)
        out = {}
        for d in sorted(set(depth.tolist())):
            m = self._restrict(self.adjacency, depth == d, act[d - 1])
            m.eliminate_zeros()
            out[int(d)] = m
        return out

    def _bus_anchor(self, arch: str) -> sp.csr_matrix:
        n = len(self.buses)
        if arch == "pawnn":
            return sp.csr_matrix((n, n), dtype=bool)
        pmus = set(self.pmu_buses)
        pairs: set[tuple[int, int]] = set()
        for p in self.partitions:
            src = [self.bus_index[b] for b in p.pmu_buses]
            for b in p.buses:
                if b not in pmus:
                    pairs.update((self.bus_index[b], s) for s in src)
        if not pairs:
            return sp.csr_matrix((n, n), dtype=bool)
        r, c = zip(*sorted(pairs), strict=True)
        return sp.csr_matrix((np.ones(len(r), dtype=bool), (r, c)), shape=(n, n))

    def anchor_mask(self, arch: str = "p2n2") -> sp.csr_matrix:
        """(nodes, nodes) sparse bool: node ``i``'s outputs also read node ``j``'s outputs.

        The boundary readout (our addition to P2N2, see the module docstring): a node
        that is not on a PMU bus reads the outputs of the PMU-bus nodes of its
        partitions. Empty for PAWNN, which has no partitions.
        """
        _check_arch(arch)
        return self._expand(self._bus_anchor(arch))

    def input_mask(self, input_buses: Sequence[Sequence[str]]) -> sp.csr_matrix:
        """(nodes, inputs) sparse bool: input ``k`` feeds the nodes of the buses it names.

        Args:
            input_buses: for every input column, the buses of its measurement (one bus,
                or the two buses of a branch for a current).

        Raises:
            ValueError: an input names an unknown bus or none at all.
        """
        rows, cols = [], []
        for k, buses in enumerate(input_buses):
            if not buses:
                raise ValueError(f"input {k} names no bus")
            for b in dict.fromkeys(buses):
                if b not in self.bus_index:
                    raise ValueError(f"input {k} names unknown bus {b!r}")
                rows.append(self.bus_index[b])
                cols.append(k)
        bus_in = sp.csr_matrix((np.ones(len(rows), dtype=np.int8), (rows, cols)),
                               shape=(len(self.buses), len(input_buses)))
        return _bool_product(self.incidence, bus_in)

    def _input_groups(self, input_mask: Any) -> tuple[sp.csr_matrix, np.ndarray, np.ndarray]:
        """Inputs grouped by the set of buses they feed.

        Returns:
            (buses, groups) bool membership, (groups,) inputs per group, (inputs,) the
            group of every input.
        """
        im = _as_csr(input_mask)
        col_bus = _bool_product(im.T, self.incidence).tocsr()  # (inputs, buses)
        col_bus.sort_indices()
        keys: dict[bytes, int] = {}
        group = np.empty(col_bus.shape[0], dtype=int)
        for k in range(col_bus.shape[0]):
            key = col_bus.indices[col_bus.indptr[k]:col_bus.indptr[k + 1]].tobytes()
            group[k] = keys.setdefault(key, len(keys))
        n_g = len(keys)
        counts = np.bincount(group, minlength=n_g)
        first = np.zeros(n_g, dtype=int)
        first[group[::-1]] = np.arange(group.size)[::-1]
        member = col_bus[first].T.tocsr()  # (buses, groups)
        return member, counts, group

    def _bus_partition_member(self) -> np.ndarray:
        member = np.zeros((len(self.buses), len(self.partitions)), dtype=bool)
        for j, p in enumerate(self.partitions):
            member[[self.bus_index[b] for b in p.buses], j] = True
        return member

    def _bus_partition_field(self, member_g: sp.csr_matrix) -> np.ndarray:
        """(buses, groups) bool: the group lies inside a partition of the bus."""
        member = self._bus_partition_member()
        outside = (sp.csr_matrix(member_g.T, dtype=np.int32)
                   @ (~member).astype(np.int32)) > 0  # (groups, partitions)
        inside = (~np.asarray(outside)).astype(np.int32)
        return (member.astype(np.int32) @ inside.T) > 0

    def _spread(self, bits: np.ndarray) -> np.ndarray:
        """One connection of the bus mask on bit sets.

        ``hop_stride`` OR steps over the buses' neighbours: the structure of ``(I + A)^s``.
        """
        step = self._step
        for _ in range(self.hop_stride):
            bits = _or_product(step, bits)
        return bits

    @cached_property
    def _step(self) -> sp.csr_matrix:
        return sp.csr_matrix(sp.identity(len(self.buses), dtype=np.int8, format="csr")
                             + self.bus_adjacency)

    def _bus_field(self, arch: str, member_g: sp.csr_matrix, anchor: bool) -> np.ndarray:
        """(buses, groups) bool: the input groups each bus's outputs depend on.

        Propagated layer by layer as bit sets (one bit per group, 64 to a word), so a
        layer costs a gather and an OR per branch end and hop of the stride.
        """
        act = self._bus_active(arch)
        depth = self._bus_depth_vec(arch)
        n_groups = member_g.shape[1]
        f = _pack(member_g.toarray() & act[0][:, None])
        out = np.zeros(f.shape, dtype=np.uint64)
        for layer in range(1, self.n_layers + 1):
            rows = depth == layer
            if layer < self.n_layers:
                a = act[layer]
                f_a = f.copy()
                f_a[~a] = 0
                nxt = self._spread(f_a)
                if rows.any():  # the finishing buses read f, which f_a lacks only on them
                    fin = f.copy()
                    fin[a] = 0
                    out[rows] = nxt[rows] | self._spread(fin)[rows]
                nxt[~a] = 0
                f = nxt
            elif rows.any():  # f is zero outside the layer's active buses
                out[rows] = self._spread(f)[rows]
        if anchor:
            out |= _or_product(self._bus_anchor(arch), out)
        return _unpack(out, n_groups)

    def _to_nodes(self, bus_field: np.ndarray, group: np.ndarray) -> sp.csr_matrix:
        """A (buses, groups) field as the (nodes, inputs) mask."""
        cols = sp.csr_matrix((np.ones(group.size, dtype=np.int8),
                              (group, np.arange(group.size))),
                             shape=(bus_field.shape[1], group.size))
        bf = sp.csr_matrix(bus_field, dtype=np.int8)
        return _bool_product(_bool_product(self.incidence, bf), cols)

    def partition_field(self, input_mask: Any) -> sp.csr_matrix:
        """(nodes, inputs) bool: the input is measured inside a partition of the node's bus.

        An input's buses are those of the nodes it feeds (``input_mask``); it lies inside
        a partition when all of them do. This is what the paper's separability asks of a
        node: its own partitions' measurements (the boundary readout brings the rest).
        """
        member_g, _, group = self._input_groups(input_mask)
        return self._to_nodes(self._bus_partition_field(member_g), group)

    def receptive_field(self, arch: str, input_mask: Any, anchor: bool = False,
                        ) -> sp.csr_matrix:
        """(nodes, inputs) sparse bool: the inputs each node's outputs depend on.

        Args:
            arch: ``p2n2`` or ``pawnn``.
            input_mask: the (nodes, inputs) input mask.
            anchor: include what the boundary readout brings in.
        """
        member_g, _, group = self._input_groups(input_mask)
        return self._to_nodes(self._bus_field(arch, member_g, anchor), group)

    # --- sizes ---------------------------------------------------------------------------

    def _node_weighted(self, bus_mask: sp.spmatrix, rows: np.ndarray, cols: np.ndarray,
                       ) -> int:
        """Node-level nonzeros of a bus mask restricted to ``rows`` x ``cols`` buses."""
        nb = self.nodes_per_bus.astype(np.int64)
        left = nb * rows
        right = nb * cols
        return int(left @ (sp.csr_matrix(bus_mask, dtype=np.int64) @ right))

    def parameter_count(self, arch: str, n_inputs_mask: Any, width: int = 1,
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
        im = _as_csr(n_inputs_mask)
        bact = self._bus_active(arch).astype(np.int64)
        act = self.active(arch)
        depth = self._bus_depth_vec(arch)
        nb = self.nodes_per_bus.astype(np.int64)
        count = int(im[np.flatnonzero(act[0])].nnz) * k + int(act[0].sum()) * k
        for j in range(self.n_layers - 1):
            count += self._node_weighted(self.bus_reach, bact[j + 1], bact[j + 1]) * k * k \
                + int(nb @ bact[j + 1]) * k
        for d in sorted(set(depth.tolist())):
            count += self._node_weighted(self.bus_reach, (depth == d).astype(np.int64),
                                         bact[d - 1]) * k * n_out
        if anchor:
            ones = np.ones(len(self.buses), dtype=np.int64)
            count += self._node_weighted(self._bus_anchor(arch), ones, ones) * n_out * n_out
        return count + n * n_out

    def _path_bus_field(self, arch: str, member_g: sp.csr_matrix, skip: str) -> np.ndarray:
        field = self._bus_field(arch, member_g, anchor=False)
        if skip == "partition" and arch == "p2n2":
            field &= self._bus_partition_field(member_g)
        return field

    def linear_path_mask(self, arch: str, input_mask: Any, skip: str) -> sp.csr_matrix:
        """(nodes, inputs) sparse bool: the inputs the linear input-to-output path reads.

        Args:
            arch: ``p2n2``, ``pawnn`` or ``dense``.
            input_mask: the (nodes, inputs) input mask.
            skip: ``none``, ``field`` (what the network itself sees), ``partition`` (P2N2:
                that, inside the node's own partitions) or ``dense`` (every input).
        """
        shape = input_mask.shape
        if skip == "none":
            return sp.csr_matrix(shape, dtype=bool)
        if skip == "dense" or arch == "dense":
            return sp.csr_matrix(np.ones(shape, dtype=bool))
        member_g, _, group = self._input_groups(input_mask)
        return self._to_nodes(self._path_bus_field(arch, member_g, skip), group)

    def _bus_field_of(self, arch: str, member_g: sp.csr_matrix, rows: np.ndarray,
                      ) -> np.ndarray:
        """(rows, groups) bool: :meth:`_bus_field` (no anchor) of a few buses only.

        Traced backwards from each bus's readout: the buses that reach it, layer by
        layer down to the input layer.
        """
        act = self._bus_active(arch)
        depth = self._bus_depth_vec(arch)
        reach = sp.csr_matrix(self.bus_reach, dtype=np.float32)
        out = np.zeros((rows.size, member_g.shape[1]), dtype=bool)
        for k, t in enumerate(rows.tolist()):
            d = int(depth[t])
            front = (reach[t].toarray()[0] > 0) & act[d - 1]
            for layer in range(d - 1, 0, -1):  # sources in ``layer`` of targets in layer + 1
                front = ((reach @ front.astype(np.float32)) > 0) & act[layer]
            out[k] = (sp.csr_matrix(member_g, dtype=np.float32).T
                      @ front.astype(np.float32)) > 0
        return out

    def field_cost(self, n_groups: int) -> int:
        """Word operations of one :meth:`_bus_field` propagation (a size, not seconds)."""
        words = -(-n_groups // 64)
        return 2 * self.n_layers * self.hop_stride * int(self._step.nnz) * words

    def linear_path_count(self, arch: str, input_mask: Any, skip: str,
                          bridge_rank: int = 0, n_outputs_per_node: int = 2,
                          exact: bool = True) -> int:
        """Weights of the linear input-to-output path of a network (and its bridge).

        Args:
            arch: ``p2n2``, ``pawnn`` or ``dense``.
            input_mask: the (nodes, inputs) input mask.
            skip: as :meth:`linear_path_mask`.
            bridge_rank: rank of the low-rank bridge beside the path.
            n_outputs_per_node: outputs of every node.
            exact: propagate every bus's receptive field. False, for P2N2's ``partition``
                path: count the partition fields of the buses off the PMUs (which their
                receptive fields hold, by the depth rules' construction; the tests check
                it) and propagate the PMU buses' only, which is much faster.
        """
        n, n_in = input_mask.shape
        if skip == "none":
            path = 0
        elif skip == "dense" or arch == "dense":
            path = n * n_in
        else:
            member_g, counts, _ = self._input_groups(input_mask)
            if not exact and skip == "partition" and arch == "p2n2":
                field = self._bus_partition_field(member_g)
                pmu = np.array([self.bus_index[b] for b in self.pmu_buses], dtype=int)
                if pmu.size:
                    field[pmu] &= self._bus_field_of(arch, member_g, pmu)
            else:
                field = self._path_bus_field(arch, member_g, skip)
            path = int(self.nodes_per_bus.astype(np.int64) @ field.astype(np.int64)
                       @ counts.astype(np.int64))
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
            "hop_stride": self.hop_stride,
        }


# --- zero-injection chains ---------------------------------------------------------------


@dataclass(frozen=True)
class ChainReduction:
    """Zero-injection chains and dead ends eliminated from a bus graph (Kron reduction).

    Attributes:
        kept: the buses that stay, in the network's order.
        edges: the edges between them, one per pair of buses.
        through: every eliminated bus and the kept buses its voltage follows from (the
            ends of its chain, or the bus its dead end hangs off).
    """

    kept: tuple[str, ...]
    edges: tuple[tuple[str, str], ...]
    through: dict[str, tuple[str, ...]]


def reduce_chains(buses: Sequence[str], edges: Sequence[tuple[str, str]],
                  keep: set[str] | Sequence[str]) -> ChainReduction:
    """Eliminate every bus not in ``keep`` that has one or two neighbours, until none is left.

    A bus of two neighbours is replaced by an edge between them (merged with one that is
    already there); a bus of one is dropped. Either may leave a neighbour eliminable in
    turn (a dead-end branch of zero-injection buses folds away entirely, a loop of them
    hanging off one bus too).

    Args:
        buses: every bus, in order.
        edges: the branches as (bus1, bus2); parallel ones and self loops allowed.
        keep: the buses that must stay (with an injection, a PMU, the source, ...).
    """
    keep = set(keep)
    index = {b: i for i, b in enumerate(buses)}
    g = nx.Graph()
    g.add_nodes_from(buses)
    g.add_edges_from((a, b) for a, b in edges if a != b)
    parents: dict[str, tuple[str, ...]] = {}
    order: list[str] = []
    queue = [b for b in reversed(buses) if b not in keep]
    while queue:
        b = queue.pop()
        if b not in g:
            continue
        nb = list(g[b])
        if not 1 <= len(nb) <= 2:
            continue
        g.remove_node(b)
        parents[b] = tuple(nb)
        order.append(b)
        if len(nb) == 2:
            g.add_edge(nb[0], nb[1])
        queue.extend(x for x in nb if x not in keep)
    through: dict[str, tuple[str, ...]] = {}
    for b in reversed(order):  # a bus's parents went after it
        ends: dict[str, None] = {}
        for p in parents[b]:
            for t in through.get(p, (p,)):
                ends[t] = None
        through[b] = tuple(sorted(ends, key=index.__getitem__))
    kept = tuple(b for b in buses if b in g)
    red_edges = tuple(sorted(((a, b) if index[a] < index[b] else (b, a) for a, b in g.edges),
                             key=lambda e: (index[e[0]], index[e[1]])))
    return ChainReduction(kept=kept, edges=red_edges,
                          through={b: through[b] for b in buses if b in through})


class Construction:
    """The graph a P2N2/PAWNN is built on and how every node of the feeder maps to it.

    :meth:`build` decides (see the module docstring): zero-injection chains eliminated
    (``reduce``: ``chains``; ``auto`` does so only where the paper's construction is
    deeper than ``max_layers``; ``none`` keeps every bus), then a hop stride where the
    result is still deeper than ``max_layers``. ``core`` is the :class:`Topology` the
    network's layers follow; the *kept* nodes are its nodes, the *eliminated* ones take
    their outputs from :meth:`through_mask`.

    Attributes:
        core: the topology of the network's layers.
        node_bus: the bus of every node of the feeder.
        kept_nodes: (core nodes,) the feeder index of every core node, in core order.
        eliminated_nodes: (others,) the feeder index of every eliminated node.
        through: every eliminated bus and the kept buses it is read through.
        reduce: the reduction asked for.
        reduced: whether buses were eliminated.
        max_layers: the layer cap asked for (None: none).
    """

    def __init__(self, core: Topology, node_bus: Sequence[str], kept_nodes: np.ndarray,
                 through: dict[str, tuple[str, ...]], reduce: str = "none",
                 max_layers: int | None = None, full: Topology | None = None) -> None:
        self.core = core
        self.node_bus = list(node_bus)
        self.kept_nodes = np.asarray(kept_nodes, dtype=int)
        mask = np.ones(len(self.node_bus), dtype=bool)
        mask[self.kept_nodes] = False
        self.eliminated_nodes = np.flatnonzero(mask)
        self.through = dict(through)
        self.reduce = reduce
        self.reduced = bool(self.through)
        self.max_layers = max_layers
        self._full = full

    @classmethod
    def build(cls, buses: Sequence[str], edges: Sequence[tuple[str, str]],
              node_bus: Sequence[str], pmu_buses: Sequence[str],
              injection_buses: set[str] | Sequence[str] | None = None,
              depth_rule: str = "partition", reduce: str = "none",
              max_layers: int | None = None) -> Construction:
        """Decide the network's graph (see the class docstring).

        Args:
            buses: bus names in a fixed order.
            edges: branches as (bus1, bus2).
            node_bus: the bus of every node.
            pmu_buses: buses with a PMU (never eliminated).
            injection_buses: buses with a load, generator, capacitor or source (never
                eliminated); None: every bus.
            depth_rule: one of :data:`DEPTH_RULES`.
            reduce: one of :data:`REDUCE_MODES`.
            max_layers: the most layers before a hop stride is taken (None: no cap).

        Raises:
            ValueError: unknown mode, a cap below 1, or unknown buses.
            PartitionError: the bus graph is in several pieces.
        """
        if reduce not in REDUCE_MODES:
            raise ValueError(f"unknown reduction {reduce!r}; expected one of "
                             f"{', '.join(REDUCE_MODES)}")
        if max_layers is not None and max_layers < 1:
            raise ValueError(f"max_layers must be at least 1, got {max_layers}")
        full = Topology(buses, edges, node_bus, pmu_buses, depth_rule)
        core, kept, through = full, np.arange(len(node_bus)), {}
        if reduce == "chains" or (reduce == "auto" and max_layers is not None
                                  and full.depth_hops > max_layers):
            keep = set(buses) if injection_buses is None else set(injection_buses)
            red = reduce_chains(buses, edges, keep | set(pmu_buses))
            if red.through:
                kept_set = set(red.kept)
                kept = np.array([i for i, b in enumerate(node_bus) if b in kept_set], dtype=int)
                core = Topology(red.kept, red.edges, [node_bus[i] for i in kept], pmu_buses,
                                depth_rule)
                through = red.through
        if max_layers is not None and core.depth_hops > max_layers:
            core = core.with_hop_stride(math.ceil(core.depth_hops / max_layers))
        return cls(core, node_bus, kept, through, reduce, max_layers, full)

    @classmethod
    def from_feeder(cls, feeder: Feeder, pmu_buses: Sequence[str] | None = None,
                    depth_rule: str = "partition", reduce: str = "none",
                    max_layers: int | None = None) -> Construction:
        """The construction of a feeder; its own PMU buses when ``pmu_buses`` is None."""
        pmus = list(pmu_buses) if pmu_buses is not None else [p.bus for p in feeder.pmus]
        return cls.build(feeder.bus_names, feeder_edges(feeder), feeder.node_bus, pmus,
                         injection_buses(feeder), depth_rule, reduce, max_layers)

    @classmethod
    def of_topology(cls, topo: Topology) -> Construction:
        """A topology used as it is: nothing eliminated, its own stride."""
        return cls(topo, topo.node_bus, np.arange(topo.n_nodes), {}, "none", None, topo)

    def with_depth_rule(self, depth_rule: str) -> Construction:
        """The same construction under another depth rule (self if it is the same)."""
        if depth_rule == self.core.depth_rule:
            return self
        core = self.core.with_depth_rule(depth_rule)
        full = None if self._full is None else (
            core if self._full is self.core else self._full.with_depth_rule(depth_rule))
        return Construction(core, self.node_bus, self.kept_nodes, self.through, self.reduce,
                            self.max_layers, full)

    @property
    def full(self) -> Topology:
        """The feeder's own topology (every bus, stride 1, the paper's construction)."""
        if self._full is None:  # pragma: no cover - always set by the constructors
            raise ValueError("no full topology")
        return self._full

    @property
    def n_nodes(self) -> int:
        """Nodes of the feeder (kept and eliminated)."""
        return len(self.node_bus)

    @property
    def n_layers(self) -> int:
        """Hidden layers of the network."""
        return self.core.n_layers

    @property
    def hop_stride(self) -> int:
        """Hops one connection spans."""
        return self.core.hop_stride

    def map_input_buses(self, input_buses: Sequence[Sequence[str]]) -> list[tuple[str, ...]]:
        """Every input's buses on the core: an eliminated bus stands for its kept ones."""
        out = []
        for buses in input_buses:
            mapped: dict[str, None] = {}
            for b in buses:
                for t in self.through.get(b, (b,)):
                    mapped[t] = None
            out.append(tuple(mapped))
        return out

    def input_mask(self, input_buses: Sequence[Sequence[str]]) -> sp.csr_matrix:
        """(core nodes, inputs) sparse bool input mask (see :meth:`Topology.input_mask`)."""
        return self.core.input_mask(self.map_input_buses(input_buses))

    def through_mask(self) -> sp.csr_matrix:
        """(eliminated nodes, core nodes) sparse bool: the through readout.

        An eliminated node's outputs read the outputs of every node of the kept buses
        it was eliminated onto.
        """
        core = self.core
        rows, cols = [], []
        nodes_of: dict[int, list[int]] = {}
        for j, b in enumerate(core._node_bus_idx.tolist()):
            nodes_of.setdefault(b, []).append(j)
        for i, node in enumerate(self.eliminated_nodes.tolist()):
            for t in self.through[self.node_bus[node]]:
                js = nodes_of.get(core.bus_index[t], [])
                rows += [i] * len(js)
                cols += js
        return sp.csr_matrix((np.ones(len(rows), dtype=bool), (rows, cols)),
                             shape=(self.eliminated_nodes.size, core.n_nodes))

    def node_field(self, arch: str, input_mask: Any, anchor: bool = True) -> sp.csr_matrix:
        """(feeder nodes, inputs) sparse bool: the inputs every node's outputs depend on.

        Args:
            arch: ``p2n2`` or ``pawnn``.
            input_mask: the (core nodes, inputs) mask of :meth:`input_mask`.
            anchor: include the boundary readout (P2N2).
        """
        core_field = self.core.receptive_field(arch, input_mask, anchor)
        elim_field = _bool_product(self.through_mask(), core_field)
        perm = np.concatenate([self.kept_nodes, self.eliminated_nodes])
        stacked = sp.vstack([core_field, elim_field]).tocsr()
        return stacked[np.argsort(perm)].astype(bool)

    def parameter_count(self, arch: str, input_mask: Any, width: int = 1,
                        n_outputs_per_node: int = 2, anchor: bool = False) -> int:
        """Weights and biases of the network: the core's plus the through readout's."""
        n_out = n_outputs_per_node
        core = self.core.parameter_count(arch, input_mask, width, n_out, anchor)
        return core + int(self.through_mask().nnz) * n_out * n_out + \
            int(self.eliminated_nodes.size) * n_out

    def describe(self) -> dict[str, Any]:
        """The construction: reduction, stride, and the core's partitions (JSON-ready)."""
        info = self.core.describe()
        info["buses"] = len(self.full.buses)
        info["nodes"] = self.n_nodes
        where: dict[str, int] = {}
        for j, p in enumerate(self.core.partitions):
            for b in p.buses:
                where.setdefault(b, j)
        extra = [0] * len(self.core.partitions)
        for ends in self.through.values():
            extra[where[ends[0]]] += 1
        for p, e in zip(info["partitions"], extra, strict=True):
            p["eliminated_buses"] = e
        info["construction"] = {
            "reduce": self.reduce,
            "reduced": self.reduced,
            "max_layers": self.max_layers,
            "buses_kept": len(self.core.buses),
            "buses_eliminated": len(self.through),
            "nodes_kept": int(self.kept_nodes.size),
            "nodes_eliminated": int(self.eliminated_nodes.size),
            "hop_stride": self.hop_stride,
            "depth_hops": self.core.depth_hops,
            "depth_hops_unreduced": self.full.depth_hops,
            "layers_unreduced": self.full.n_layers,
        }
        return info


def dense_parameter_count(n_nodes: int, n_inputs: int, layers: int, width: int = 1,
                          n_outputs_per_node: int = 2) -> int:
    """Parameters of a fully connected network of ``layers`` layers of ``width`` per node."""
    n, k, n_out = n_nodes, width, n_outputs_per_node
    return (n * k * n_inputs + n * k) + (layers - 1) * ((n * k) ** 2 + n * k) + \
        (n * k) * (n * n_out) + n * n_out


def feeder_edges(feeder: Feeder) -> list[tuple[str, str]]:
    """The bus pairs a feeder's branches join in its default state (open switches left out).

    A third winding joins the first winding's bus; parallel branches give repeated pairs
    (one edge of the topology).
    """
    return [(a, b) for a, b, _ in feeder.bus_edges()]


def injection_buses(feeder: Feeder) -> set[str]:
    """Buses that carry an injection or a control, which chain reduction keeps.

    Every bus not listed as zero-injection, the source, the buses of loads, shunts,
    capacitors, DERs and PMUs, both ends of every regulated transformer and of every
    switch (whose state changes the network).
    """
    zero = set(feeder.zero_injection_buses)
    keep = {b for b in feeder.bus_names if b not in zero}
    keep.add(feeder.source_bus)
    keep |= feeder.load_buses | {s.bus for s in feeder.shunts}
    keep |= {p.bus for p in feeder.pmus}
    keep |= {c.bus for c in feeder.capacitors}
    keep |= {str(d["bus"]) for d in feeder.data.get("ders", []) or [] if d.get("bus")}
    for r in feeder.regulators:
        keep.add(r.bus)
        with contextlib.suppress(KeyError):
            keep |= set(feeder.branch(r.transformer).buses)
    for sw in feeder.switches:
        keep |= {sw.bus1, sw.bus2}
    return keep & set(feeder.bus_names)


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
