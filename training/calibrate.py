"""Calibrate an exported P2N2: per-node sigmas and the inputs' training range.

The exported ONNX graph is run (onnxruntime, as the service runs it) on the validation
snapshots of the split the model was trained with, drawn with a fresh noise draw of the
validation stream; the residuals give the per-node sigmas by split conformal prediction
(:mod:`grid.calibration`). Snapshots with 1..10 load meters dropped give the factors for
missing inputs. The training snapshots give every input feature's range. The result goes
into the manifest: ``calibration`` and, per input, ``min`` and ``max``.

``dsse calibrate DIR`` does it for a model folder already exported (the network is not
touched; only the manifest changes), :func:`training.export.export` for every new model.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from grid.calibration import Calibration, fit_calibration
from grid.errors import DsseError
from grid.features import FEATURES
from training.dataset import STREAM_TRAIN, STREAM_VAL, Dataset, Missing, Split

MISSING_COUNTS = 10
"""Missing-meter counts the calibration fits a factor for (1..10, as the training draws)."""
_CAL_EPOCH = 1  # validation draw 0 picked the best epoch; the calibration draws anew
CAL_MIN_RESIDUALS = 50_000
"""The calibration draws the validation snapshots' noise this many times over at least
(at most :data:`CAL_MAX_DRAWS` draws). A network's field error is almost all common to
every node (the voltage level, read from the PMU magnitudes' noise), so a node's conformal
quantile is no better than its count of snapshot draws. On the IEEE 123 field year (3,154
validation snapshots) the residuals' RMS moves by ±3 % from one noise draw to the next;
two draws (what 4,000 residuals asked for) came out 3 % low and left the test snapshots'
coverage at 0.887, sixteen give 0.893-0.901 over four test draws."""
CAL_MAX_DRAWS = 16
CAL_MISSING_MIN_RESIDUALS = 4000
"""The same for each missing-meter count: its factor is one pooled quantile of residuals
relative to the sigmas, for which fewer draws suffice (and ten counts cost ten times)."""


def _run(onnx_path: Path, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    from training.export import INPUT_NAME, onnx_session

    sess = onnx_session(onnx_path, threads=1)
    vm, va = sess.run(["vm_pu", "va_deg"], {INPUT_NAME: np.asarray(x, dtype=np.float32)})
    return np.asarray(vm, dtype=float), np.asarray(va, dtype=float)


def _residuals(ds: Dataset, onnx_path: Path, rows: np.ndarray, x: np.ndarray,
               ) -> tuple[np.ndarray, np.ndarray]:
    vm, va = _run(onnx_path, x)
    vm_t, va_t = ds.targets(rows)
    return vm - vm_t, (va - va_t + 180.0) % 360.0 - 180.0


def calibrate(ds: Dataset, split: Split, seed: int, onnx_path: str | Path,
              ) -> tuple[Calibration, np.ndarray, np.ndarray]:
    """The calibration of an exported model and its inputs' training range.

    Args:
        ds: the dataset, its normalization the model's (the imputed defaults).
        split: the split the model was trained with.
        seed: the training seed (noise streams).
        onnx_path: the exported graph.

    Returns:
        (calibration, per-feature training minimum, maximum).
    """
    onnx_path = Path(onnx_path)
    rows = split.val
    counts = range(1, min(MISSING_COUNTS, ds.n_loads_measured) + 1)

    def residuals(k: int) -> tuple[np.ndarray, np.ndarray]:
        draws = calibration_draws(rows.size, CAL_MISSING_MIN_RESIDUALS if k else
                                  CAL_MIN_RESIDUALS)
        got = [_residuals(ds, onnx_path, rows,
                          ds.inputs(rows, seed=seed, stream=STREAM_VAL,
                                    epoch=_CAL_EPOCH + d * (MISSING_COUNTS + 1) + k,
                                    missing=Missing(count=k) if k else None))
               for d in range(draws)]
        return np.concatenate([g[0] for g in got]), np.concatenate([g[1] for g in got])

    r_vm, r_va = residuals(0)
    cal = fit_calibration(r_vm, r_va, [(k, *residuals(k)) for k in counts])
    nf = ds.layout.n_features
    x_tr = ds.inputs(split.train, seed=seed, stream=STREAM_TRAIN, epoch=10_000)[:, :nf]
    return cal, x_tr.min(axis=0).astype(float), x_tr.max(axis=0).astype(float)


def calibration_draws(n_rows: int, min_residuals: int = CAL_MIN_RESIDUALS) -> int:
    """How many noise draws of ``n_rows`` validation snapshots the calibration takes."""
    return max(1, min(CAL_MAX_DRAWS, -(-min_residuals // max(n_rows, 1))))


def apply(doc: dict[str, Any], cal: Calibration, lo: np.ndarray, hi: np.ndarray) -> None:
    """Write a calibration and the training ranges into a manifest document (in place)."""
    k = 0
    for item in doc["inputs"]:
        n = len(FEATURES[item["type"]])
        item["min"] = [float(v) for v in lo[k:k + n]]
        item["max"] = [float(v) for v in hi[k:k + n]]
        k += n
    if k != lo.size:
        raise DsseError("the manifest's inputs do not match the dataset's features")
    doc["calibration"] = cal.to_json()


def dataset_of_manifest(doc: dict[str, Any], data_dir: str | Path) -> tuple[Dataset, Split, int]:
    """The dataset a manifest's model was trained on, with the model's normalization.

    Raises:
        DsseError: the truth under ``data_dir`` is not the one the model was trained on,
            or its inputs are not the scenario's plan.
    """
    from grid.measurements import Scenario
    ds = Dataset.load(data_dir, Scenario.from_dict(doc["scenario"]))
    if list(ds.layout.ids) != [i["id"] for i in doc["inputs"]]:
        raise DsseError("the manifest's inputs are not its scenario's plan on this feeder")
    training = doc.get("training", {}) or {}
    repro = doc.get("reproduce", {}) or {}
    kind = repro.get("split") or training.get("split") or "random"
    seed = int(repro.get("seed", training.get("seed", 0)))
    split = ds.split(kind, seed, float(training.get("val_fraction", 0.1)))
    mean = np.concatenate([np.asarray(i["mean"], dtype=float) for i in doc["inputs"]]
                          + [np.zeros(len(doc["inputs"]))])
    std = np.concatenate([np.asarray(i["std"], dtype=float) for i in doc["inputs"]]
                         + [np.ones(len(doc["inputs"]))])
    # The truth must be the model's: OpenDSS's solutions differ in the last bits from run
    # to run (tolerance 1e-10), so the training means are compared, not the data's hash.
    ds.fit_normalization(split.train, seed)
    nf = ds.layout.n_features
    if not np.allclose(ds.feature_mean[:nf], mean[:nf], rtol=1e-6, atol=1e-9):
        raise DsseError(f"the truth under {data_dir} is not the one the model was trained on "
                        "(its training means differ from the manifest's): simulate it with "
                        "the model's profile seed")
    ds.set_normalization(mean, std)
    return ds, split, seed


def calibrate_folder(model_dir: str | Path, data_dir: str | Path | None = None,
                     manifest_name: str = "manifest.json") -> dict[str, Any]:
    """Calibrate an exported model in place (its manifest gains the calibration).

    Args:
        model_dir: the folder with the manifest and the ONNX file.
        data_dir: the folder whose ``truth/`` the model was trained on (``model_dir``
            when None).
        manifest_name: the manifest's file name.

    Returns:
        The calibration document written.
    """
    model_dir = Path(model_dir)
    path = model_dir / manifest_name
    doc = json.loads(path.read_text())
    ds, split, seed = dataset_of_manifest(doc, data_dir or model_dir)
    cal, lo, hi = calibrate(ds, split, seed, model_dir / doc["onnx"]["file"])
    apply(doc, cal, lo, hi)
    path.write_text(json.dumps(doc, indent=1) + "\n")
    return doc["calibration"]
