"""``dsse estimate``: the estimate JSON, and one-line errors."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from dsse.cli import app
from grid.measurements import load_scenario, make_plan
from tests.conftest import MODEL_DIR


@pytest.fixture(scope="module")
def truth(ieee123):
    from training.simulate import solve_steps

    return solve_steps(ieee123, [12000])


def write_snapshot(tmp_path, feeder, truth, scenario: str) -> str:
    plan = make_plan(feeder, load_scenario(scenario))
    vals, sigs = plan.sample(truth.voltages_pu, truth.pmu_currents_a, truth.load_p_kw,
                             truth.load_q_kvar, None)
    path = tmp_path / f"snapshot-{scenario}.json"
    path.write_text(json.dumps({"feeder": feeder.name, "scenario": plan.scenario.name,
                                "measurements": plan.snapshot_json(vals[0], sigs[0])}))
    return str(path)


def test_wls_prints_the_estimate(tmp_path, ieee123, truth):
    snap = write_snapshot(tmp_path, ieee123, truth, "1")
    res = CliRunner().invoke(app, ["estimate", str(MODEL_DIR), snap, "--method", "wls"])
    assert res.exit_code == 0, res.output
    doc = json.loads(res.stdout)
    assert doc["method_used"] == "wls" and doc["observable"] is True
    assert doc["wls"]["chi2_passed"] and doc["wls"]["bad_data_removed"] == []
    vm = np.array([v["vm_pu"] for v in doc["voltages"]])
    assert np.abs(vm - np.abs(truth.voltages_pu[0])).max() < 1e-6


def test_unobservable_snapshot_is_one_line_naming_nodes(tmp_path, ieee123, truth):
    snap = write_snapshot(tmp_path, ieee123, truth, "3")
    res = CliRunner().invoke(app, ["estimate", str(MODEL_DIR), snap, "--method", "wls"])
    assert res.exit_code == 1
    lines = res.output.strip().splitlines()
    assert len(lines) == 1
    assert "not observable" in lines[0] and "2.b" in lines[0]


def test_unknown_method_is_refused(tmp_path, ieee123, truth):
    snap = write_snapshot(tmp_path, ieee123, truth, "1")
    res = CliRunner().invoke(app, ["estimate", str(MODEL_DIR), snap, "--method", "kalman"])
    assert res.exit_code == 1
    assert "--method must be one of" in res.output
