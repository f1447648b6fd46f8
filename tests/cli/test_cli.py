"""The command line: help everywhere, one-line errors, snapshots on a fresh folder."""

from __future__ import annotations

import json
import shutil

import pytest
from typer.testing import CliRunner

from dsse.cli import app
from tests.conftest import FEEDER_DSS, MODEL_DIR

runner = CliRunner()


def _commands() -> list[str]:
    import typer.main

    return sorted(typer.main.get_command(app).commands)  # type: ignore[attr-defined]


def test_core_commands_exist():
    assert {"import-feeder", "simulate", "snapshot", "bench"} <= set(_commands())


@pytest.mark.parametrize("command", _commands())
def test_every_command_has_help(command):
    result = runner.invoke(app, [command, "--help"])
    assert result.exit_code == 0, result.output
    assert "Usage" in result.output


def test_import_feeder_writes_model(tmp_path):
    result = runner.invoke(app, ["import-feeder", str(FEEDER_DSS), "--pmu", "149", "--pmu", "60",
                                 "--out", str(tmp_path), "--name", "ieee123"])
    assert result.exit_code == 0, result.output
    assert "247 nodes" in result.output
    doc = json.loads((tmp_path / "feeder.json").read_text())
    assert [p["bus"] for p in doc["pmus"]] == ["149", "60"]


def test_import_feeder_unknown_pmu_is_one_line(tmp_path):
    result = runner.invoke(app, ["import-feeder", str(FEEDER_DSS), "--pmu", "999",
                                 "--out", str(tmp_path)])
    assert result.exit_code == 1
    assert result.output.strip().count("\n") == 0
    assert "PMU bus 999 does not exist" in result.output


def test_snapshot_on_fresh_folder(tmp_path):
    shutil.copy(MODEL_DIR / "feeder.json", tmp_path / "feeder.json")
    result = runner.invoke(app, ["snapshot", str(tmp_path), "--scenario", "3", "--index", "4242",
                                 "--with-truth", "--noiseless"])
    assert result.exit_code == 0, result.output
    body = json.loads(result.output)
    assert body["index"] == 4242
    assert len(body["truth"]["voltages"]) == 247
    ids = [m["id"] for m in body["measurements"]]
    assert "load-S2b" not in ids and "load-S1a" in ids
    truth = {(v["bus"], v["phase"]): v["vm_pu"] for v in body["truth"]["voltages"]}
    pmu = next(m for m in body["measurements"] if m["id"] == "pmu-60-va")
    assert pmu["vm_pu"] == pytest.approx(truth[("60", "a")], abs=1e-9)


def test_snapshot_bad_index_is_one_line(tmp_path):
    shutil.copy(MODEL_DIR / "feeder.json", tmp_path / "feeder.json")
    result = runner.invoke(app, ["snapshot", str(tmp_path), "--scenario", "1", "--index", "99999"])
    assert result.exit_code == 1
    assert "--index must be in 0..35039" in result.output


def test_training_command_on_a_serve_only_install_says_so(tmp_path):
    """A serve-only install has no pandas or OpenDSS: the command says so in one line."""
    import subprocess
    import sys

    # a Python whose imports of the training tools fail, as on a serve-only install
    (tmp_path / "sitecustomize.py").write_text(
        "import sys\n"
        "class _Block:\n"
        "    def find_spec(self, name, path=None, target=None):\n"
        "        if name.split('.')[0] in ('pandas', 'opendssdirect', 'demandlib', 'torch'):\n"
        "            raise ModuleNotFoundError(f\"No module named '{name}'\", name=name)\n"
        "sys.meta_path.insert(0, _Block())\n")
    import os

    # the feeder without a simulated year (a checkout where one was simulated has
    # models/ieee123/truth, from which a snapshot needs no training tools)
    folder = tmp_path / "ieee123"
    folder.mkdir()
    shutil.copy(MODEL_DIR / "feeder.json", folder / "feeder.json")
    env = {**os.environ, "PYTHONPATH": f"{tmp_path}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}
    r = subprocess.run([sys.executable, "-m", "dsse.cli", "snapshot", str(folder),
                        "--scenario", "1", "--index", "4"], capture_output=True, text=True,
                       env=env, cwd=MODEL_DIR.parent.parent)
    assert r.returncode == 1
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    assert "'dsse snapshot' needs the training tools" in lines[0]
    assert "make install" in lines[0]
