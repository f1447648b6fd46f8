"""``dsse train --scheduler``: the training runs on a real (local) Dask cluster."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from tests.conftest import MODEL_DIR

pytest.importorskip("torch")
pytest.importorskip("distributed")


@pytest.mark.slow
def test_train_on_a_dask_cluster_gives_the_local_model(tmp_path: Path) -> None:
    from distributed import LocalCluster
    from typer.testing import CliRunner

    from dsse.cli import app
    from training.simulate import simulate

    data = tmp_path / "ieee123"
    data.mkdir()
    shutil.copy(MODEL_DIR / "feeder.json", data / "feeder.json")
    # in worker processes: this process's OpenDSS engine keeps the circuit other tests loaded
    simulate(data, snapshots=240, workers=2, chunk_size=120, progress=False)
    args = ["train", str(data), "--quick", "--epochs", "1", "--width", "1"]
    runner = CliRunner()
    local = runner.invoke(app, [*args, "--out", str(tmp_path / "local")])
    assert local.exit_code == 0, local.output
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=True,
                      dashboard_address=None) as cluster:
        remote = runner.invoke(app, [*args, "--out", str(tmp_path / "remote"),
                                     "--scheduler", cluster.scheduler_address])
    assert remote.exit_code == 0, remote.output
    assert f"on the Dask cluster at {cluster.scheduler_address}" in remote.output
    a = json.loads((tmp_path / "local" / "manifest.json").read_text())
    b = json.loads((tmp_path / "remote" / "manifest.json").read_text())
    assert a["metrics"] == b["metrics"]  # the same seed and rows: the same network
    assert (tmp_path / "remote" / "p2n2.onnx").read_bytes() == (
        tmp_path / "local" / "p2n2.onnx").read_bytes()

