"""A year as a utility runs it: source profile, controls acting, PV, feeder loadshapes.

Every test runs on small feeders generated here (tests/feeders.py): an LTC, a bank of
three single-phase regulators, a capacitor with its CapControl, switches, a PVSystem and
a load on a CSV loadshape. Truth is checked against OpenDSS's own solution.
"""

from __future__ import annotations

import json
import shutil

import numpy as np
import opendssdirect as dss
import pytest
from typer.testing import CliRunner

from grid.errors import DsseError
from grid.feeder import Feeder
from tests.feeders import write_field_feeder
from training.conditions import CONDITIONS_FILE, Conditions, load_conditions
from training.opendss import PowerFlow, import_feeder, write_feeder
from training.profiles import (
    STEPS_PER_YEAR,
    cloud_index,
    make_profiles,
    resample_shape,
    source_profile,
)
from training.simulate import LoadPowerModel, Truth, simulate, solve_steps, year_inputs

DAY = 96
# the CapControl's band put where the feeder's voltage at m3 moves over a day
CAP_BAND = ("ON=118 OFF=126", "ON=121.7 OFF=122.5")


def _model(tmp_path_factory, name: str, pv: bool = True, cap_band: bool = False):
    root = tmp_path_factory.mktemp(name)
    entry = write_field_feeder(root / "src", pv=pv)
    if cap_band:
        entry.write_text(entry.read_text().replace(*CAP_BAND))
    doc = import_feeder(entry, ["sourcebus", "m2"], name=name)
    write_feeder(doc, root / "model")
    return root / "model"


@pytest.fixture(scope="module")
def field_dir(tmp_path_factory):
    return _model(tmp_path_factory, "fieldpv", pv=True, cap_band=True)


@pytest.fixture(scope="module")
def btm_dir(tmp_path_factory):
    return _model(tmp_path_factory, "fieldbtm", pv=False)


@pytest.fixture(scope="module")
def field_cond():
    return Conditions.field(pv_share=0.3)


@pytest.fixture(scope="module")
def field_day(field_dir, field_cond):
    """Two days of the field year, one worker (the sequential reference)."""
    return simulate(field_dir, snapshots=2 * DAY, workers=1, progress=False, write=False,
                    conditions=field_cond)


def _replay(pf: PowerFlow, truth: Truth, k: int, p_kw: np.ndarray, q_kvar: np.ndarray) -> None:
    """Solve step k with controls off at the recorded taps, capacitors and source."""
    pf.set_control_mode("off")
    pf.set_taps(truth.taps[k])
    pf.set_capacitor_states(truth.capacitors[k])
    pf.set_source_pu(truth.source_pu[k])
    pf.set_loads(p_kw, q_kvar)
    pf.solve()


def test_taps_follow_the_source_and_are_recorded(field_dir, field_day, field_cond):
    feeder = Feeder.load(field_dir)
    t = field_day
    assert t.taps.shape == (2 * DAY, len(feeder.regulators)) == (2 * DAY, 4)
    assert t.metadata["regulators"] == [r.name for r in feeder.regulators]
    ltc = t.taps[:, 0].astype(float)
    assert len(np.unique(ltc)) >= 3  # the LTC works over the day
    # a higher transmission voltage is met by a lower LTC tap
    assert np.corrcoef(ltc, t.source_pu)[0, 1] < -0.5
    ops = t.metadata["operations"]
    assert ops["tap_operations"] == int(np.abs(np.diff(t.taps, axis=0)).sum()) > 0
    assert sum(ops["per_regulator"].values()) == ops["tap_operations"]
    # the recorded state is the state that was solved: replaying it with controls off
    # gives OpenDSS's same voltages, PMU currents (through the LTC) and load powers
    inputs = year_inputs(feeder, field_cond)
    pf = PowerFlow(feeder)
    dss.Text.Command("Set Tolerance=1e-10")
    pf.set_pv_rating(inputs.setup["pv_pmpp_kw"])
    moved = [k for k in range(1, 2 * DAY) if (t.taps[k] != t.taps[k - 1]).any()]
    off_neutral = [k for k in moved if (t.taps[k] != 0).all()][:3]
    assert off_neutral
    for k in off_neutral:
        pf.set_irradiance(inputs.irradiance[k])
        _replay(pf, t, k, inputs.p_kw[k], inputs.q_kvar[k])
        np.testing.assert_array_equal(pf.taps(), t.taps[k])
        np.testing.assert_allclose(t.voltages_pu[k], pf.voltages_v() / feeder.v_base_v,
                                   rtol=0, atol=1e-8)
        np.testing.assert_allclose(t.pmu_currents_a[k], pf.branch_currents_a(), rtol=1e-7,
                                   atol=1e-5)
        p, q = pf.load_powers()
        np.testing.assert_allclose(t.load_p_kw[k], p, rtol=1e-7, atol=1e-6)
        np.testing.assert_allclose(t.load_q_kvar[k], q, rtol=1e-7, atol=1e-6)


def test_load_power_model_holds_at_moved_taps(field_dir, field_day, field_cond):
    """The PMU sits on the LTC's primary: the fixed-admittance model would be wrong."""
    feeder = Feeder.load(field_dir)
    t = field_day
    k = int(np.argmax(np.abs(t.taps[:, 0])))
    inputs = year_inputs(feeder, field_cond)
    v = t.voltages_pu[k] * feeder.v_base_v
    lp, _ = LoadPowerModel(feeder).powers(v[None], inputs.p_kw[k][None], inputs.q_kvar[k][None])
    demand = [j for j, ld in enumerate(feeder.loads) if not ld.is_der]
    np.testing.assert_allclose(lp[0, demand], t.load_p_kw[k, demand], rtol=1e-12)


def test_a_capacitor_switches_and_states_carry(field_day):
    t = field_day
    c = t.capacitors[:, 0]
    assert t.capacitors.dtype == np.int8 and set(np.unique(c)) == {0, 1}
    switchings = int((np.diff(c) != 0).sum())
    assert t.metadata["operations"]["capacitor_operations"] == switchings >= 1
    # hysteresis: the state is held over steps, not re-decided from scratch
    assert switchings < len(c) // 4


def test_switch_states_recorded(field_dir, field_day):
    feeder = Feeder.load(field_dir)
    assert t_switch_names(field_day) == [s.name for s in feeder.switches]
    want = [not s.normally_open for s in feeder.switches]
    assert (field_day.switches == np.asarray(want)).all()


def t_switch_names(truth: Truth) -> list[str]:
    return truth.metadata["switches"]


def test_source_profile_stays_in_its_band_and_is_seeded():
    v = source_profile(STEPS_PER_YEAR, 0.95, 1.05, seed=3)
    assert v.min() > 0.95 and v.max() < 1.05
    assert v.max() - v.min() > 0.07  # it uses the band
    hourly = v.reshape(-1, 4).mean(axis=1).reshape(-1, 24).mean(axis=0)
    assert hourly.max() - hourly.min() > 0.01  # a daily shape
    # slow: a 15-minute step moves little against the year's spread
    assert np.diff(v).std() < 0.15 * v.std()
    assert np.corrcoef(v[:-1], v[1:])[0, 1] > 0.98
    np.testing.assert_array_equal(v, source_profile(STEPS_PER_YEAR, 0.95, 1.05, seed=3))
    assert not np.allclose(v, source_profile(STEPS_PER_YEAR, 0.95, 1.05, seed=4))
    narrow = source_profile(2000, 0.99, 1.01, seed=0)
    assert narrow.min() > 0.99 and narrow.max() < 1.01


def test_simulated_source_follows_the_conditions(field_day, field_cond):
    want = source_profile(STEPS_PER_YEAR, field_cond.source_min_pu, field_cond.source_max_pu,
                          field_cond.seed)[:2 * DAY]
    np.testing.assert_array_equal(field_day.source_pu, want)


def test_behind_the_meter_pv_nets_the_load_at_noon_and_not_at_night(btm_dir):
    feeder = Feeder.load(btm_dir)
    cond = Conditions.field(pv_share=0.3, clouds=False, controls="off", source="fixed")
    inputs = year_inputs(feeder, cond)
    demand = inputs.profiles.p_kw
    assert inputs.irradiance is None  # no PVSystem: behind the meter
    peak = demand.sum(axis=1).max()
    pv = (demand - inputs.p_kw).sum(axis=1)
    day = 180 * DAY  # a summer day
    noon = day + int(np.argmax(inputs.pv_kw[day:day + DAY]))
    g = inputs.pv_kw[noon] / (0.3 * peak)
    assert 0.7 < g < 1.1  # clear-sky plane-of-array irradiance at summer noon, kW/m²
    assert pv[noon] == pytest.approx(0.3 * peak * g, rel=1e-9)
    assert pv[day + 8] == 0.0 and pv[day:day + 16].max() == 0.0  # 00:00-04:00
    np.testing.assert_array_equal(inputs.q_kvar, inputs.profiles.q_kvar)  # unity pf
    # the truth's metered load is the net, solved by OpenDSS
    t = solve_steps(feeder, [day + 8, noon], conditions=cond)
    np.testing.assert_allclose(t.load_p_kw.sum(axis=1),
                               [demand[day + 8].sum(), demand[noon].sum() - pv[noon]], rtol=0.02)
    assert t.load_p_kw[1].sum() < demand[noon].sum() - 0.2 * peak * g


def test_pv_on_the_feeders_own_pvsystem(field_dir, field_day, field_cond):
    feeder = Feeder.load(field_dir)
    inputs = year_inputs(feeder, field_cond)
    t = field_day
    assert t.metadata["ders"] == ["PVSystem.pv1"]
    cap = inputs.setup["pv_pmpp_kw"][0]
    assert cap == pytest.approx(0.3 * inputs.profiles.p_kw[:, [not ld.is_der for ld in
                                                                 feeder.loads]].sum(axis=1).max())
    g = inputs.irradiance[: 2 * DAY]
    lit = g > 0.25  # above the inverter's cut-in
    np.testing.assert_allclose(t.der_p_kw[lit, 0], -cap * g[lit], rtol=1e-6)
    assert (t.der_p_kw[g == 0, 0] == 0).all() and (g == 0).sum() > 40
    col = [k for k, ld in enumerate(feeder.loads) if ld.is_der]
    np.testing.assert_array_equal(t.load_p_kw[:, col], t.der_p_kw)
    # demand loads are not netted where the feeder has its own PV
    demand = [k for k, ld in enumerate(feeder.loads) if not ld.is_der]
    np.testing.assert_array_equal(inputs.p_kw[:, demand], inputs.profiles.p_kw[:, demand])


def test_clouds_are_seeded_and_bounded():
    k = cloud_index(STEPS_PER_YEAR, seed=1)
    assert k.min() > 0.0 and k.max() <= 1.0
    days = k.reshape(-1, DAY).mean(axis=1)
    assert days.std() > 0.15  # clear, partly cloudy and overcast days
    np.testing.assert_array_equal(k, cloud_index(STEPS_PER_YEAR, seed=1))


def test_a_csv_loadshape_is_followed(btm_dir):
    feeder = Feeder.load(btm_dir)
    src = feeder.data["opendss"]["files"]
    mult = np.array([float(x) for x in src["shapes/day.csv"].split()])
    cond = Conditions.lab(loads="feeder", sigma=0.0)
    inputs = year_inputs(feeder, cond)
    k = [ld.name.lower() for ld in feeder.loads].index("l2")
    hour = (np.arange(3 * DAY) * 15 // 60) % 24
    np.testing.assert_allclose(inputs.p_kw[: 3 * DAY, k], 600.0 * mult[hour], rtol=1e-12)
    np.testing.assert_allclose(inputs.q_kvar[: 3 * DAY, k], 250.0 * mult[hour], rtol=1e-12)
    assert inputs.info["loads_following_feeder_loadshapes"] == 1
    assert inputs.profiles.kinds[k] == "loadshape:day"
    bdew = make_profiles(feeder, cond.profile_config())
    others = [j for j in range(len(feeder.loads)) if j != k]
    np.testing.assert_array_equal(inputs.p_kw[:, others], bdew.p_kw[:, others])


def test_one_minute_shape_is_averaged_to_15_minutes():
    minutes = np.arange(1440, dtype=float)
    v = resample_shape(minutes, 1 / 60, 3 * DAY)
    np.testing.assert_allclose(v[:DAY], minutes.reshape(DAY, 15).mean(axis=1))
    np.testing.assert_array_equal(v[DAY:2 * DAY], v[:DAY])  # a daily shape repeats
    hourly = resample_shape(np.arange(24.0), 1.0, DAY)
    np.testing.assert_array_equal(hourly, np.repeat(np.arange(24.0), 4))
    # a 10-minute shape: windows straddle points and are integrated
    ten = resample_shape(np.arange(144.0), 1 / 6, 2)
    np.testing.assert_allclose(ten, [(0 * 10 + 1 * 5) / 15, (1 * 5 + 2 * 10) / 15])


def test_conditions_json_repeats_the_year(tmp_path, field_dir):
    from dsse.cli import app

    d = tmp_path / "m"
    d.mkdir()
    shutil.copy(field_dir / "feeder.json", d / "feeder.json")
    runner = CliRunner()
    r1 = runner.invoke(app, ["simulate", str(d), "--conditions", "field", "--snapshots", "24",
                             "--workers", "1", "--seed", "5", "--source-min", "0.96"])
    assert r1.exit_code == 0, r1.output
    assert "tap and" in r1.output and "capacitor operations" in r1.output
    stored = load_conditions(d)
    assert stored == Conditions.field(seed=5, source_min_pu=0.96)
    first = Truth.load(d, mmap=False)
    assert first.metadata["conditions"]["seed"] == 5
    assert f"{first.metadata['operations']['tap_operations']} tap" in r1.output
    r2 = runner.invoke(app, ["simulate", str(d), "--snapshots", "24", "--workers", "1"])
    assert r2.exit_code == 0, r2.output
    again = Truth.load(d, mmap=False)
    # same year; in one process the solver starts from the previous run's last point
    np.testing.assert_allclose(again.voltages_pu, first.voltages_pu, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(again.taps, first.taps)
    np.testing.assert_array_equal(again.source_pu, first.source_pu)
    assert again.source_pu.min() > 0.96
    # a flag overrides and rewrites
    r3 = runner.invoke(app, ["simulate", str(d), "--snapshots", "4", "--workers", "1",
                             "--controls", "off"])
    assert r3.exit_code == 0, r3.output
    assert load_conditions(d) == Conditions.field(seed=5, source_min_pu=0.96, controls="off")
    assert len(np.unique(Truth.load(d).taps, axis=0)) == 1  # nothing moves


def test_lab_folder_without_conditions_simulates_as_before(tmp_path):
    from tests.conftest import MODEL_DIR

    shutil.copy(MODEL_DIR / "feeder.json", tmp_path / "feeder.json")
    t = simulate(tmp_path, snapshots=6, workers=1, progress=False)
    assert not (tmp_path / CONDITIONS_FILE).exists()
    assert t.metadata["conditions_lab"] is True
    assert (t.source_pu == 1.0).all() and t.taps.shape == (6, 0)
    assert t.metadata["operations"]["tap_operations"] == 0
    feeder = Feeder.load(tmp_path)
    profiles = make_profiles(feeder)
    pf = PowerFlow(feeder)
    dss.Text.Command("Set Tolerance=1e-10")
    for k in range(6):  # a bare OpenDSS loop with controls off, as the lab always ran
        pf.set_loads(profiles.p_kw[k], profiles.q_kvar[k])
        pf.solve()
        np.testing.assert_allclose(t.voltages_pu[k], pf.voltages_v() / feeder.v_base_v,
                                   rtol=0, atol=1e-12)
    np.testing.assert_allclose(t.load_p_kw, LoadPowerModel(feeder).powers(
        t.voltages_pu * feeder.v_base_v, profiles.p_kw[:6], profiles.q_kvar[:6])[0], rtol=1e-12)
    lab = simulate(tmp_path, snapshots=6, workers=1, progress=False, write=False,
                   conditions=Conditions.lab())
    np.testing.assert_allclose(lab.voltages_pu, t.voltages_pu, rtol=0, atol=1e-12)
    # an old folder (no state arrays) still loads
    for name in ("source_pu", "taps", "capacitors", "switches", "der_p_kw", "der_q_kvar"):
        (tmp_path / "truth" / f"{name}.npy").unlink()
    old = Truth.load(tmp_path)
    assert old.taps is None and old.source_pu is None and old.steps == 6


@pytest.mark.slow
def test_chunks_carry_the_control_state_locally_and_on_dask(field_dir, field_day, field_cond):
    from distributed import LocalCluster

    ref = Truth(**{k: (v[:DAY] if isinstance(v, np.ndarray) else v)
                   for k, v in vars(field_day).items()})

    pool = simulate(field_dir, snapshots=DAY, workers=2, chunk_size=DAY // 4,
                    progress=False, write=False, conditions=field_cond)
    assert pool.metadata["chunks"]["count"] == 4
    assert pool.metadata["chunks"]["rerun_for_state"] >= 1  # the speculative start was wrong
    np.testing.assert_array_equal(pool.taps, ref.taps)
    np.testing.assert_array_equal(pool.capacitors, ref.capacitors)
    np.testing.assert_allclose(pool.voltages_pu, ref.voltages_pu, rtol=0, atol=1e-8)
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                      dashboard_address=None) as cluster:
        dist = simulate(field_dir, snapshots=DAY, scheduler=cluster.scheduler_address,
                        chunk_size=DAY // 4, progress=False, write=False, conditions=field_cond)
    assert dist.metadata["executor"] == "dask"
    np.testing.assert_array_equal(dist.taps, ref.taps)
    np.testing.assert_array_equal(dist.capacitors, ref.capacitors)
    np.testing.assert_allclose(dist.voltages_pu, ref.voltages_pu, rtol=0, atol=1e-8)
    assert dist.metadata["operations"]["tap_operations"] == int(
        np.abs(np.diff(ref.taps, axis=0)).sum())


def test_bad_conditions_name_every_problem(tmp_path):
    (tmp_path / CONDITIONS_FILE).write_text(json.dumps(
        {"controls": "time", "source_min_pu": 1.1, "source_max_pu": 1.0, "pv_share": "x",
         "colour": 1}))
    with pytest.raises(DsseError) as err:
        load_conditions(tmp_path)
    msg = str(err.value)
    assert "unknown key 'colour'" in msg and "pv_share must be a float" in msg
    with pytest.raises(DsseError) as err:
        Conditions.lab(controls="time", source_min_pu=1.1, source_max_pu=1.0)
    assert "controls 'time'" in str(err.value) and "source band" in str(err.value)


def test_on_demand_steps_with_controls_warm_up_a_day(field_dir, field_day, field_cond):
    feeder = Feeder.load(field_dir)
    k = 2 * DAY - 1
    t = solve_steps(feeder, [k], conditions=field_cond)
    assert "warm-up" in t.metadata["control_history"]
    assert t.taps.shape == (1, 4) and t.source_pu[0] == field_day.source_pu[k]
    # a day of history from the compiled state settles where the year's run stands
    np.testing.assert_array_equal(t.taps[0], field_day.taps[k])
    np.testing.assert_allclose(t.voltages_pu[0], field_day.voltages_pu[k], rtol=0, atol=1e-8)


def test_a_cvr_load_takes_opendss_powers(tmp_path):
    entry = write_field_feeder(tmp_path / "src", pv=False)
    entry.write_text(entry.read_text().replace(
        "conn=delta model=1 kv=4.16 kw=450", "conn=delta model=4 cvrwatts=0.8 cvrvars=3 "
        "kv=4.16 kw=450"))
    write_feeder(import_feeder(entry, ["sourcebus", "m2"], name="cvr"), tmp_path / "m")
    feeder = Feeder.load(tmp_path / "m")
    t = simulate(tmp_path / "m", snapshots=3, workers=1, progress=False, write=False)
    profiles = make_profiles(feeder)
    pf = PowerFlow(feeder)
    dss.Text.Command("Set Tolerance=1e-10")
    pf.set_loads(profiles.p_kw[2], profiles.q_kvar[2])
    pf.solve()
    p, q = pf.load_powers()
    np.testing.assert_allclose(t.load_p_kw[2], p, rtol=1e-7)
    np.testing.assert_allclose(t.load_q_kvar[2], q, rtol=1e-7)
    k = [ld.name for ld in feeder.loads].index("l3")
    assert abs(p[k] - profiles.p_kw[2, k]) > 1e-3 * profiles.p_kw[2, k]  # not constant PQ


def test_a_snapshot_of_a_field_folder_without_truth_is_solved_under_its_conditions(
        field_dir, field_cond, tmp_path):
    from training.snapshots import make_snapshot

    folder = tmp_path / "m"
    shutil.copytree(field_dir, folder, ignore=shutil.ignore_patterns("truth"))
    (folder / CONDITIONS_FILE).write_text(json.dumps(field_cond.to_json()))
    k = 2 * DAY - 1
    body = make_snapshot(folder, "1", k, noiseless=True, with_truth=True)
    want = solve_steps(Feeder.load(folder), [k], conditions=field_cond)
    lab = solve_steps(Feeder.load(folder), [k])
    got = np.asarray([v["vm_pu"] for v in body["truth"]["voltages"]])
    np.testing.assert_allclose(got, np.abs(want.voltages_pu[0]), rtol=0, atol=1e-9)
    assert np.abs(got - np.abs(lab.voltages_pu[0])).max() > 1e-3  # not the laboratory's
    assert body["truth"]["states"]  # the conditions' taps, as the field year has them
