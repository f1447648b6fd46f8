"""A small feeder end to end: train, export with calibration, and the sigmas cover the truth."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from tests.feeders import write_generated_feeder
from training.calibrate import (
    CAL_MAX_DRAWS,
    CAL_MIN_RESIDUALS,
    CAL_MISSING_MIN_RESIDUALS,
    calibration_draws,
)
from training.dataset import Dataset, Missing
from training.models import ModelConfig
from training.train import TrainConfig, train

STEPS = 1200
pytestmark = pytest.mark.slow  # a simulated feeder and a trained network (under a minute)


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    """A generated feeder (PMU at m3), its first STEPS steps, a tiny P2N2 exported."""
    from training.export import export
    from training.opendss import import_feeder, write_feeder
    from training.simulate import simulate

    root = tmp_path_factory.mktemp("calib")
    dss = write_generated_feeder(root / "dss")
    # a feeder without switched state: the capacitor's state is no network input (yet)
    text = dss.read_text()
    dss.write_text("\n".join(ln for ln in text.splitlines()
                             if not ln.lower().startswith("new capacitor")) + "\n")
    folder = root / "gen"
    write_feeder(import_feeder(dss, ["m3"], name="gen"), folder)
    simulate(folder, snapshots=STEPS, workers=1, progress=False)
    ds = Dataset.load(folder, "1")
    cfg = TrainConfig(model=ModelConfig(arch="p2n2", width=1, skip="field"), epochs=3,
                      batch_size=64, patience=10, skip_draws=2, skip_lr_scale=0.0,
                      max_seconds=60, missing=Missing(share=0.3, max_count=3))
    res = train(ds, replace(cfg, seed=1))
    export(res, folder)
    return folder, res


def test_export_writes_a_calibration_and_training_ranges(small) -> None:
    folder, res = small
    man = json.loads((folder / "manifest.json").read_text())
    cal = man["calibration"]
    n = res.dataset.feeder.n_nodes
    # every validation snapshot, drawn as often as the calibration's residual count asks
    assert cal["rows"] == calibration_draws(res.split.val.size) * res.split.val.size
    assert cal["rows"] >= min(CAL_MIN_RESIDUALS, CAL_MAX_DRAWS * res.split.val.size)
    assert len(cal["sigma_vm_pu"]) == n and min(cal["sigma_vm_pu"]) > 0
    assert cal["missing_scale_vm"][0] == 1.0 and len(cal["missing_scale_vm"]) >= 2
    for item in man["inputs"]:
        assert len(item["min"]) == len(item["features"])
        assert all(lo <= m <= hi for lo, m, hi in zip(item["min"], item["mean"], item["max"],
                                                      strict=True))


def test_served_sigmas_cover_the_test_snapshots(small) -> None:
    from grid.calibration import Z_90, coverage_share
    from service.p2n2 import P2N2Model
    from training.evaluate import test_measurements

    folder, res = small
    ds, rows = res.dataset, res.split.test
    model = P2N2Model(folder, ds.feeder)
    vals, sig = test_measurements(ds, rows, res.config.seed)
    ests = model.estimate_batch([ds.plan.to_measurements(vals[k], sig[k])
                                 for k in range(len(rows))])
    vm = np.stack([e.vm_pu for e in ests])
    sv = np.stack([e.sigma_vm_pu for e in ests])
    vm_t, _ = ds.targets(rows)
    pooled, per_node = coverage_share(vm - vm_t, sv, Z_90)
    # 120 test snapshots: the pooled share within a few points of 90 %, most nodes near it
    assert 0.85 <= pooled <= 0.95, pooled
    assert np.median(per_node) == pytest.approx(0.9, abs=0.06)
    # the calibration's own figure is not the test's: a sigma half as large misses
    assert coverage_share(vm - vm_t, sv / 2, Z_90)[0] < 0.75


@pytest.mark.parametrize(("rows", "draws"), [(1, CAL_MAX_DRAWS), (225, CAL_MAX_DRAWS),
                                             (3154, 16), (4000, 13), (30000, 2), (60000, 1)])
def test_calibration_draws_fill_the_residual_count(rows, draws):
    assert calibration_draws(rows) == draws


@pytest.mark.parametrize(("rows", "draws"), [(225, 16), (3154, 2), (4000, 1)])
def test_missing_meter_factors_take_fewer_draws(rows, draws):
    assert calibration_draws(rows, CAL_MISSING_MIN_RESIDUALS) == draws



def test_calibration_years_are_other_seeds_kept_and_fit_the_sigmas(small) -> None:
    from grid.calibration import Z_90, coverage_share
    from training.calibrate import CAL_YEAR_DIR, _residuals, calibrate, calibration_years
    from training.train import test_inputs

    folder, res = small
    years = calibration_years(folder, STEPS, offsets=(2,))
    meta = folder / CAL_YEAR_DIR / "seed-2" / "truth" / "metadata.json"
    assert years[0].metadata["seed"] == 2 and years[0].steps == STEPS
    # another year: other loads at the same steps
    assert not np.allclose(years[0].load_p_kw[:96], res.dataset.truth.load_p_kw[:96])
    stamp = meta.stat().st_mtime_ns
    again = calibration_years(folder, STEPS, offsets=(2,))
    assert meta.stat().st_mtime_ns == stamp  # kept, not simulated again
    np.testing.assert_array_equal(again[0].load_p_kw, years[0].load_p_kw)

    onnx = folder / "p2n2.onnx"
    cal, _, _ = calibrate(res.dataset, res.split, res.config.seed, onnx, years)
    assert cal.info["source"] == "calibration years" and cal.info["year_seeds"] == [2]
    # as many snapshots of the year as the split has validation snapshots, drawn as often
    assert cal.rows == calibration_draws(res.split.val.size) * res.split.val.size
    assert cal.to_json()["method"].endswith("calibration years")
    val_sigma = np.asarray(json.loads((folder / "manifest.json").read_text())
                           ["calibration"]["sigma_vm_pu"])
    assert not np.allclose(cal.sigma_vm_pu, val_sigma)
    # the year's sigmas cover the test snapshots of the training year too
    rows = res.split.test
    r_vm, _ = _residuals(res.dataset, onnx, rows, test_inputs(res.dataset, rows,
                                                               res.config.seed))
    pooled, _ = coverage_share(r_vm, cal.sigma_vm_pu, Z_90)
    assert 0.85 <= pooled <= 0.97, pooled


def test_dsse_calibrate_fits_the_years_it_is_told(small, tmp_path) -> None:
    import shutil

    from typer.testing import CliRunner

    from dsse.cli import app

    folder, _ = small
    work = shutil.copytree(folder, tmp_path / "gen")
    runner = CliRunner()
    got = runner.invoke(app, ["calibrate", str(work), "--years", "1"])
    assert got.exit_code == 0, got.output
    assert "calibration years (seeds 2)" in got.output
    cal = json.loads((work / "manifest.json").read_text())["calibration"]
    assert cal["source"] == "calibration years" and cal["year_seeds"] == [2]
    got = runner.invoke(app, ["calibrate", str(work), "--years", "0"])
    assert got.exit_code == 0, got.output
    cal0 = json.loads((work / "manifest.json").read_text())["calibration"]
    assert cal0["source"] == "validation snapshots" and "year_seeds" not in cal0
    # the validation snapshots give back the calibration the export wrote
    shipped = json.loads((folder / "manifest.json").read_text())["calibration"]
    assert cal0["sigma_vm_pu"] == shipped["sigma_vm_pu"]


def test_calibration_years_follow_the_seed_the_year_was_simulated_with(small, tmp_path) -> None:
    from training.calibrate import calibration_years
    from training.conditions import Conditions
    from training.simulate import simulate
    from training.study import copy_folder

    folder, _ = small
    work = copy_folder(folder, tmp_path / "seed7")
    simulate(work, snapshots=96, workers=1, progress=False, conditions=Conditions.lab(seed=7))
    (year,) = calibration_years(work, 96, offsets=(2,))
    assert year.metadata["seed"] == 9 and year.steps == 96
