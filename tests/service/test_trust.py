"""Every answer says how far to trust it: calibrated sigmas, the out-of-range guard, warnings."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient

from tests.conftest import MODEL_DIR

URL = "/v1/feeders/ieee123/estimate"


@pytest.fixture(scope="module")
def trained(make_client: Callable[..., TestClient], real_models: Path) -> TestClient:
    man = json.loads((MODEL_DIR / "manifest.json").read_text())
    if "calibration" not in man:
        pytest.skip("the shipped model has no calibration")
    return make_client(models_dir=real_models)


def _pmus_above_range(body: dict[str, Any], factor: float = 1.08) -> tuple[dict[str, Any],
                                                                            list[str]]:
    """Every PMU voltage magnitude ``factor`` times the largest the model was trained on."""
    man = json.loads((MODEL_DIR / "manifest.json").read_text())
    top = {i["id"]: float(np.hypot(*np.maximum(np.abs(i["min"]), np.abs(i["max"]))))
           for i in man["inputs"] if i["type"] == "voltage_phasor"}
    for m in body["measurements"]:
        if m["id"] in top:
            m["vm_pu"] = factor * top[m["id"]]
    return body, sorted(top)


def test_p2n2_answers_carry_calibrated_sigmas(trained: TestClient,
                                              snapshot: Callable[..., dict[str, Any]]) -> None:
    doc = trained.post(URL, params={"method": "p2n2"}, json=snapshot("1", 4242)).json()
    sv = np.array([v["sigma_vm_pu"] for v in doc["voltages"]], dtype=float)
    sa = np.array([v["sigma_va_deg"] for v in doc["voltages"]], dtype=float)
    assert np.isfinite(sv).all() and np.isfinite(sa).all()
    assert 2e-5 < np.median(sv) < 5e-4  # P2N2's lab accuracy: RMSE 1e-4 p.u.
    assert doc["warnings"] == []


def test_pmu_magnitudes_eight_percent_above_the_range_warn(
        trained: TestClient, snapshot: Callable[..., dict[str, Any]]) -> None:
    normal = trained.post(URL, params={"method": "p2n2"}, json=snapshot("1", 4242)).json()
    body, pmu_ids = _pmus_above_range(snapshot("1", 4242))
    doc = trained.post(URL, params={"method": "p2n2"}, json=body).json()
    out = [w for w in doc["warnings"] if w["code"] == "input_out_of_range"]
    assert {w["input"] for w in out} == set(pmu_ids)
    for w in out:
        lo, hi = w["range"]
        assert w["value"] > hi or w["value"] < lo
        assert w["excess_sigmas"] > 3.0 and w["input"] in w["message"]
    sv = np.array([v["sigma_vm_pu"] for v in doc["voltages"]])
    sv0 = np.array([v["sigma_vm_pu"] for v in normal["voltages"]])
    # widened by the excess: at least the 8 % shift of the voltage level, in p.u.
    assert np.all(sv > sv0) and np.median(sv) > 0.05
    auto = trained.post(URL, json=body).json()
    assert auto["method_used"] == "wls", auto["reason"]
    assert "outside P2N2's training range" in auto["reason"]
    assert {w["input"] for w in auto["warnings"] if w["code"] == "input_out_of_range"} == \
        set(pmu_ids)
    batch = trained.post(URL + "/batch", json={"snapshots": [body, snapshot("1", 4242)]}).json()
    first, second = batch["estimates"]
    assert first["warnings"] == auto["warnings"] and second["warnings"] == []
    text = trained.get("/metrics").text
    assert 'dsse_warned_answers_total{code="input_out_of_range",feeder="ieee123"}' in text


def test_columnar_answers_carry_warnings(trained: TestClient,
                                         snapshot: Callable[..., dict[str, Any]]) -> None:
    body, _ = _pmus_above_range(snapshot("1", 4242))
    ms = body["measurements"]
    keys = {"voltage_phasor": ("vm_pu", "va_deg"), "current_phasor": ("i_a", "ia_deg"),
            "power": ("p_kw", "q_kvar"), "voltage_magnitude": ("vm_pu",),
            "zero_injection": ()}
    layout = [{k: m[k] for k in ("id", "type", "bus", "phase", "element", "load") if k in m}
              for m in ms]
    row = [m[c] for m in ms for c in keys[m["type"]]]
    doc = trained.post(URL + "/batch", params={"method": "p2n2"},
                       json={"layout": layout, "values": [row]}).json()
    assert [w["code"] for w in doc["warnings"][0]].count("input_out_of_range") >= 6


def test_an_uncalibrated_model_says_so(client: TestClient,
                                       snapshot: Callable[..., dict[str, Any]]) -> None:
    doc = client.post(URL, params={"method": "p2n2"}, json=snapshot("1", 4242)).json()
    assert doc["voltages"][0]["sigma_vm_pu"] is None
    assert [w["code"] for w in doc["warnings"]] == ["uncalibrated"]
