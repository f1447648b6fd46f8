"""Calibrate an exported P2N2: per-node sigmas and the inputs' training range.

The exported ONNX graph is run (onnxruntime, as the service runs it) on held-out
snapshots with fresh noise draws of the validation stream; the residuals give the
per-node sigmas by split conformal prediction (:mod:`grid.calibration`). Snapshots with
1..10 load meters dropped give the factors for missing inputs. The training snapshots
give every input feature's range. The result goes into the manifest: ``calibration``
and, per input, ``min`` and ``max``.

The held-out snapshots are either

- the validation snapshots of the split the model was trained with (the default of
  :func:`training.export.export` and ``dsse train``: nothing more to simulate), or
- *calibration years* (:func:`calibration_years`): the folder's conditions simulated
  with other profile seeds, years the network never saw. A network errs more on a new
  year than on held-out days of its own (on IEEE 123 under field conditions the residual
  RMS of four other years was 1-5 % above the validation snapshots'), and split
  conformal covers only snapshots exchangeable with its calibration set, so sigmas meant
  for next year are fitted on other years. The studies and ``dsse calibrate DIR`` use
  :data:`CAL_YEAR_OFFSETS`.

``dsse calibrate DIR`` does it for a model folder already exported (the network is not
touched; only the manifest changes), :func:`training.export.export` for every new model.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from grid.calibration import Calibration, fit_calibration
from grid.errors import DsseError
from grid.features import FEATURES
from training.dataset import STREAM_TRAIN, STREAM_VAL, Dataset, Missing, Split
from training.simulate import Truth

MISSING_COUNTS = 10
"""Missing-meter counts the calibration fits a factor for (1..10, as the training draws)."""
_CAL_EPOCH = 1  # validation draw 0 picked the best epoch; the calibration draws anew
CAL_MIN_RESIDUALS = 50_000
"""The calibration draws the held-out snapshots' noise this many times over at least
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
CAL_YEAR_OFFSETS = (2, 3, 4)
"""Profile seeds of the calibration years, as offsets from the folder's conditions' seed
(the studies' fresh test year is seed + 1). Years differ: on IEEE 123 under field
conditions one network's residual RMS was 8.56e-4, 8.57e-4 and 8.72e-4 p.u. on these
three and 8.9e-4 on the test year, so the sigmas pool several."""
CAL_YEAR_DIR = "calibration"
"""Where a folder keeps its calibration years: ``DIR/calibration/seed-<seed>/truth``."""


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
              years: Sequence[Truth] = ()) -> tuple[Calibration, np.ndarray, np.ndarray]:
    """The calibration of an exported model and its inputs' training range.

    Args:
        ds: the dataset, its normalization the model's (the imputed defaults).
        split: the split the model was trained with.
        seed: the training seed (noise streams).
        onnx_path: the exported graph.
        years: calibration years (:func:`calibration_years`): the residuals come from as
            many snapshots of each as the split has validation snapshots. None given:
            from the validation snapshots.

    Returns:
        (calibration, per-feature training minimum, maximum).
    """
    onnx_path = Path(onnx_path)
    sets = ([(ds, split.val)] if not years else
            [(ds.with_truth(t), year_rows(t, split.val.size, seed, k))
             for k, t in enumerate(years)])
    n_rows = sum(int(rows.size) for _, rows in sets)
    counts = range(1, min(MISSING_COUNTS, ds.n_loads_measured) + 1)

    def residuals(k: int) -> tuple[np.ndarray, np.ndarray]:
        draws = calibration_draws(n_rows, CAL_MISSING_MIN_RESIDUALS if k else
                                  CAL_MIN_RESIDUALS)
        got = [_residuals(d, onnx_path, rows,
                          d.inputs(rows, seed=seed, stream=STREAM_VAL,
                                   epoch=_CAL_EPOCH + j * (MISSING_COUNTS + 1) + k,
                                   missing=Missing(count=k) if k else None))
               for j in range(draws) for d, rows in sets]
        return np.concatenate([g[0] for g in got]), np.concatenate([g[1] for g in got])

    r_vm, r_va = residuals(0)
    cal = fit_calibration(r_vm, r_va, [(k, *residuals(k)) for k in counts])
    if years:
        cal = replace(cal, info={"source": "calibration years",
                                 "year_seeds": year_seeds(years),
                                 "snapshots_per_year": int(sets[0][1].size)})
    else:
        cal = replace(cal, info={"source": "validation snapshots"})
    nf = ds.layout.n_features
    x_tr = ds.inputs(split.train, seed=seed, stream=STREAM_TRAIN, epoch=10_000)[:, :nf]
    return cal, x_tr.min(axis=0).astype(float), x_tr.max(axis=0).astype(float)


def year_rows(truth: Truth, n: int, seed: int, k: int) -> np.ndarray:
    """``n`` steps of a calibration year at random (all of them when it has fewer), sorted."""
    if truth.steps <= n:
        return np.arange(truth.steps)
    rng = np.random.default_rng([int(seed), 6, int(k)])
    return np.sort(rng.choice(truth.steps, size=n, replace=False))


def year_seeds(years: Sequence[Truth]) -> list[int]:
    """The profile seed each calibration year was simulated with."""
    return [int(t.metadata["seed"]) for t in years]


def calibration_years(folder: str | Path, steps: int | None = None,
                      offsets: Sequence[int] = CAL_YEAR_OFFSETS,
                      progress: bool = False) -> list[Truth]:
    """The calibration years of a folder: its year's conditions with other profile seeds.

    The conditions are those its stored truth was simulated under (``conditions.json``,
    else the laboratory setting, where it has none). Each year is simulated into
    ``folder/calibration/seed-<seed>/`` (:data:`CAL_YEAR_DIR`) and reused from there
    while its feeder, conditions and step count stay the same.

    Args:
        folder: a model folder (``feeder.json``).
        steps: steps from the start of each year (a whole year when None).
        offsets: profile-seed offsets from the conditions' seed.
        progress: progress bars.
    """
    from training.conditions import Conditions, load_conditions, save_conditions
    from training.study import copy_folder, study_truth

    folder = Path(folder)
    try:
        stored = Truth.load(folder).metadata.get("conditions")
    except DsseError:
        stored = None
    cond = (Conditions.from_json(stored, where=f"{folder}/truth") if stored else
            load_conditions(folder) or Conditions.lab())
    out = []
    for off in offsets:
        c = replace(cond, seed=cond.seed + int(off))
        d = copy_folder(folder, folder / CAL_YEAR_DIR / f"seed-{c.seed}")
        save_conditions(d, c)
        out.append(study_truth(d, steps, c, progress))
    return out


def calibration_draws(n_rows: int, min_residuals: int = CAL_MIN_RESIDUALS) -> int:
    """How many noise draws of ``n_rows`` held-out snapshots the calibration takes."""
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
                     manifest_name: str = "manifest.json", years: int = 0,
                     progress: bool = False) -> dict[str, Any]:
    """Calibrate an exported model in place (its manifest gains the calibration).

    Args:
        model_dir: the folder with the manifest and the ONNX file.
        data_dir: the folder whose ``truth/`` the model was trained on (``model_dir``
            when None).
        manifest_name: the manifest's file name.
        years: calibrate on this many calibration years of ``data_dir`` (the first of
            :data:`CAL_YEAR_OFFSETS` and on; simulated there when absent); 0: on the
            validation snapshots.
        progress: progress bars of the years' simulation.

    Returns:
        The calibration document written.
    """
    model_dir = Path(model_dir)
    path = model_dir / manifest_name
    doc = json.loads(path.read_text())
    data = Path(data_dir or model_dir)
    ds, split, seed = dataset_of_manifest(doc, data)
    truths = (calibration_years(data, ds.steps, [CAL_YEAR_OFFSETS[0] + k for k in range(years)],
                                progress) if years > 0 else [])
    cal, lo, hi = calibrate(ds, split, seed, model_dir / doc["onnx"]["file"], truths)
    apply(doc, cal, lo, hi)
    path.write_text(json.dumps(doc, indent=1) + "\n")
    return doc["calibration"]
