"""Simulated truth equals direct OpenDSS solves; profiles; the Dask path."""

from __future__ import annotations

import shutil

import numpy as np
import opendssdirect as dss
import pytest

from grid.feeder import Feeder
from tests.conftest import MODEL_DIR
from training.opendss import PowerFlow
from training.profiles import STEPS_PER_YEAR, ProfileConfig, make_profiles
from training.simulate import Truth, simulate


@pytest.fixture(scope="module")
def model_copy(tmp_path_factory):
    d = tmp_path_factory.mktemp("model")
    shutil.copy(MODEL_DIR / "feeder.json", d / "feeder.json")
    return d


@pytest.fixture(scope="module")
def profiles(ieee123):
    return make_profiles(ieee123)


def test_profiles_shape_peak_and_variation(ieee123, profiles):
    p = profiles.p_kw
    assert p.shape == (STEPS_PER_YEAR, len(ieee123.loads))
    kw = np.array([ld.kw for ld in ieee123.loads])
    np.testing.assert_allclose(p.max(axis=0), kw, rtol=1e-12)
    assert (p > 0).all()
    corr = np.corrcoef(p[:, :40].T)
    off = corr[~np.eye(40, dtype=bool)]
    # correlated through the shared daily shape, but not identical
    assert 0.2 < np.median(off) < 0.95
    pf = p / np.hypot(p, profiles.q_kvar)
    assert pf.std(axis=0).min() > 0.005
    assert {"h0"} < set(profiles.kinds)


def test_profiles_are_reproducible_and_seeded(ieee123, profiles):
    again = make_profiles(ieee123)
    np.testing.assert_array_equal(again.p_kw, profiles.p_kw)
    other = make_profiles(ieee123, ProfileConfig(seed=1))
    assert not np.allclose(other.p_kw, profiles.p_kw)


@pytest.mark.parametrize("sigma", [0.25, 0.5])
def test_profile_variation_has_configured_sigma(ieee123, sigma):
    from training.profiles import _ar1_lognormal

    m = _ar1_lognormal(np.random.default_rng(3), STEPS_PER_YEAR, 20, sigma, 3.0)
    assert m.mean() == pytest.approx(1.0, abs=0.03)
    assert m.std() == pytest.approx(sigma, rel=0.08)
    lag4 = np.corrcoef(np.log(m[:-4, 0]), np.log(m[4:, 0]))[0, 1]  # one hour apart
    assert lag4 == pytest.approx(np.exp(-1 / 3), abs=0.05)


def test_stored_truth_equals_direct_solve(model_copy, profiles):
    truth = simulate(model_copy, snapshots=300, workers=2, chunk_size=100, progress=False)
    stored = Truth.load(model_copy)
    assert stored.steps == 300
    assert stored.metadata["feeder_sha256"] == Feeder.load(model_copy).sha256
    assert stored.metadata["seed"] == 0
    assert "demandlib" in stored.metadata["profiles"]["source"]
    feeder = Feeder.load(model_copy)
    pf = PowerFlow(feeder)
    dss.Text.Command("Set Tolerance=1e-10")
    for k in (0, 77, 150, 299):
        pf.set_loads(profiles.p_kw[k], profiles.q_kvar[k])
        pf.solve()
        np.testing.assert_allclose(stored.voltages_pu[k], pf.voltages_v() / feeder.v_base_v,
                                   rtol=0, atol=1e-9)
        p, _ = pf.load_powers()
        np.testing.assert_allclose(stored.load_p_kw[k], p, rtol=1e-9)
        np.testing.assert_allclose(stored.pmu_currents_a[k], pf.branch_currents_a(), rtol=1e-8,
                                   atol=1e-6)
    np.testing.assert_array_equal(truth.voltages_pu, stored.voltages_pu)


def test_dask_cluster_path_equals_local(model_copy, tmp_path):
    from distributed import LocalCluster

    shutil.copy(model_copy / "feeder.json", tmp_path / "feeder.json")
    local = simulate(tmp_path, snapshots=120, workers=1, chunk_size=40, progress=False,
                     write=False)
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                      dashboard_address=None) as cluster:
        dist = simulate(tmp_path, snapshots=120, scheduler=cluster.scheduler_address,
                        chunk_size=40, progress=False)
    assert dist.metadata["executor"] == "dask"
    # chunks start from a different initial point: equal to the solver tolerance
    np.testing.assert_allclose(dist.voltages_pu, local.voltages_pu, rtol=0, atol=1e-9)
    assert Truth.load(tmp_path).steps == 120


@pytest.mark.parametrize("scale", [1.0, 1.45])
def test_load_and_current_models_equal_opendss(ieee123, profiles, scale):
    """At heavy load some constant-PQ loads drop below vminpu and turn constant-Z."""
    from training.simulate import LoadPowerModel, pmu_current_model

    pf = PowerFlow(ieee123)
    dss.Text.Command("Set Tolerance=1e-10")
    k = int(np.argmax(profiles.p_kw.sum(axis=1)))
    p, q = profiles.p_kw[k] * scale, profiles.q_kvar[k] * scale
    pf.set_loads(p, q)
    pf.solve()
    v = pf.voltages_v()
    lp, lq = LoadPowerModel(ieee123).powers(v[None], p[None], q[None])
    p_dss, q_dss = pf.load_powers()
    np.testing.assert_allclose(lp[0], p_dss, rtol=1e-8, atol=1e-8)
    np.testing.assert_allclose(lq[0], q_dss, rtol=1e-8, atol=1e-8)
    np.testing.assert_allclose(v @ pmu_current_model(ieee123).T, pf.branch_currents_a(),
                               rtol=1e-8, atol=1e-6)
    if scale > 1:
        assert (np.abs(v / ieee123.v_base_v) < 0.95).any()
