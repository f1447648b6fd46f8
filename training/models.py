"""The torch models: PAWNN and P2N2 built from a feeder's topology.

Both follow :mod:`grid.topology`: an input layer masked by measurement location, ``L - 1``
hidden-to-hidden connections masked by the admittance structure, and readouts (also
admittance-masked) from the layer where each node's depth ends. P2N2 drops the neurons
of nodes whose depth has ended; PAWNN keeps every node to the last layer.

Implementation choices:

- :class:`MaskedLinear` multiplies its weight by a fixed 0/1 mask in ``forward`` and zeroes
  the masked weights at initialisation, so a pruned weight is exactly zero and stays so
  (its gradient is zero too).
- ``width`` neurons per node: node masks are Kronecker-expanded, neuron ``node*k + c``.
- Neurons are laid out by side of the PMU cut (:func:`layout_order`: the largest
  partition shallowest first, the shared PMU-bus nodes, the rest deepest first), so the
  nodes still active in a layer are a contiguous window of those of the layer before,
  and every hidden layer is a few row chunks, each reading the contiguous window of
  neurons its rows connect to: about half the products of one dense layer here, and
  pruning is a slice, not a gather. The state stays batch-major, so a snapshot's
  outputs do not depend on the batch it came in (onnxruntime's products are then
  row-independent; node-major products are not).
- Optional residual connection inside a node (``h_{l+1} = h_l + act(A h_l + b)``, the
  identity lies within the admittance mask) and an optional linear path from the inputs
  to the outputs (``skip``: ``"field"`` masks it to what the network itself can see,
  ``"partition"`` (P2N2) further to the measurements inside the node's own partitions,
  as the paper's separability has it (the boundary readout brings in the PMU-bus
  estimates, which see the rest), ``"dense"`` lets every input reach every output,
  ``"none"``). The linear path is
  initialised by least squares on the training set (see :mod:`training.train`).
- Input normalisation ``(x - mean) / std`` and output de-normalisation are buffers of the
  module, so the exported graph takes the raw :class:`~grid.features.InputLayout` vector.
- On a reduced construction (:class:`grid.topology.Construction`: zero-injection chains
  eliminated) everything above is built on the *core* (the kept buses' nodes); the
  outputs of an eliminated node are the *through readout*, a masked linear map of the
  final outputs (magnitudes and angles) of the nodes of the kept buses it was eliminated
  onto, fitted on the training truth (:func:`training.train.init_through_readout`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass
from itertools import pairwise
from typing import Any

import numpy as np
import scipy.sparse as sp
import torch
import torch.nn.functional as F  # noqa: N812
from scipy.sparse import csgraph
from torch import nn

from grid.topology import (
    ARCHS,
    DEPTH_RULES,
    MAX_LAYERS,
    REDUCE_MODES,
    Construction,
    Topology,
    dense_parameter_count,
)

ACTIVATIONS: dict[str, Callable[[torch.Tensor], torch.Tensor]] = {
    "tanh": torch.tanh,
    "relu": F.relu,
    "elu": F.elu,
    "silu": F.silu,
    "gelu": F.gelu,
}
SKIPS = ("none", "field", "partition", "dense")
_SLICE_COST = 4
"""Products a column slice must save per element it copies to be worth taking."""
BLOCKED_ABOVE = 1500
"""Networks of more nodes are laid out in breadth-first blocks (:func:`layout_sides`)."""
BLOCK_NODES = 256
"""Nodes of a block of that layout."""


class MaskedLinear(nn.Module):
    """A linear layer whose weight is zero wherever a fixed mask is.

    Args:
        mask: (out, in) boolean or 0/1 array.
        bias: learn a bias.
        gain: initial weight scale relative to a fan-in-scaled uniform init.
    """

    def __init__(self, mask: np.ndarray, bias: bool = True, gain: float = 1.0) -> None:
        super().__init__()
        m = torch.as_tensor(np.asarray(mask, dtype=np.float32))
        self.register_buffer("mask", m)
        self.weight = nn.Parameter(torch.empty_like(m))
        self.bias = nn.Parameter(torch.zeros(m.shape[0])) if bias else None
        self.gain = gain
        self.reset_parameters()

    @property
    def in_features(self) -> int:
        """Inputs."""
        return int(self.mask.shape[1])

    @property
    def out_features(self) -> int:
        """Outputs."""
        return int(self.mask.shape[0])

    def reset_parameters(self) -> None:
        """Uniform init scaled by each row's unmasked fan-in; masked weights zero."""
        fan_in = self.mask.sum(dim=1, keepdim=True).clamp(min=1.0)
        bound = self.gain * torch.sqrt(3.0 / fan_in)
        with torch.no_grad():
            self.weight.uniform_(-1.0, 1.0).mul_(bound).mul_(self.mask)
            if self.bias is not None:
                self.bias.zero_()

    def effective_weight(self) -> torch.Tensor:
        """The weight the layer applies (masked)."""
        return self.weight * self.mask

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``x @ (W * mask).T + b``."""
        return F.linear(x, self.weight * self.mask, self.bias)

    def n_params(self) -> int:
        """Unmasked weights plus biases."""
        return int(self.mask.sum().item()) + (0 if self.bias is None else self.out_features)


@dataclass(frozen=True)
class ModelConfig:
    """The architecture choices of a network (the topology gives the rest).

    Attributes:
        arch: ``p2n2`` or ``pawnn``.
        width: neurons per node.
        activation: one of :data:`ACTIVATIONS`.
        residual: add each node's previous-layer neurons to its next-layer ones.
        skip: linear path from inputs to outputs, one of :data:`SKIPS`.
        anchor: P2N2's boundary readout (:meth:`grid.topology.Topology.anchor_mask`);
            ignored by PAWNN.
        depth_rule: how P2N2 prunes, one of :data:`grid.topology.DEPTH_RULES`:
            ``node`` (a node stops at its eccentricity in its partitions) or
            ``partition`` (the paper's: every node of a partition stops at its diameter);
            ignored by PAWNN.
        bridge_rank: rank of the *bridge*, a low-rank linear map from every input to
            every output beside a ``partition`` linear path (0: none). It carries what
            a partition's measurements say about the others beyond the PMU-bus voltages
            the boundary readout passes on: physically, the currents through the PMU
            bus, a few numbers per phase.
        reduce: eliminate zero-injection chains, one of
            :data:`grid.topology.REDUCE_MODES` (``auto``: where the paper's construction
            would be deeper than ``max_layers``).
        max_layers: the most hidden layers; a deeper (reduced) graph is built with a hop
            stride. None: no cap (the paper's construction, however deep).
    """

    arch: str = "p2n2"
    width: int = 2
    activation: str = "tanh"
    residual: bool = True
    skip: str = "field"
    anchor: bool = True
    depth_rule: str = "node"
    bridge_rank: int = 0
    reduce: str = "auto"
    max_layers: int | None = MAX_LAYERS

    def __post_init__(self) -> None:
        problems = [f"unknown {what} {value!r}; expected one of {', '.join(choices)}"
                    for what, value, choices in (
                        ("arch", self.arch, ARCHS), ("activation", self.activation, ACTIVATIONS),
                        ("skip", self.skip, SKIPS), ("depth rule", self.depth_rule, DEPTH_RULES),
                        ("reduce", self.reduce, REDUCE_MODES))
                    if value not in choices]
        if self.width < 1:
            problems.append("width must be at least 1")
        if self.bridge_rank < 0:
            problems.append("bridge_rank must be 0 or more")
        if self.max_layers is not None and self.max_layers < 1:
            problems.append("max_layers must be at least 1")
        if problems:
            raise ValueError("; ".join(problems))

    def to_json(self) -> dict[str, Any]:
        """JSON form."""
        return asdict(self)


@dataclass(frozen=True)
class Normalization:
    """Input and output scaling baked into the model.

    Attributes:
        in_mean: (inputs,) mean of every raw input column.
        in_std: (inputs,) scale of every raw input column.
        out_mean: (2 * nodes,) mean of vm_pu then va_deg of every node.
        out_std: (2 * nodes,) their scales.
    """

    in_mean: np.ndarray
    in_std: np.ndarray
    out_mean: np.ndarray
    out_std: np.ndarray


def _kron(mask: np.ndarray, rows: int, cols: int) -> np.ndarray:
    return np.kron(mask.astype(np.float32), np.ones((rows, cols), dtype=np.float32))


def layout_sides(topo: Topology) -> np.ndarray:
    """Side of every node in the layout: 0 the largest partition, 1 shared, 2 the rest.

    A bus of several partitions (a PMU bus on the cut) is shared. Nodes of the largest
    partition connect only to it and the shared buses, as do the rest's nodes, so with
    the sides laid out 0, 1, 2 every hidden layer splits into row chunks that each read
    a contiguous window: about half the products of one dense layer on a feeder cut in
    two. With a single partition everything is on side 2.

    A network of more than :data:`BLOCKED_ABOVE` nodes is laid out in blocks instead
    (:func:`_bfs_blocks`).
    """
    if topo.n_nodes > BLOCKED_ABOVE:
        return _bfs_blocks(topo)
    parts = topo.partitions
    seen: dict[str, int] = {}
    for p in parts:
        for b in p.buses:
            seen[b] = seen.get(b, 0) + 1
    big = set(parts[0].buses) if len(parts) > 1 else set()
    return np.array([1 if seen.get(b, 0) > 1 else 0 if b in big else 2
                     for b in topo.node_bus], dtype=int)


def _bfs_blocks(topo: Topology) -> np.ndarray:
    """Sides of a large network: blocks of :data:`BLOCK_NODES` nodes in breadth-first order.

    Breadth-first from the first PMU bus, a bus's neighbours within ``s`` hops lie within
    ``s`` levels of it, so each block of rows reads a window of a few blocks of columns:
    on a feeder of thousands of nodes a layer costs a fraction of a dense one. Sides are
    numbered from 2, so :func:`layout_order` puts each block's deepest nodes first.
    """
    start = topo.bus_index[topo.pmu_buses[0]] if topo.pmu_buses else 0
    bus_order = csgraph.breadth_first_order(topo.bus_adjacency, start, directed=False,
                                            return_predecessors=False)
    rank = np.full(len(topo.buses), len(topo.buses), dtype=int)
    rank[bus_order] = np.arange(bus_order.size)
    node_rank = rank[np.array([topo.bus_index[b] for b in topo.node_bus])]
    order = np.lexsort((np.arange(node_rank.size), node_rank))
    pos = np.empty(order.size, dtype=int)
    pos[order] = np.arange(order.size)
    return 2 + pos // BLOCK_NODES


def layout_order(topo: Topology, arch: str) -> np.ndarray:
    """The order of the nodes' neurons: by side, side 0 shallowest first, the others deepest.

    A layer's active nodes are then a suffix of side 0, the active shared nodes and a
    prefix of side 2: contiguous, and each layer's neurons a sub-window of the last's.
    """
    depth = topo.node_depth(arch)
    side = layout_sides(topo)
    key = np.where(side == 0, depth, -depth)
    return np.lexsort((np.arange(depth.size), key, side))


def _runs_by_key(keys: np.ndarray) -> list[tuple[int, int]]:
    """Maximal runs of equal consecutive keys, as (start, stop)."""
    if keys.size == 0:
        return []
    cut = np.flatnonzero(np.diff(keys)) + 1
    bounds = np.concatenate([[0], cut, [keys.size]])
    return [(int(a), int(b)) for a, b in pairwise(bounds)]


def _contiguous_runs(pos: np.ndarray) -> list[tuple[int, int]]:
    """Maximal runs of consecutive integers in ``pos``, as (start, stop) values."""
    cut = np.flatnonzero(np.diff(pos) != 1) + 1
    bounds = np.concatenate([[0], cut, [pos.size]])
    return [(int(pos[a]), int(pos[b - 1]) + 1) for a, b in pairwise(bounds)]


def _window(mask: np.ndarray) -> tuple[int, int]:
    """The smallest column range holding every True of ``mask``."""
    cols = np.flatnonzero(mask.any(axis=0))
    return (0, 1) if cols.size == 0 else (int(cols[0]), int(cols[-1]) + 1)


def _cols(h: torch.Tensor, a: int, b: int, width: int) -> torch.Tensor:
    """``h[:, a:b]``, or ``h`` itself when that is all of it (no slice in the graph)."""
    return h if (a, b) == (0, width) else h[:, a:b]


class PhysicsAwareNet(nn.Module):
    """PAWNN or P2N2 over a feeder topology.

    Args:
        topo: partitions and masks: a :class:`~grid.topology.Topology` used as it is, or a
            :class:`~grid.topology.Construction` (its core, plus the through readout of
            the nodes it eliminated).
        input_mask: (core nodes, inputs) bool (dense or sparse), which inputs reach which
            nodes' first neurons.
        config: architecture choices.
        norm: input/output scaling (over every node of the feeder).
    """

    def __init__(self, topo: Topology | Construction, input_mask: np.ndarray | sp.spmatrix,
                 config: ModelConfig, norm: Normalization) -> None:
        super().__init__()
        self.config = config
        cons = topo if isinstance(topo, Construction) else Construction.of_topology(topo)
        cons = cons.with_depth_rule(config.depth_rule)
        self.construction = cons
        topo = cons.core
        self.topology = topo
        input_mask = (input_mask.toarray() if sp.issparse(input_mask)
                      else np.asarray(input_mask)).astype(bool)
        k = config.width
        n = topo.n_nodes
        n_in = input_mask.shape[1]
        self.n_nodes = cons.n_nodes
        self.n_core = n
        self.n_inputs = n_in
        self.n_layers = topo.n_layers
        depth = topo.node_depth(config.arch)
        order = layout_order(topo, config.arch)
        self.register_buffer("order", torch.as_tensor(order, dtype=torch.long))
        L = topo.n_layers
        act = topo.active(config.arch)
        # the nodes with neurons in layer l + 1, in layout order (nested: l + 1's in l's)
        layer_nodes = [order[act[j][order]] for j in range(L)]
        self.n_active = [int(v.size) for v in layer_nodes]
        hidden_masks = topo.hidden_masks(config.arch)
        readout_masks = topo.readout_masks(config.arch)

        self.inp = MaskedLinear(_kron(input_mask[layer_nodes[0]], k, 1))
        # hidden layer l -> l + 1 in row chunks (one per side of the layout), each reading
        # the contiguous window of layer l's neurons its rows connect to
        self.hidden = nn.ModuleList()
        self.hidden_windows: list[list[tuple[int, int]]] = []
        self.residual_runs: list[list[tuple[int, int]]] = []
        side = layout_sides(topo)
        for j in range(L - 1):
            rows, cols = layer_nodes[j + 1], layer_nodes[j]
            m = hidden_masks[j][rows][:, cols].toarray()
            chunks, windows = nn.ModuleList(), []
            for r0, r1 in _runs_by_key(side[rows]):
                c0, c1 = _window(m[r0:r1])
                # a slice copies its window: worth it only where it saves many products
                if (r1 - r0) * (cols.size - (c1 - c0)) <= _SLICE_COST * (c1 - c0):
                    c0, c1 = 0, cols.size
                chunks.append(MaskedLinear(_kron(m[r0:r1, c0:c1], k, k)))
                windows.append((c0 * k, c1 * k))
            self.hidden.append(chunks)
            self.hidden_windows.append(windows)
            where = {int(node): i for i, node in enumerate(cols)}
            pos = np.array([where[int(node)] for node in rows])
            self.residual_runs.append([(a * k, b * k) for a, b in _contiguous_runs(pos)])
        self.hidden_widths = [v * k for v in self.n_active]
        # readout of the nodes whose depth is d, from layer d (deepest first)
        self.readout_layers: list[int] = []
        self.readout_nodes: list[np.ndarray] = []
        self.readout = nn.ModuleList()
        for d in range(L, 0, -1):
            rows = order[depth[order] == d]
            if rows.size == 0:
                continue
            m = readout_masks[d][rows][:, layer_nodes[d - 1]].toarray()
            self.readout_layers.append(d)
            self.readout_nodes.append(rows)
            self.readout.append(MaskedLinear(np.concatenate([_kron(m, 1, k)] * 2), gain=0.0))
        # the readouts' columns, concatenated: (quantity, node) of each, quantity 0 = vm
        seq = np.concatenate([np.concatenate([rows, n + rows]) for rows in self.readout_nodes])
        inverse = np.argsort(seq)
        self.register_buffer("out_inverse", torch.as_tensor(inverse, dtype=torch.long))
        self._identity_order = bool((seq == np.arange(2 * n)).all())
        self.skip: MaskedLinear | None = None
        if config.skip != "none":
            sm = topo.linear_path_mask(config.arch, input_mask, config.skip).toarray()
            self.skip = MaskedLinear(np.concatenate([sm, sm]), bias=False, gain=0.0)
        self.bridge_in: nn.Linear | None = None
        self.bridge_out: nn.Linear | None = None
        if config.bridge_rank > 0:
            self.bridge_in = nn.Linear(n_in, config.bridge_rank, bias=False)
            self.bridge_out = nn.Linear(config.bridge_rank, 2 * n, bias=False)
            with torch.no_grad():
                self.bridge_out.weight.zero_()
        self.anchor: MaskedLinear | None = None
        am = topo.anchor_mask(config.arch) if config.anchor else sp.csr_matrix((n, n),
                                                                                dtype=bool)
        src = np.flatnonzero(np.asarray(am.sum(axis=0)).ravel() > 0)
        self.register_buffer("anchor_cols", torch.as_tensor(np.concatenate([src, n + src]),
                                                            dtype=torch.long))
        if src.size:
            self.anchor = MaskedLinear(np.kron(np.ones((2, 2)), am[:, src].toarray()),
                                       bias=False, gain=0.0)
        # the through readout of eliminated nodes, from the core's outputs
        self.through: MaskedLinear | None = None
        kept, elim = cons.kept_nodes, cons.eliminated_nodes
        full_n = cons.n_nodes
        core_cols = np.concatenate([kept, full_n + kept])
        self.register_buffer("core_cols", torch.as_tensor(core_cols, dtype=torch.long))
        t_src = np.zeros(0, dtype=int)
        if elim.size:
            tm = cons.through_mask()
            t_src = np.flatnonzero(np.asarray(tm.sum(axis=0)).ravel() > 0)
            self.through = MaskedLinear(np.kron(np.ones((2, 2)), tm[:, t_src].toarray()),
                                        gain=0.0)
        self.register_buffer("through_cols", torch.as_tensor(np.concatenate([t_src, n + t_src]),
                                                             dtype=torch.long))
        seq_full = np.concatenate([core_cols, elim, full_n + elim])
        self.register_buffer("full_inverse", torch.as_tensor(np.argsort(seq_full),
                                                             dtype=torch.long))
        self.act = ACTIVATIONS[config.activation]
        self.scale_inputs = True
        self.center_inputs = False
        for name, arr in (("in_mean", norm.in_mean), ("in_std", norm.in_std),
                          ("out_mean", norm.out_mean), ("out_std", norm.out_std)):
            self.register_buffer(name, torch.as_tensor(np.asarray(arr, dtype=np.float32)))

    def forward_normalized(self, xn: torch.Tensor) -> torch.Tensor:
        """Normalized inputs (batch, inputs) to normalized outputs (batch, 2 * nodes)."""
        h = self.act(self.inp(xn))
        taps: dict[int, torch.Tensor] = {1: h}
        # python ints throughout, so the exported graph slices by constants (or not at all)
        for j, (chunks, windows) in enumerate(zip(self.hidden, self.hidden_windows,
                                                  strict=True)):
            width = self.hidden_widths[j]
            parts = [self.act(lin(_cols(h, a, b, width)))
                     for lin, (a, b) in zip(chunks, windows, strict=True)]
            z = parts[0] if len(parts) == 1 else torch.cat(parts, dim=1)
            if self.config.residual:
                res = [_cols(h, a, b, width) for a, b in self.residual_runs[j]]
                h = z + (res[0] if len(res) == 1 else torch.cat(res, dim=1))
            else:
                h = z
            taps[j + 2] = h
        # each readout gives its nodes' magnitudes then angles; one gather orders them all
        out = torch.cat([lin(taps[d]) for d, lin in zip(self.readout_layers, self.readout,
                                                        strict=True)], dim=1)
        if not self._identity_order:
            out = out[:, self.out_inverse]
        if self.skip is not None:
            out = out + self.skip(xn)
        if self.anchor is not None:
            # boundary readout: the PMU-bus nodes never read themselves, so one pass suffices
            out = out + self.anchor(out[:, self.anchor_cols])
        if self.bridge_in is not None and self.bridge_out is not None:
            # after the boundary readout, which reads the PMU-bus outputs without it
            out = out + self.bridge_out(self.bridge_in(xn))
        if self.through is not None:
            # eliminated nodes read the core's final outputs, then one gather orders all
            out = torch.cat([out, self.through(out[:, self.through_cols])],
                            dim=1)[:, self.full_inverse]
        return out

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Raw input vectors (batch, inputs) to (vm_pu, va_deg), each (batch, nodes)."""
        # an exported model has the input scale folded into its first layers and only
        # centres the inputs (see training.export.baked)
        if self.scale_inputs:
            xn = (x - self.in_mean) / self.in_std
        elif self.center_inputs:
            xn = x - self.in_mean
        else:
            xn = x
        y = self.forward_normalized(xn) * self.out_std + self.out_mean
        return y[:, : self.n_nodes], y[:, self.n_nodes:]

    def masked_layers(self) -> list[MaskedLinear]:
        """Every masked layer."""
        hidden = [lin for chunks in self.hidden for lin in chunks]  # type: ignore[attr-defined]
        layers: list[MaskedLinear] = [self.inp, *hidden, *self.readout]  # type: ignore[list-item]
        if self.anchor is not None:
            layers.append(self.anchor)
        if self.through is not None:
            layers.append(self.through)
        if self.skip is not None:
            layers.append(self.skip)
        return layers

    def n_params(self, include_skip: bool = True) -> int:
        """Trainable parameters that can be nonzero (unmasked weights and biases).

        Args:
            include_skip: count the linear path (and its bridge).
        """
        total = sum(lay.n_params() for lay in self.masked_layers() if lay is not self.skip)
        if include_skip and self.skip is not None:
            total += self.skip.n_params()
        if include_skip and self.bridge_in is not None and self.bridge_out is not None:
            total += self.bridge_in.weight.numel() + self.bridge_out.weight.numel()
        return total

    @torch.no_grad()
    def apply_masks(self) -> None:
        """Zero every masked weight (they are zero already unless set by hand)."""
        for lay in self.masked_layers():
            lay.weight.mul_(lay.mask)


def output_scales(vm_pu: np.ndarray, va_deg: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Output mean per node and one scale per quantity (so the loss follows nu).

    Returns:
        (out_mean, out_std), each (2 * nodes,): vm then va.
    """
    vm_mean, va_mean = vm_pu.mean(axis=0), va_deg.mean(axis=0)
    vm_s = float(np.sqrt(((vm_pu - vm_mean) ** 2).mean()))
    va_s = float(np.sqrt(((va_deg - va_mean) ** 2).mean()))
    n = vm_pu.shape[1]
    return (np.concatenate([vm_mean, va_mean]),
            np.concatenate([np.full(n, max(vm_s, 1e-9)), np.full(n, max(va_s, 1e-9))]))


def count_dense(topo: Topology | Construction, n_inputs: int, width: int) -> int:
    """Parameters of a fully connected network of the same layers and width (every node)."""
    return dense_parameter_count(topo.n_nodes, n_inputs, topo.n_layers, width)
