"""``dsse bench --only p2n2``: the shipped P2N2 through onnxruntime.

``p2n2_ms_median``                       one parsed snapshot estimated as the service
                                         does it (:meth:`P2N2Model.estimate`): features,
                                         the inference, the calibrated per-node sigmas
                                         and the out-of-range guard; goal <= 0.3 ms
``p2n2_out_of_range_ms_median``          the same for the snapshot with its PMU voltage
                                         magnitudes 8% up: the guard's warnings and the
                                         widened sigmas
``p2n2_inference_ms_median``             the inference alone (the session's ``run``)
``p2n2_batch_us_per_snapshot``           batches of 1,024 snapshots, one intra-op thread,
                                         per snapshot
``p2n2_batch_us_per_snapshot_2threads``  the same with two intra-op threads

The snapshot is ``examples/snapshot-scenario1.json`` where the model is for its feeder,
else one simulated (OpenDSS). Batches are the manifest's defaults with small random
deviations (the graph's cost does not depend on the values).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from dsse.bench import bench
from grid.util import median_ms

BATCH = 1024


def _session(path: Path, threads: int) -> Any:
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    return ort.InferenceSession(str(path), sess_options=so, providers=["CPUExecutionProvider"])


@bench("p2n2")
def bench_p2n2(model_dir: Path) -> dict[str, Any]:
    """Median latency of one snapshot and throughput of batches."""
    from grid.errors import ModelError

    man_path = Path(model_dir) / "manifest.json"
    if not man_path.is_file():
        raise ModelError(f"no manifest.json in {model_dir}: run 'dsse train {model_dir}' first")
    man = json.loads(man_path.read_text())
    onnx_path = man_path.parent / man["onnx"]["file"]
    sess = _session(onnx_path, threads=1)
    name = man["onnx"]["input"]
    outs = list(man["onnx"]["outputs"])
    base = np.concatenate([np.asarray(d, dtype=np.float32) for i in man["inputs"]
                           for d in [i["defaults"]]])
    size = int(man["input_size"])
    rng = np.random.default_rng(0)
    x_all = np.zeros((BATCH, size), dtype=np.float32)
    x_all[:, : base.size] = base * (1 + 0.01 * rng.standard_normal((BATCH, base.size)))
    one = x_all[:1].copy()
    single = median_ms(lambda: sess.run(outs, {name: one}), repeats=2000, warmup=50)
    estimate_ms, out_of_range_ms = _estimate_ms(Path(model_dir), man)
    batch = median_ms(lambda: sess.run(outs, {name: x_all}), repeats=60, warmup=5)
    sess2 = _session(onnx_path, threads=2)
    batch2 = median_ms(lambda: sess2.run(outs, {name: x_all}), repeats=60, warmup=5)
    return {
        "p2n2_arch": man.get("arch"),
        "p2n2_params": man.get("params"),
        "p2n2_ms_median": round(estimate_ms, 4),
        "p2n2_out_of_range_ms_median": round(out_of_range_ms, 4),
        "p2n2_inference_ms_median": round(single, 4),
        "p2n2_batch_ms_median": round(batch, 3),
        "p2n2_batch_us_per_snapshot": round(batch * 1e3 / BATCH, 3),
        "p2n2_batch_us_per_snapshot_2threads": round(batch2 * 1e3 / BATCH, 3),
        "p2n2_goal_met_0.3ms": estimate_ms <= 0.3,
    }


def _estimate_ms(model_dir: Path, manifest: dict[str, Any]) -> tuple[float, float]:
    """Median ms of the service's P2N2 estimate of one snapshot, in range and 8% out."""
    from grid.feeder import Feeder
    from grid.measurements import MeasurementBlock, load_scenario, make_plan
    from service.p2n2 import P2N2Model
    from service.snapshot import SnapshotParser

    feeder = Feeder.load(model_dir)
    model = P2N2Model(model_dir, feeder)
    example = Path(__file__).resolve().parent.parent / "examples" / "snapshot-scenario1.json"
    body = json.loads(example.read_text()) if example.is_file() else None
    if body is None or body.get("feeder") != manifest.get("feeder"):
        from dsse.bench_http import _snapshots

        body = _snapshots(model_dir, 1)[0]
    parser = SnapshotParser(feeder, make_plan(feeder, load_scenario("1")))
    ms = parser.parse(body)
    if not isinstance(ms, MeasurementBlock):
        raise RuntimeError("the bench snapshot did not parse into a measurement block")
    if model.estimate(ms).sigma_vm_pu is None:
        raise RuntimeError("the model answers without sigmas (no calibration)")
    vals = ms.values.copy()
    lay = ms.layout
    for k, kind in enumerate(lay.kinds):
        if kind == "voltage_phasor":
            vals[lay.value_offsets[k]] *= 1.08
    out = MeasurementBlock(lay, vals, ms.sigmas)
    if not model.estimate(out).warnings:
        raise RuntimeError("PMU magnitudes 8% up gave no out-of-range warning")
    return (median_ms(lambda: model.estimate(ms), repeats=2000, warmup=50),
            median_ms(lambda: model.estimate(out), repeats=500, warmup=20))
