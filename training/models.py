"""The torch models: PAWNN and P2N2 built from a feeder's topology.

Both follow :mod:`grid.topology`: an input layer masked by measurement location, ``L - 1``
hidden-to-hidden connections masked by the admittance structure, and readouts (also
admittance-masked) from the layer where each node's depth ends. P2N2 drops the neurons
of nodes whose partition has ended; PAWNN keeps every node to the last layer.

Implementation choices:

- :class:`MaskedLinear` multiplies its weight by a fixed 0/1 mask in ``forward`` and zeroes
  the masked weights at initialisation, so a pruned weight is exactly zero and stays so
  (its gradient is zero too).
- ``width`` neurons per node: node masks are Kronecker-expanded, neuron ``node*k + c``.
- Hidden neurons are ordered by decreasing node depth, so the nodes still active in a
  layer are a prefix of those of the layer before: pruning is a slice, not a gather.
- Optional residual connection inside a node (``h_{l+1} = h_l + act(A h_l + b)``, the
  identity lies within the admittance mask) and an optional linear path from the inputs
  to the outputs (``skip``: ``"field"`` masks it to what the network itself can see,
  ``"dense"`` lets every input reach every output, ``"none"``). The linear path is
  initialised by least squares on the training set (see :mod:`training.train`).
- Input normalisation ``(x - mean) / std`` and output de-normalisation are buffers of the
  module, so the exported graph takes the raw :class:`~grid.features.InputLayout` vector.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F  # noqa: N812
from torch import nn

from grid.topology import Topology

ACTIVATIONS: dict[str, Callable[[torch.Tensor], torch.Tensor]] = {
    "tanh": torch.tanh,
    "relu": F.relu,
    "elu": F.elu,
    "silu": F.silu,
    "gelu": F.gelu,
}
SKIPS = ("none", "field", "dense")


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
    """

    arch: str = "p2n2"
    width: int = 2
    activation: str = "tanh"
    residual: bool = True
    skip: str = "field"
    anchor: bool = True

    def __post_init__(self) -> None:
        if self.arch not in ("p2n2", "pawnn"):
            raise ValueError(f"unknown arch {self.arch!r}; expected p2n2 or pawnn")
        if self.width < 1:
            raise ValueError("width must be at least 1")
        if self.activation not in ACTIVATIONS:
            raise ValueError(f"unknown activation {self.activation!r}; expected one of "
                             f"{', '.join(ACTIVATIONS)}")
        if self.skip not in SKIPS:
            raise ValueError(f"unknown skip {self.skip!r}; expected one of {', '.join(SKIPS)}")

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


class PhysicsAwareNet(nn.Module):
    """PAWNN or P2N2 over a feeder topology.

    Args:
        topo: partitions and masks.
        input_mask: (nodes, inputs) bool, which inputs reach which nodes' first neurons.
        config: architecture choices.
        norm: input/output scaling.
    """

    def __init__(self, topo: Topology, input_mask: np.ndarray, config: ModelConfig,
                 norm: Normalization) -> None:
        super().__init__()
        self.config = config
        k = config.width
        n = topo.n_nodes
        n_in = input_mask.shape[1]
        self.n_nodes = n
        self.n_inputs = n_in
        self.n_layers = topo.n_layers
        depth = topo.node_depth(config.arch)
        order = np.lexsort((np.arange(n), -depth))  # deepest first, then node order
        self.register_buffer("order", torch.as_tensor(order, dtype=torch.long))
        inverse = np.argsort(order)
        self.register_buffer("inverse", torch.as_tensor(inverse, dtype=torch.long))
        self.register_buffer("out_inverse", torch.as_tensor(np.concatenate([inverse, n + inverse]),
                                                            dtype=torch.long))
        self._identity_order = bool((order == np.arange(n)).all())
        d_sorted = depth[order]
        L = topo.n_layers
        # n_active[l - 1]: nodes with neurons in layer l (a prefix of ``order``)
        self.n_active = [int((d_sorted >= layer).sum()) for layer in range(1, L + 1)]
        im = input_mask[order]
        hidden_masks = topo.hidden_masks(config.arch)
        readout_masks = topo.readout_masks(config.arch)

        self.inp = MaskedLinear(_kron(im[: self.n_active[0]], k, 1))
        self.hidden = nn.ModuleList()
        for layer in range(1, L):
            a, b = self.n_active[layer], self.n_active[layer - 1]
            m = hidden_masks[layer - 1][np.ix_(order[:a], order[:b])]
            self.hidden.append(MaskedLinear(_kron(m, k, k)))
        # readout of the nodes whose depth is d, from layer d: rows [n_active[d], n_active[d-1])
        self.readout_layers: list[int] = []
        self.readout_rows: list[tuple[int, int]] = []
        self.readout = nn.ModuleList()
        for d in range(L, 0, -1):
            lo = self.n_active[d] if d < L else 0
            hi = self.n_active[d - 1]
            if hi <= lo:
                continue
            m = readout_masks[d][np.ix_(order[lo:hi], order[:hi])]
            self.readout_layers.append(d)
            self.readout_rows.append((lo, hi))
            self.readout.append(MaskedLinear(np.concatenate([_kron(m, 1, k)] * 2), gain=0.0))
        self.skip: MaskedLinear | None = None
        if config.skip != "none":
            if config.skip == "dense":
                sm = np.ones((n, n_in), dtype=bool)
            else:
                sm = topo.receptive_field(config.arch, input_mask)
            self.skip = MaskedLinear(np.concatenate([sm, sm]), bias=False, gain=0.0)
        self.anchor: MaskedLinear | None = None
        am = topo.anchor_mask(config.arch) if config.anchor else np.zeros((n, n), dtype=bool)
        src = np.flatnonzero(am.any(axis=0))
        self.register_buffer("anchor_cols", torch.as_tensor(np.concatenate([src, n + src]),
                                                            dtype=torch.long))
        if src.size:
            self.anchor = MaskedLinear(np.kron(np.ones((2, 2)), am[:, src]), bias=False,
                                       gain=0.0)
        self.act = ACTIVATIONS[config.activation]
        for name, arr in (("in_mean", norm.in_mean), ("in_std", norm.in_std),
                          ("out_mean", norm.out_mean), ("out_std", norm.out_std)):
            self.register_buffer(name, torch.as_tensor(np.asarray(arr, dtype=np.float32)))

    def forward_normalized(self, xn: torch.Tensor) -> torch.Tensor:
        """Normalized inputs (batch, inputs) to normalized outputs (batch, 2 * nodes)."""
        k = self.config.width
        h = self.act(self.inp(xn))
        taps: dict[int, torch.Tensor] = {1: h}
        for layer, lin in enumerate(self.hidden, start=2):
            z = self.act(lin(h))
            if self.config.residual:
                # python ints, so the exported graph slices by constants (or not at all)
                n_next = self.n_active[layer - 1] * k
                h = z + (h if n_next == self.n_active[layer - 2] * k else h[:, :n_next])
            else:
                h = z
            taps[layer] = h
        vm_parts, va_parts = [], []
        for d, (lo, hi), lin in zip(self.readout_layers, self.readout_rows, self.readout,
                                    strict=True):
            y = lin(taps[d][:, : hi * k])
            vm_parts.append(y[:, : hi - lo])
            va_parts.append(y[:, hi - lo:])
        # readouts come deepest first: concatenated, they follow ``order``
        out = torch.cat(vm_parts + va_parts, dim=1)
        if not self._identity_order:
            out = out[:, self.out_inverse]
        if self.skip is not None:
            out = out + self.skip(xn)
        if self.anchor is not None:
            # boundary readout: the PMU-bus nodes never read themselves, so one pass suffices
            out = out + self.anchor(out[:, self.anchor_cols])
        return out

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Raw input vectors (batch, inputs) to (vm_pu, va_deg), each (batch, nodes)."""
        xn = (x - self.in_mean) / self.in_std
        y = self.forward_normalized(xn) * self.out_std + self.out_mean
        return y[:, : self.n_nodes], y[:, self.n_nodes:]

    def masked_layers(self) -> list[MaskedLinear]:
        """Every masked layer."""
        layers: list[MaskedLinear] = [self.inp, *self.hidden, *self.readout]  # type: ignore[list-item]
        if self.anchor is not None:
            layers.append(self.anchor)
        if self.skip is not None:
            layers.append(self.skip)
        return layers

    def n_params(self, include_skip: bool = True) -> int:
        """Trainable parameters that can be nonzero (unmasked weights and biases)."""
        total = sum(lay.n_params() for lay in self.masked_layers() if lay is not self.skip)
        if include_skip and self.skip is not None:
            total += self.skip.n_params()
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


def count_dense(topo: Topology, n_inputs: int, width: int) -> int:
    """Parameters of a fully connected network of the same layers and width."""
    return topo.parameter_count("dense", np.ones((topo.n_nodes, n_inputs), dtype=bool), width)
