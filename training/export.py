"""ONNX export of a trained PAWNN/P2N2 and the ``manifest.json`` the service reads.

The exported graph takes the raw :class:`~grid.features.InputLayout` vector ``x`` of
shape (batch, size) and gives ``vm_pu`` and ``va_deg`` of shape (batch, nodes), nodes in
the feeder's order. The masks are baked in (every weight is its masked value; pruned
weights are stored as zeros, or not at all where they lie outside a row block's window
or belong to pruned neurons) and so are the input and output normalisation. The manifest::

    {"format": "dsse-p2n2/1", "feeder", "feeder_sha256", "arch", "scenario",
     "inputs": [per measurement: id, type, bus, features, defaults, mean, std, ...],
     "input_size", "outputs": {"nodes": [...]},
     "onnx": {"file", "sha256", "input": "x", "outputs": ["vm_pu", "va_deg"], "opset"},
     "training_data_sha256", "metrics": {...}, "params", "version",
     "model": {...}, "training": {...}, "topology": {...},
     "calibration": {...}}

Every input also keeps its training range (``min``, ``max`` per feature), and
``calibration`` the per-node sigmas fitted on held-out snapshots: the validation
snapshots, or calibration years where the caller gives them (:mod:`training.calibrate`,
:mod:`grid.calibration`).
"""

from __future__ import annotations

import copy
import datetime as dt
import json
from collections.abc import Sequence
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F  # noqa: N812
from torch import nn

from grid.errors import ModelError
from grid.util import file_sha256
from training.dataset import truth_sha256
from training.models import MaskedLinear, PhysicsAwareNet
from training.simulate import Truth
from training.train import TrainResult

FORMAT = "dsse-p2n2/1"
OPSET = 17
INPUT_NAME = "x"
OUTPUT_NAMES = ("vm_pu", "va_deg")
PARITY_ATOL = 1e-5


class _BakedLinear(nn.Module):
    """A linear layer with a constant (already masked) weight."""

    def __init__(self, weight: torch.Tensor, bias: torch.Tensor | None) -> None:
        super().__init__()
        self.register_buffer("weight", weight.detach().clone())
        self.register_buffer("bias", None if bias is None else bias.detach().clone())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.linear(x, self.weight, self.bias)


BLOCK_OVERHEAD_WEIGHTS = 16384
"""What one more row block must save in stored weights to be worth its slice and product.

A one-snapshot inference on the CPU reads every stored weight once, and a network of
IEEE 123's size (2.7 MB of weights) does not stay in a core's L2 cache, so each weight
stored costs time; each block costs onnxruntime a slice and a product. Measured on the
shipped IEEE 123 network (alternating rounds of 3,000 inferences, median ratios to the
chunks as trained): 4,096 gave 0.91, 8,192 0.89, 16,384 0.84-0.86, 32,768 0.93."""


def row_blocks(nonzero: np.ndarray, overhead: float = BLOCK_OVERHEAD_WEIGHTS,
               max_rows: int = 512) -> list[tuple[int, int, int, int]]:
    """Contiguous row blocks of a sparse weight, and the column window each reads.

    The blocks minimise the weights stored (each block's rows times its window) plus
    ``overhead`` per block: dynamic programming over the row boundaries, blocks of at
    most ``max_rows`` rows. A row without nonzeros widens no window.

    Args:
        nonzero: (rows, cols) bool, where the weight can be nonzero.
        overhead: the cost of one more block, in stored weights.
        max_rows: the longest block considered.

    Returns:
        ``(r0, r1, c0, c1)`` per block, in row order, covering every row once.
    """
    rows, cols = nonzero.shape
    if rows == 0:
        return []
    any_row = nonzero.any(axis=1)
    first = np.where(any_row, nonzero.argmax(axis=1), cols)
    last = np.where(any_row, cols - 1 - nonzero[:, ::-1].argmax(axis=1), -1)
    best = np.full(rows + 1, np.inf)
    best[0] = 0.0
    start = np.zeros(rows + 1, dtype=int)
    for j in range(1, rows + 1):
        i0 = max(0, j - max_rows)
        starts = np.arange(j - 1, i0 - 1, -1)  # the block (i, j) for each i, nearest first
        lo = np.minimum.accumulate(first[starts])
        hi = np.maximum.accumulate(last[starts])
        cost = best[starts] + (j - starts) * np.maximum(hi - lo + 1, 1) + overhead
        k = int(np.argmin(cost))
        best[j], start[j] = cost[k], starts[k]
    blocks = []
    j = rows
    while j > 0:
        i = int(start[j])
        lo, hi = int(first[i:j].min()), int(last[i:j].max())
        blocks.append((i, j, *((lo, hi + 1) if hi >= lo else (0, 1))))
        j = i
    return blocks[::-1]


class _BlockLinear(nn.Module):
    """A baked linear layer applied as row blocks, each to the window of inputs it reads.

    What it saves: the zeros outside each block's window are neither stored nor read
    (:data:`BLOCK_OVERHEAD_WEIGHTS`). Each output is the same sum of the same nonzero
    products.
    """

    def __init__(self, weight: torch.Tensor, bias: torch.Tensor | None,
                 overhead: float = BLOCK_OVERHEAD_WEIGHTS) -> None:
        super().__init__()
        w = weight.detach()
        self.in_features = int(w.shape[1])
        self.windows: list[tuple[int, int]] = []
        self.blocks = nn.ModuleList()
        for r0, r1, c0, c1 in row_blocks((w != 0).numpy(), overhead):
            self.windows.append((c0, c1))
            self.blocks.append(_BakedLinear(w[r0:r1, c0:c1],
                                            None if bias is None else bias[r0:r1]))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        parts = [lin(x if (c0, c1) == (0, self.in_features) else x[:, c0:c1])
                 for lin, (c0, c1) in zip(self.blocks, self.windows, strict=True)]
        return parts[0] if len(parts) == 1 else torch.cat(parts, dim=1)


def _layer_weight(chunks: nn.ModuleList, windows: list[tuple[int, int]], width: int,
                  ) -> tuple[torch.Tensor, torch.Tensor]:
    """A hidden layer's chunks as one (rows, width) weight and its bias."""
    ws, bs = [], []
    for lin, (a, b) in zip(chunks, windows, strict=True):
        w = torch.zeros(lin.weight.shape[0], width, dtype=lin.weight.dtype)
        w[:, a:b] = lin.weight
        ws.append(w)
        bs.append(lin.bias)
    return torch.cat(ws), torch.cat(bs)


@torch.no_grad()
def blocked(module: nn.Module, overhead: float = BLOCK_OVERHEAD_WEIGHTS) -> nn.Module:
    """A baked network with its sparse layers stored as row blocks (changed in place).

    The chunks of each hidden layer (cut as training laid the layer out) become one
    weight, cut again by :func:`row_blocks`, and one activation; so are the input layer,
    the readouts, the linear path, the boundary readout and the through readout. The
    bridge is dense and stays as it is.

    Returns:
        ``module``.
    """
    for j, (chunks, windows) in enumerate(zip(module.hidden, module.hidden_windows,
                                              strict=True)):
        width = module.hidden_widths[j]
        w, b = _layer_weight(chunks, windows, width)
        module.hidden[j] = nn.ModuleList([_BlockLinear(w, b, overhead)])
        module.hidden_windows[j] = [(0, width)]
    for name in ("inp", "skip", "anchor", "through"):
        lin = getattr(module, name)
        if lin is not None:
            setattr(module, name, _BlockLinear(lin.weight, lin.bias, overhead))
    module.readout = nn.ModuleList([_BlockLinear(lin.weight, lin.bias, overhead)
                                    for lin in module.readout])
    return module


def _effective(lin: nn.Module) -> tuple[torch.Tensor, torch.Tensor | None]:
    if isinstance(lin, MaskedLinear):
        return lin.effective_weight(), lin.bias
    return lin.weight, lin.bias  # type: ignore[return-value]


@torch.no_grad()
def baked(model: PhysicsAwareNet) -> nn.Module:
    """A copy of the model whose layers are plain constants (what gets exported).

    Masked weights are stored as their masked values, in row blocks (:func:`blocked`),
    and the input scale ``1 / std`` is
    folded into the layers that read the scaled inputs (the input layer, the linear path
    and the bridge's first half), which saves a pass over every batch. The centring
    ``x - mean`` stays a subtraction: folded into the biases as ``-W mean / std`` it
    would cancel large terms in float32 wherever an input's mean is many of its standard
    deviations (a PMU current of a few mA known to 1 %, a tap that hardly moves), and
    onnxruntime would then differ from torch by more than float32 rounding.
    """
    out = copy.deepcopy(model).eval()
    std = out.in_std.double()
    readers = {id(m) for m in (out.inp, out.skip, out.bridge_in) if m is not None}
    for mod in list(out.modules()):
        for child_name, child in list(mod.named_children()):
            if not isinstance(child, MaskedLinear | nn.Linear):
                continue
            w, b = _effective(child)
            if id(child) in readers:
                w = (w.double() / std).float()
            setattr(mod, child_name, _BakedLinear(w, b))
    out.scale_inputs = False
    out.center_inputs = True
    return blocked(out)


def package_version() -> str:
    """Version of the installed ``dsse`` package."""
    try:
        return version("dsse")
    except PackageNotFoundError:  # pragma: no cover - running from a plain checkout
        return "0+unknown"


def export_onnx(model: PhysicsAwareNet, path: str | Path) -> Path:
    """Write the model as ONNX (masks and normalisation baked in) and check it.

    Raises:
        ModelError: the written graph fails ``onnx.checker``.
    """
    import onnx

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    m = baked(model)
    example = model.in_mean.detach().clone()[None, :].repeat(2, 1)
    torch.onnx.export(
        m, (example,), str(path), dynamo=False, opset_version=OPSET,
        input_names=[INPUT_NAME], output_names=list(OUTPUT_NAMES),
        dynamic_axes={INPUT_NAME: {0: "batch"}, OUTPUT_NAMES[0]: {0: "batch"},
                      OUTPUT_NAMES[1]: {0: "batch"}},
        do_constant_folding=True)
    proto = onnx.load(str(path))
    try:
        onnx.checker.check_model(proto, full_check=True)
    except onnx.checker.ValidationError as exc:
        raise ModelError(f"{path}: exported graph is invalid: {exc}") from exc
    return path


def onnx_session(path: str | Path, threads: int = 1) -> Any:
    """An onnxruntime CPU session with ``threads`` intra-op threads."""
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    return ort.InferenceSession(str(path), sess_options=so, providers=["CPUExecutionProvider"])


def parity(model: PhysicsAwareNet, path: str | Path, x: np.ndarray) -> float:
    """Largest absolute difference between torch and onnxruntime outputs on ``x``.

    Beyond four float32 units of the value: an angle above 128 degrees (a feeder behind a
    delta-wye transformer) has a float32 resolution of 1.5e-5 degrees, which the two
    runtimes may round apart.
    """
    sess = onnx_session(path)
    vm_o, va_o = sess.run(list(OUTPUT_NAMES), {INPUT_NAME: np.asarray(x, dtype=np.float32)})
    with torch.no_grad():
        vm_t, va_t = model.eval()(torch.as_tensor(np.asarray(x, dtype=np.float32)))

    def beyond(o: np.ndarray, t: np.ndarray) -> float:
        excess = np.abs(o - t) - 4 * np.spacing(np.abs(t).astype(np.float32))
        return float(max(excess.max(), 0.0))

    return max(beyond(vm_o, vm_t.numpy()), beyond(va_o, va_t.numpy()))


def manifest(res: TrainResult, onnx_path: Path, extra: dict[str, Any] | None = None,
             ) -> dict[str, Any]:
    """The manifest of an exported model (see the module docstring)."""
    ds = res.dataset
    nf = ds.layout.n_features
    model = res.model
    if not (np.allclose(model.in_mean.numpy(), ds.feature_mean, rtol=1e-6, atol=1e-6)
            and np.allclose(model.in_std.numpy(), ds.feature_std, rtol=1e-6)):
        raise ModelError("the dataset's normalization is not the model's: export the result "
                         "train() returned")
    topo_info = {
        "layers": model.n_layers,
        "active_nodes_per_layer": model.n_active,
        "pmu_buses": [p.bus for p in ds.feeder.pmus] if ds.plan.scenario.pmu_buses is None
        else list(ds.plan.scenario.pmu_buses),
    }
    doc: dict[str, Any] = {
        "format": FORMAT,
        "feeder": ds.feeder.name,
        "feeder_sha256": ds.feeder.sha256,
        "arch": model.config.arch,
        "scenario": ds.plan.scenario.to_dict(),
        "inputs": ds.layout.to_manifest(ds.plan, ds.feature_mean[:nf], ds.feature_std[:nf]),
        "input_size": int(ds.layout.size),
        "outputs": {"nodes": list(ds.feeder.nodes)},
        "onnx": {"file": onnx_path.name, "sha256": file_sha256(onnx_path),
                 "input": INPUT_NAME, "outputs": list(OUTPUT_NAMES), "opset": OPSET},
        "training_data_sha256": truth_sha256(ds.truth),
        "metrics": {k: v for k, v in res.metrics.items()},
        "params": int(model.n_params()),
        "params_network": int(model.n_params(include_skip=False)),
        "version": package_version(),
        "model": model.config.to_json(),
        "training": {
            **{k: v for k, v in res.config.to_json().items() if k != "model"},
            "split_sizes": res.split.to_json(),
            "best_epoch": res.best_epoch,
            "epochs_run": len(res.history) - 1,
            "seconds": round(res.seconds, 1),
            "truth_steps": ds.steps,
            "profile_seed": ds.truth.metadata.get("seed"),
            "torch": torch.__version__,
            "created": dt.datetime.now(dt.UTC).replace(microsecond=0).isoformat(),
        },
        "topology": topo_info,
    }
    if extra:
        doc.update(extra)
    return doc


def export(res: TrainResult, out_dir: str | Path, onnx_name: str | None = None,
           manifest_name: str | None = None, check_rows: int = 256,
           extra: dict[str, Any] | None = None, calibrate: bool = True,
           calibration_years: Sequence[Truth] = ()) -> tuple[Path, Path]:
    """Export a trained model: ONNX file and manifest beside it.

    Args:
        res: the training result.
        out_dir: folder to write into.
        onnx_name: file name; ``<arch>.onnx`` when None.
        manifest_name: file name; ``manifest.json`` for P2N2, ``<arch>.manifest.json``
            otherwise, when None.
        check_rows: test snapshots on which onnxruntime must match torch.
        extra: keys added to the manifest.
        calibrate: fit the per-node sigmas and record the inputs' training range.
        calibration_years: fit the sigmas on these years
            (:func:`training.calibrate.calibration_years`), not on the validation
            snapshots.

    Raises:
        ModelError: the graph is invalid or onnxruntime disagrees with torch.
    """
    out = Path(out_dir)
    arch = res.model.config.arch
    onnx_path = export_onnx(res.model, out / (onnx_name or f"{arch}.onnx"))
    rows = res.split.test if res.split.test.size else res.split.val
    from training.train import held_out_inputs

    x = held_out_inputs(res.dataset, rows[:check_rows], res.config.seed)
    diff = parity(res.model, onnx_path, x)
    if not diff <= PARITY_ATOL:
        raise ModelError(f"{onnx_path}: onnxruntime differs from torch by {diff:.3g}")
    doc = manifest(res, onnx_path, extra)
    doc["onnx"]["parity_max_abs"] = diff
    if calibrate and res.split.val.size:
        from training.calibrate import apply
        from training.calibrate import calibrate as fit

        apply(doc, *fit(res.dataset, res.split, res.config.seed, onnx_path,
                        calibration_years))
    name = manifest_name or ("manifest.json" if arch == "p2n2" else f"{arch}.manifest.json")
    man_path = out / name
    man_path.write_text(json.dumps(doc, indent=1) + "\n")
    return onnx_path, man_path
