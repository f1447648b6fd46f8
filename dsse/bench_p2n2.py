"""``dsse bench --only p2n2``: the shipped P2N2 through onnxruntime.

``p2n2_ms_median``                       one snapshot per call, one intra-op thread
``p2n2_batch_us_per_snapshot``           batches of 1,024 snapshots, one intra-op thread,
                                         per snapshot
``p2n2_batch_us_per_snapshot_2threads``  the same with two intra-op threads

Inputs are the manifest's defaults with small random deviations (the graph's cost does
not depend on the values). Needs only numpy and onnxruntime (no torch).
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
    batch = median_ms(lambda: sess.run(outs, {name: x_all}), repeats=60, warmup=5)
    sess2 = _session(onnx_path, threads=2)
    batch2 = median_ms(lambda: sess2.run(outs, {name: x_all}), repeats=60, warmup=5)
    return {
        "p2n2_arch": man.get("arch"),
        "p2n2_params": man.get("params"),
        "p2n2_ms_median": round(single, 4),
        "p2n2_batch_ms_median": round(batch, 3),
        "p2n2_batch_us_per_snapshot": round(batch * 1e3 / BATCH, 3),
        "p2n2_batch_us_per_snapshot_2threads": round(batch2 * 1e3 / BATCH, 3),
    }
