"""The whole study end to end on a short year (``dsse reproduce --quick``)."""

from __future__ import annotations

import json

import pytest

from tests.conftest import FEEDER_DSS, ROOT


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    from training.reproduce import reproduce

    out = tmp_path_factory.mktemp("reports")
    reproduce(out_dir=out, feeder_dss=FEEDER_DSS, model_dir=ROOT / "models" / "ieee123",
              quick=True, ship=False, progress=False, field=False)
    return out


def test_results_document(quick_run):
    res = json.loads((quick_run / "results.json").read_text())
    assert set(res["scenarios"]) == {"1", "2", "3"}
    for sc, by in res["scenarios"].items():
        assert {"mean", "ridge", "wls", "pawnn", "p2n2"} <= set(by)
        for m in ("mean", "ridge", "pawnn", "p2n2"):
            r = by[m]
            assert r["nu"] > 0 and r["mae_pu"] > 0 and r["rmse_pu"] >= r["mae_pu"]
            assert r["max_pu"] >= r["rmse_pu"]
            assert "va_mae_deg" in r and "params" in r and "ms_per_snapshot" in r
        # even a few epochs on a month of data learn far more than the mean
        assert by["p2n2"]["nu"] < by["mean"]["nu"] / 50, sc
        assert by["p2n2"]["params"] < by["pawnn"]["params"]
        # P2N2 as the service runs it: calibrated sigmas covering the test snapshots
        assert 0.8 < by["p2n2"]["coverage_90"] < 0.97, sc
        assert by["auto"]["nu"] > 0 and by["auto"]["estimated"] == by["auto"]["tried"]
    auto1 = res["scenarios"]["1"]["auto"]
    assert auto1["methods"].get("p2n2+wls", 0) > auto1["tried"] / 2
    assert auto1["nu"] <= 1.05 * min(auto1["p2n2_nu_same_snapshots"],
                                      res["scenarios"]["1"]["wls"]["nu"])
    assert set(res["scenarios"]["3"]["auto"]["methods"]) == {"p2n2"}  # unobservable
    assert res["scenarios"]["3"]["wls"]["nu"] is None
    assert res["scenarios"]["3"]["wls"]["unobservable"] == res["scenarios"]["3"]["wls"]["tried"]
    assert res["scenarios"]["1"]["wls"]["unobservable"] == 0
    assert res["scenarios"]["1"]["wls"]["nu"] > 0
    for key in ("chronological", "unseen_profile_seed", "variability_50", "missing_meters"):
        assert res[key], key
    missing = res["missing_meters"]["1"]
    assert [r["missing"] for r in missing] == sorted(r["missing"] for r in missing)


def test_report_and_figures(quick_run):
    text = (quick_run / "README.md").read_text()
    assert "Table I" in text and "Table II" in text
    assert "0.0346" in text  # the paper's figure beside ours
    res = json.loads((quick_run / "results.json").read_text())
    for name in res["meta"]["figures"]:
        png = quick_run / name
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert png.stat().st_size > 10_000


@pytest.fixture(scope="module")
def folder_run(tmp_path_factory):
    """The whole study on a small imported field feeder (regulator, LTC, capacitor, switch)."""
    pytest.importorskip("opendssdirect", reason="the feeder is imported with OpenDSS")
    from tests.feeders import write_field_feeder
    from training.conditions import Conditions, save_conditions
    from training.opendss import import_feeder, write_feeder
    from training.study import reproduce_folder

    folder = tmp_path_factory.mktemp("models") / "field"
    src = write_field_feeder(tmp_path_factory.mktemp("src"))
    write_feeder(import_feeder(src, ["sourcebus", "m1"], name="field"), folder)
    save_conditions(folder, Conditions.field())
    out = tmp_path_factory.mktemp("report")
    reproduce_folder(folder, out, quick=True, progress=False)
    return folder, out


def test_the_study_runs_on_any_folder(folder_run):
    folder, out = folder_run
    assert not (folder / "truth").exists()  # a quick run leaves the folder as it was
    res = json.loads((out / "results.json").read_text())
    assert res["conditions"]["source"] == "profile" and res["conditions"]["controls"] == "static"
    assert set(res["scenarios"]) == {"1", "2"} and "3" in res["skipped_scenarios"]
    assert set(res["chronological"]) == {"1"} and set(res["fresh_seed"]) == {"1", "2"}
    for key in ("scenarios", "chronological", "fresh_seed"):
        for sc, by in res[key].items():
            assert {"mean", "ridge", "wls", "pawnn", "p2n2", "auto"} <= set(by), (key, sc)
            assert by["p2n2"]["nu"] < by["mean"]["nu"] / 2, (key, sc)
            assert 0.7 < by["p2n2"]["coverage_90"] <= 1.0, (key, sc)
            assert by["wls"]["nu"] > 0 and by["wls"]["estimated"] >= 0.95 * by["wls"]["tried"]
            assert by["auto"]["estimated"] == by["auto"]["tried"]
    assert res["truth"]["taps_changes"] > 0  # the controls acted
    text = (out / "README.md").read_text()
    assert "A fresh-seed year" in text and "Against the goals" in text
