"""A stand-in P2N2 model: a small linear ONNX graph with a real manifest.

Tests and benchmarks use it where no trained model has been exported yet. It is a real
part, not a mock: the same files (``p2n2.onnx``, ``manifest.json``) the training's
export writes, loaded through the same checks. Its voltages mean nothing; it exists so
the serving path can be exercised end to end. Needs the ``onnx`` package (an extra of
training), imported only when called.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from grid.features import InputLayout
from grid.feeder import Feeder
from grid.measurements import load_scenario, make_plan
from grid.util import file_sha256
from service.p2n2 import FORMAT, MANIFEST, ONNX_FILE


def write_standin_model(model_dir: str | Path, scenario: str = "1", seed: int = 0,
                        version: str = "standin-0") -> dict[str, Any]:
    """Write ``p2n2.onnx`` and ``manifest.json`` beside ``model_dir/feeder.json``.

    The graph is ``vm_pu = x @ A + a`` and ``va_deg = x @ B + b`` with tiny random
    weights, ``a`` = 1 p.u. and ``b`` each node's nominal phase angle.

    Returns:
        The manifest written.
    """
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    model_dir = Path(model_dir)
    feeder = Feeder.load(model_dir)
    sc = load_scenario(scenario)
    plan = make_plan(feeder, sc)
    layout = InputLayout.from_plan(plan)
    size, n = layout.size, feeder.n_nodes
    rng = np.random.default_rng(seed)
    nominal = np.array([{"a": 0.0, "b": -120.0, "c": 120.0}[p] for p in feeder.node_phase])
    weights = {
        "A": (rng.standard_normal((size, n)) * 1e-6).astype(np.float32),
        "a": np.ones(n, dtype=np.float32),
        "B": (rng.standard_normal((size, n)) * 1e-5).astype(np.float32),
        "b": nominal.astype(np.float32),
    }
    nodes = [
        helper.make_node("MatMul", ["x", "A"], ["xa"]),
        helper.make_node("Add", ["xa", "a"], ["vm_pu"]),
        helper.make_node("MatMul", ["x", "B"], ["xb"]),
        helper.make_node("Add", ["xb", "b"], ["va_deg"]),
    ]
    graph = helper.make_graph(
        nodes, "p2n2_standin",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, ["batch", size])],
        [helper.make_tensor_value_info("vm_pu", TensorProto.FLOAT, ["batch", n]),
         helper.make_tensor_value_info("va_deg", TensorProto.FLOAT, ["batch", n])],
        initializer=[numpy_helper.from_array(w, name) for name, w in weights.items()])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.checker.check_model(model)
    onnx_path = model_dir / ONNX_FILE
    onnx.save(model, str(onnx_path))
    zeros = np.zeros(layout.n_features)
    manifest = {
        "format": FORMAT,
        "feeder": feeder.name,
        "feeder_sha256": feeder.sha256,
        "arch": "p2n2",
        "scenario": sc.to_dict(),
        "inputs": layout.to_manifest(plan, zeros, np.ones(layout.n_features)),
        "input_size": size,
        "outputs": {"nodes": list(feeder.nodes)},
        "onnx": {"file": ONNX_FILE, "sha256": file_sha256(onnx_path), "input": "x",
                 "outputs": ["vm_pu", "va_deg"]},
        "training_data_sha256": None,
        "metrics": {},
        "params": int(sum(w.size for w in weights.values())),
        "version": version,
    }
    (model_dir / MANIFEST).write_text(json.dumps(manifest, indent=1))
    return manifest
