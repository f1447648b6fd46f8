"""``dsse evaluate`` and ``dsse reproduce``: accuracy figures on held-out snapshots.

torch is imported inside the commands only.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from dsse.cli import app, emit, friendly


@app.command()
@friendly
def evaluate(
    model_dir: Annotated[Path, typer.Argument(help="Model folder (feeder.json, p2n2.onnx, "
                                                   "manifest.json).")],
    wls_max: Annotated[int, typer.Option(help="Score WLS on at most this many snapshots.")] = 500,
    manifest: Annotated[str, typer.Option(help="Which model of the folder: manifest.json or "
                                          "manifest.<plan>.json.")] = "manifest.json",
    data: Annotated[Path | None, typer.Option(help="Folder whose truth/ the model was trained "
                                              "on (default: MODEL_DIR).")] = None,
) -> None:
    """Score the shipped P2N2 (onnxruntime), WLS, auto and the baselines on held-out snapshots.

    P2N2 reports its calibrated sigmas' coverage (``coverage_90``); ``auto`` is the
    service's answer with every model of the folder, on the snapshots WLS is scored on.
    """
    from training.evaluate import evaluate_shipped

    emit(evaluate_shipped(model_dir, wls_max=wls_max, manifest_name=manifest, data_dir=data))


@app.command()
@friendly
def reproduce(
    quick: Annotated[bool, typer.Option(help="A short year and few epochs (minutes).")] = False,
    out: Annotated[Path, typer.Option(help="Report folder.")] = Path("reports"),
    model_dir: Annotated[Path, typer.Option(help="Model folder to ship the lab P2N2 into.")] =
        Path("models/ieee123"),
    feeder: Annotated[Path, typer.Option(
        help="An OpenDSS file: the lab study on that feeder; a model folder (dsse "
             "import-feeder's, with its conditions.json): the whole study on it alone, "
             "written to --out.")] = Path("feeders/ieee123/master.dss"),
    seed: Annotated[int, typer.Option(help="Seed of splits, noise and weights.")] = 0,
    ship: Annotated[bool, typer.Option(help="Export the trained models (full runs): the lab's "
                                       "to --model-dir, the field's to --field-model-dir, "
                                       "a folder's into it.")] = True,
    field: Annotated[bool, typer.Option(help="Run the field study beside the lab study.")]
        = True,
    field_model_dir: Annotated[Path, typer.Option(help="Model folder of the field study.")] =
        Path("models/ieee123-field"),
) -> None:
    """Simulate, train PAWNN and P2N2 for scenarios 1-3, score every method, write reports.

    Without --feeder DIR: the lab study (IEEE 123 without regulators, the paper's setting)
    and, unless --no-field, the field study (IEEE 123 with its regulators, field
    conditions). With --feeder DIR: the study on that model folder under its conditions.
    """
    if feeder.is_dir():
        from training.study import reproduce_folder

        res = reproduce_folder(feeder, out, quick=quick, seed=seed, ship=ship)
        summary = {sc: {m: r[m].get("nu") for m in ("mean", "ridge", "wls", "pawnn", "p2n2",
                                                    "auto") if m in r}
                   for sc, r in res["scenarios"].items()}
        emit({"nu": summary, "report": str(out / "README.md"), "seconds": res["seconds"]})
        return
    from training.reproduce import reproduce as run

    res = run(out_dir=out, feeder_dss=feeder, model_dir=model_dir, quick=quick, seed=seed,
              ship=ship, field=field, field_model_dir=field_model_dir)
    summary = {sc: {m: r[m].get("nu") for m in ("mean", "ridge", "wls", "pawnn", "p2n2", "auto")
                    if m in r} for sc, r in res["scenarios"].items()}
    doc: dict[str, object] = {"nu": summary}
    if "field" in res:
        doc["field_nu"] = {sc: {m: r[m].get("nu") for m in ("mean", "ridge", "wls", "pawnn",
                                                            "p2n2", "auto") if m in r}
                           for sc, r in res["field"].items()}
    emit({**doc, "report": str(out / "README.md"), "seconds": res["meta"]["seconds"]})
