"""How P2N2's construction and training scale with the feeder: ``dsse scale``.

For every model folder (``feeder.json``, and ``truth/`` for training) this measures what
``dsse describe`` does (the construction: buses kept and eliminated, layers, hop stride,
parameter counts, and its wall time) and, where a simulated truth is there, what
``dsse train --quick`` does (training and ONNX export time, test nu), and writes the
table as Markdown and JSON. Times are wall-clock seconds on the machine it ran on.
"""

from __future__ import annotations

import json
import tempfile
import time
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any


def scale_row(model_dir: Path, scenario: str = "1", train: bool = True) -> dict[str, Any]:
    """The construction and (with a truth) a quick training of one model folder.

    Args:
        model_dir: folder holding ``feeder.json`` (and ``truth/`` to train).
        scenario: the measurement scenario.
        train: train and export a quick P2N2 where the folder has a truth.
    """
    from dsse.cmd_train import describe_model_dir

    t0, c0 = time.perf_counter(), time.process_time()
    d = describe_model_dir(model_dir, scenario)
    describe_s, describe_cpu_s = time.perf_counter() - t0, time.process_time() - c0
    c = d["construction"]
    p = d["parameters"]["p2n2"]
    row: dict[str, Any] = {
        "feeder": d["feeder"], "folder": str(model_dir), "nodes": d["nodes"],
        "buses": d["buses"], "inputs": d["input_size"], "buses_kept": c["buses_kept"],
        "nodes_kept": c["nodes_kept"], "layers_paper": c["layers_unreduced"],
        "layers": d["layers"], "hop_stride": c["hop_stride"], "reduced": c["reduced"],
        "partitions": len(d["partitions"]), "params_network": p["network"],
        "params_total": p["total"], "params_per_node": round(p["total"] / d["nodes"], 1),
        "describe_s": round(describe_s, 2), "describe_cpu_s": round(describe_cpu_s, 2),
    }
    if train and (Path(model_dir) / "truth").exists():
        from training.dataset import Dataset
        from training.export import export
        from training.train import QUICK, default_config
        from training.train import train as run

        t1, c1 = time.perf_counter(), time.process_time()
        ds = Dataset.load(model_dir, scenario)
        res = run(ds, replace(default_config("p2n2"), **QUICK))
        train_s, train_cpu_s = time.perf_counter() - t1, time.process_time() - c1
        with tempfile.TemporaryDirectory() as tmp:
            t2 = time.perf_counter()
            export(res, tmp)
            export_s = time.perf_counter() - t2
        row.update({"train_quick_s": round(train_s, 1), "train_quick_cpu_s": round(train_cpu_s, 1),
                    "export_s": round(export_s, 1),
                    "nu": res.metrics["nu"], "rmse_pu": res.metrics["rmse_pu"],
                    "params_trained": int(res.model.n_params()),
                    "train_rows": int(min(res.split.train.size, QUICK["train_rows"])),
                    "epochs_run": len(res.history) - 1})
    return row


COLUMNS = (
    ("feeder", "feeder"), ("folder", "folder"), ("nodes", "nodes"), ("buses", "buses"),
    ("buses_kept", "buses kept"), ("layers_paper", "layers (paper)"),
    ("layers", "layers"), ("hop_stride", "stride"), ("params_total", "P2N2 parameters"),
    ("params_per_node", "per node"), ("describe_s", "describe s"),
    ("describe_cpu_s", "describe CPU s"), ("train_quick_s", "train --quick s"),
    ("train_quick_cpu_s", "train --quick CPU s"), ("export_s", "export s"),
    ("nu", "test ν (p.u.²)"),
)


def _cell(key: str, value: Any) -> str:
    if value is None:
        return "—"
    if key == "folder":
        return f"`{Path(value).name}`"
    if key == "nu":
        return f"{value:.3g}"
    if isinstance(value, int) and not isinstance(value, bool):
        return f"{value:,d}"
    return str(value)


def render(rows: Sequence[dict[str, Any]], command: str) -> str:
    """The Markdown report of :func:`scale_row` results."""
    lines = ["# P2N2 against feeder size", "",
             f"Made by `{command}`. Wall-clock and CPU seconds of this process on this "
             "machine (a two-core host shared with other work, so wall-clock times vary "
             "more than CPU times; describe's exclude Python's start-up). *layers (paper)*: "
             "the paper's construction (one layer per hop of the deepest partition); "
             "*layers*: what `dsse train` builds (zero-injection chains eliminated "
             "where that exceeds 40 layers, and a hop stride where even that "
             "does). Parameters: the network plus its linear path, at one neuron per node "
             "(P2N2's design). `train --quick`: 3 epochs on at most 3,000 snapshots.", ""]
    lines.append("| " + " | ".join(label for _, label in COLUMNS) + " |")
    lines.append("|" + "---|" * len(COLUMNS))
    for r in rows:
        lines.append("| " + " | ".join(_cell(k, r.get(k)) for k, _ in COLUMNS) + " |")
    return "\n".join(lines) + "\n"


def scale_table(model_dirs: Sequence[Path], out: Path, scenario: str = "1",
                train: bool = True, command: str = "dsse scale") -> list[dict[str, Any]]:
    """Measure every folder and write ``out``.md and ``out``.json.

    Args:
        model_dirs: model folders.
        out: path of the report without suffix.
        scenario: the measurement scenario.
        train: train where a folder has a truth.
        command: the command line, quoted in the report.
    """
    rows = [scale_row(Path(d), scenario, train) for d in model_dirs]
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".json").write_text(json.dumps(rows, indent=1) + "\n")
    out.with_suffix(".md").write_text(render(rows, command))
    return rows
