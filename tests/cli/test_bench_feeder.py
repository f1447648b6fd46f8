"""``dsse bench --feeder DIR``: the wls group on an imported, simulated folder; the refusals;
the nodes group's slope."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

from dsse.cli import app

runner = CliRunner()


@pytest.fixture(scope="module")
def small_folder(tmp_path_factory):
    from training.simulate import simulate
    from training.synthetic import import_synthetic_feeder

    folder = tmp_path_factory.mktemp("syn31")
    import_synthetic_feeder(folder, n_buses=31, n_loads=60, seed=3)
    simulate(folder, snapshots=12, progress=False)
    return folder


def test_wls_on_a_feeder_folder(small_folder):
    result = runner.invoke(app, ["bench", "--only", "wls", "--feeder", str(small_folder)])
    assert result.exit_code == 0, result.output
    out = json.loads(result.output)
    assert out["wls_feeder"] == "synthetic31"
    assert out["wls_nodes"] == 93
    assert out["wls_snapshots"] == 12
    assert out["wls_formulation"] == "WlsEstimator"
    assert out["wls_ms_median"] > 0 and out["wls_powerflow_ms_median"] > 0
    assert out["wls_vs_powerflow_ratio"] == pytest.approx(
        out["wls_ms_median"] / out["wls_powerflow_ms_median"], rel=0.5)
    assert out["wls_iterations"] >= 1
    # a new state (no estimator kept) costs its estimator's build on top
    assert out["wls_new_state_ms_median"] > out["wls_ms_median"]
    # the stream: the second half of the 12 steps in order, after the first half
    assert out["wls_stream_steps"] == 6 and out["wls_stream_states"] == 1
    assert out["wls_stream_ms_median"] > 0 and out["wls_stream_ms_mean"] > 0


def test_feeder_refused_for_a_group_that_takes_none(small_folder):
    result = runner.invoke(app, ["bench", "--only", "http", "--feeder", str(small_folder)])
    assert result.exit_code == 1
    assert "bench group http does not measure a feeder folder" in result.output
    assert result.output.strip().count("\n") == 0


def test_feeder_folder_without_truth_or_feeder(tmp_path, small_folder):
    result = runner.invoke(app, ["bench", "--only", "wls", "--feeder", str(tmp_path)])
    assert result.exit_code == 1 and "no feeder.json" in result.output
    (tmp_path / "feeder.json").write_bytes((small_folder / "feeder.json").read_bytes())
    result = runner.invoke(app, ["bench", "--only", "wls", "--feeder", str(tmp_path)])
    assert result.exit_code == 1 and "dsse simulate" in result.output


def test_nodes_row_and_slope(small_folder):
    from dsse.bench_nodes import loglog_slope, wls_row

    assert loglog_slope([10, 100, 1000], [1.0, 100.0, 10000.0]) == pytest.approx(2.0)
    assert loglog_slope([10, 10], [1.0, 2.0]) is None
    row = wls_row(small_folder)
    assert row["nodes"] == 93 and row["formulation"] == "WlsEstimator" and row["sigmas"]
    assert row["wls_ms"] > 0 and row["wls_nocov_ms"] > 0
    # the small feeder's default is the reduced formulation: the sparse one timed beside it
    assert row["sparse_ms"] > 0 and row["sparse_nocov_ms"] > 0
    assert row["sparse_ms"] != row["wls_ms"]
