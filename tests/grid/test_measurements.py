"""The measurement model: scenarios, noise, snapshot validation."""

from __future__ import annotations

import math
import os
import pickle
import subprocess
import sys

import numpy as np
import pytest

from grid.errors import InvalidMeasurement, InvalidScenario
from grid.measurements import (
    LayoutKey,
    MeasurementLayout,
    Scenario,
    builtin_scenarios,
    load_scenario,
    make_plan,
    parse_snapshot,
)


@pytest.fixture(scope="module")
def plan1(ieee123):
    return make_plan(ieee123, load_scenario("1"))


def _truth(feeder, steps):
    rng = np.random.default_rng(5)
    v = (1 + 0.02 * rng.standard_normal((steps, feeder.n_nodes))) * np.exp(
        1j * np.radians(rng.uniform(-150, 150, (steps, feeder.n_nodes))))
    n_i = sum(len(feeder.branch(b).nodes1) for p in feeder.pmus for b in p.branches)
    cur = rng.uniform(20, 300, (steps, n_i)) * np.exp(1j * rng.uniform(-3, 3, (steps, n_i)))
    p = rng.uniform(5, 100, (steps, len(feeder.loads)))
    return v, cur, p, 0.4 * p


def test_builtin_scenarios_and_counts(ieee123):
    assert builtin_scenarios() == ["scenario-1", "scenario-2", "scenario-3"]
    kinds = [m.kind for m in make_plan(ieee123, load_scenario(1)).measurements]
    assert kinds.count("voltage_phasor") == 6
    assert kinds.count("power") == 91
    assert kinds.count("zero_injection") == 34
    s3 = make_plan(ieee123, load_scenario(3))
    assert sum(m.kind == "power" for m in s3.measurements) == 91 - 14
    assert load_scenario(2).pseudo == 0.5


@pytest.mark.parametrize(
    ("kind", "channel", "expected"),
    [
        ("voltage_phasor", 0, "rel:0.01"),
        ("voltage_phasor", 1, f"abs:{math.degrees(0.01 / 3)}"),
        ("current_phasor", 0, "rel:0.01"),
        ("current_phasor", 1, f"abs:{math.degrees(0.01 / 3)}"),
        ("power", 0, "rel:0.30"),
        ("power", 1, "rel:0.30"),
    ],
)
def test_noise_sigma_within_5_percent(ieee123, plan1, kind, channel, expected):
    steps = 10_000
    v, cur, p, q = _truth(ieee123, steps)
    clean, _ = plan1.sample(v, cur, p, q, rng=None)
    noisy, sig = plan1.sample(v, cur, p, q, rng=np.random.default_rng(11))
    labels = plan1.channel_labels
    by_id = plan1.by_id()
    cols = [i for i, (mid, _c) in enumerate(labels)
            if by_id[mid].kind == kind and by_id[mid].channels.index(_c) == channel]
    col = cols[0]
    err = noisy[:, col] - clean[:, col]
    mode, value = expected.split(":")
    target = float(value) / (3 if mode == "rel" else 1)
    measured = (err / clean[:, col]).std() if mode == "rel" else err.std()
    assert measured == pytest.approx(target, rel=0.05)
    assert abs(err.mean()) < 4 * err.std() / math.sqrt(steps)
    # the sigma the snapshot reports is from the measured value
    if mode == "rel":
        np.testing.assert_allclose(sig[:, col], np.maximum(np.abs(noisy[:, col]) * target, 1e-3))


def test_noiseless_equals_truth(ieee123, plan1):
    v, cur, p, q = _truth(ieee123, 3)
    vals, _ = plan1.sample(v, cur, p, q, rng=None)
    m = plan1.to_measurements(vals[1], vals[1] * 0 + 1)
    first = m[0]
    assert first.id == "pmu-149-va"
    assert first.values[0] == pytest.approx(abs(v[1, first.nodes[0]]))


def test_scenario_file_problems_are_gathered():
    with pytest.raises(InvalidScenario) as err:
        Scenario.from_dict({"name": "x", "bogus": 1, "loads": {"pseudo": {"max_error": -1}},
                            "zero_injection": {"max_error": "tiny"}})
    text = str(err.value)
    assert "unknown key 'bogus'" in text
    assert "loads.pseudo.max_error" in text
    assert "zero_injection.max_error" in text


def test_scenario_naming_unknown_load(ieee123):
    sc = Scenario.from_dict({"name": "x", "loads": {"removed": ["S1a", "nosuch"]}})
    with pytest.raises(InvalidScenario, match="removed load 'nosuch'"):
        make_plan(ieee123, sc)


def test_unknown_scenario():
    with pytest.raises(InvalidScenario, match="no scenario 'seven'"):
        load_scenario("seven")


def _snap(plan, feeder):
    v, cur, p, q = _truth(feeder, 1)
    vals, sig = plan.sample(v, cur, p, q, rng=None)
    return {"measurements": plan.snapshot_json(vals[0], sig[0])}


def test_round_trip_snapshot(ieee123, plan1):
    body = _snap(plan1, ieee123)
    ms = parse_snapshot(ieee123, body, plan1)
    _, present = plan1.values_from(ms)
    assert present.all()
    assert len(ms) == len(plan1.measurements)


def test_every_problem_is_reported(ieee123, plan1):
    body = _snap(plan1, ieee123)
    ms = body["measurements"]
    ms[0]["vm_pu"] = float("nan")
    ms[1]["vm_pu"] = -1.0
    ms[2]["phase"] = "d"
    ms[3]["bus"] = "nowhere"
    power = [i for i, m in enumerate(ms) if m["type"] == "power"]
    ms[power[0]]["load"] = "nosuch"
    ms[11]["id"] = ms[12]["id"]
    ms[20]["type"] = "temperature"
    del ms[power[1]]["p_kw"]
    ms.append({"id": "x-1", "type": "current_phasor", "bus": "149", "phase": "a",
               "element": "Line.nosuch", "i_a": 1.0, "ia_deg": 0.0})
    ms.append({"id": "x-2", "type": "zero_injection", "bus": "1"})
    with pytest.raises(InvalidMeasurement) as err:
        parse_snapshot(ieee123, body, plan1)
    text = "\n".join(err.value.problems)
    for needle in ("must be a finite number", "must not be negative", "phase must be one of",
                   "unknown bus 'nowhere'", "unknown load 'nosuch'", "duplicate id",
                   "unknown type 'temperature'", "missing 'p_kw'", "unknown element",
                   "has a load, it cannot be a zero-injection bus"):
        assert needle in text, needle
    assert len(err.value.problems) >= 10


@pytest.mark.parametrize(
    ("body", "message"),
    [
        ([], "body must be an object"),
        ({"measurements": []}, "no measurements"),
        ({"measurements": [{}] * 10_001}, "too many measurements"),
    ],
)
def test_malformed_bodies(ieee123, body, message):
    with pytest.raises(InvalidMeasurement, match=message):
        parse_snapshot(ieee123, body)


def test_default_sigmas_from_the_plan(ieee123, plan1):
    body = {"measurements": [{"id": "load-S1a", "type": "power", "load": "s1a", "p_kw": 30.0,
                              "q_kvar": 12.0}]}
    (m,) = parse_snapshot(ieee123, body, plan1)
    assert m.element == "S1a"
    assert m.sigmas == pytest.approx((30.0 * 0.1, 12.0 * 0.1))


def test_layouts_of_one_configuration_share_one_key(plan1) -> None:
    a, b = MeasurementLayout(plan1.measurements), MeasurementLayout(list(plan1.measurements))
    assert a is not b and a.key is b.key  # one object: look-ups compare it by identity
    plain = tuple((m.id, m.kind, m.bus, m.phase, m.element) for m in plan1.measurements)
    assert a.key == plain and hash(a.key) == hash(plain)
    assert pickle.loads(pickle.dumps(a)).key is a.key


def test_a_layout_key_hashes_afresh_in_another_process(plan1) -> None:
    """Strings hash differently in each process: a loaded key must not keep the old hash."""
    key = MeasurementLayout(plan1.measurements).key
    check = ("import pickle, sys; k = pickle.loads(sys.stdin.buffer.read()); "
             "assert hash(k) == tuple.__hash__(k) == hash(tuple(k)), 'stale hash'; "
             "print(type(k).__name__)")
    out = subprocess.run([sys.executable, "-c", check], input=pickle.dumps(key),
                         capture_output=True, env={**os.environ, "PYTHONHASHSEED": "random"},
                         check=True)
    assert out.stdout.decode().strip() == LayoutKey.__name__
