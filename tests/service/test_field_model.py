"""The shipped field models (``models/ieee123-field``): served beside the lab's, estimating
field snapshots with their tap and switch states, and never silent on a switch state (a
network configuration) the networks were not trained on."""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient

from tests.conftest import ROOT

FIELD_DIR = ROOT / "models" / "ieee123-field"
URL = "/v1/feeders/ieee123-field/estimate"
STEPS = 400


@pytest.fixture(scope="module")
def field_year(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The first days of the field year, simulated under the folder's own conditions."""
    if not (FIELD_DIR / "manifest.json").is_file():
        pytest.skip(f"no trained field model in {FIELD_DIR}")
    pytest.importorskip("opendssdirect", reason="the year is simulated with OpenDSS")
    from training.simulate import simulate

    work = tmp_path_factory.mktemp("fieldyear")
    for name in ("feeder.json", "conditions.json"):
        shutil.copy(FIELD_DIR / name, work / name)
    simulate(work, snapshots=STEPS, workers=1, progress=False)
    return work


@pytest.fixture(scope="module")
def served(make_client: Callable[..., TestClient], field_year: Path) -> TestClient:
    return make_client(models_dir=ROOT / "models")


def _snapshot(year: Path, row: int, scenario: str = "1") -> dict[str, Any]:
    from grid.feeder import Feeder
    from grid.measurements import load_scenario, make_plan
    from training.simulate import Truth
    from training.snapshots import snapshot_from_truth

    plan = make_plan(Feeder.load(year), load_scenario(scenario))
    return snapshot_from_truth(plan, Truth.load(year), row, row, seed=row, noiseless=False,
                               with_truth=True)


def _max_error(doc: dict[str, Any], body: dict[str, Any]) -> float:
    truth = {(v["bus"], v["phase"]): v["vm_pu"] for v in body["truth"]["voltages"]}
    return max(abs(v["vm_pu"] - truth[(v["bus"], v["phase"])]) for v in doc["voltages"])


def test_the_folder_repeats_the_field_year() -> None:
    from training.conditions import Conditions, load_conditions

    if not (FIELD_DIR / "conditions.json").is_file():
        pytest.skip(f"no {FIELD_DIR}/conditions.json")
    assert load_conditions(FIELD_DIR) == Conditions.field()
    man = json.loads((FIELD_DIR / "manifest.json").read_text())
    kinds = {i["type"] for i in man["inputs"]}
    assert {"tap_position", "switch_state", "voltage_phasor"} <= kinds


def test_served_beside_the_lab_feeder_with_its_plan_models(served: TestClient) -> None:
    ready = served.get("/readyz").json()
    by = {f["name"]: f for f in ready["feeders"]}
    for name in ("ieee123", "ieee123-field"):
        assert by[name]["available"], by[name]
        assert set(by[name]["methods"]) == {"auto", "p2n2", "wls"}
    assert served.get("/v1/feeders/ieee123-field").status_code == 200


def test_a_field_snapshot_is_estimated_at_its_states(served: TestClient,
                                                     field_year: Path) -> None:
    body = _snapshot(field_year, 300)
    types = {m["type"] for m in body["measurements"]}
    assert {"tap_position", "switch_state"} <= types
    p2n2 = served.post(URL, params={"method": "p2n2"}, json=body).json()
    assert [w for w in p2n2["warnings"] if w.get("state")] == [], p2n2["warnings"]
    assert all(v["sigma_vm_pu"] > 0 for v in p2n2["voltages"])
    assert _max_error(p2n2, body) < 0.02
    auto = served.post(URL, json=body).json()
    assert auto["method_used"] in ("p2n2+wls", "wls", "p2n2"), auto["reason"]
    assert _max_error(auto, body) < 0.02


def test_a_switch_state_never_trained_on_warns_never_silently(served: TestClient,
                                                              field_year: Path) -> None:
    """The field year never operates a switch: the networks take the switch states as
    inputs, and a state they never saw is another network configuration. P2N2 answers
    with a state warning and widened sigmas; ``auto`` says so too, whatever answers."""
    body = _snapshot(field_year, 300)
    normal = served.post(URL, params={"method": "p2n2"}, json=body).json()
    sw = next(m for m in body["measurements"] if m["type"] == "switch_state")
    assert sw["closed"] is True
    sw["closed"] = False
    doc = served.post(URL, params={"method": "p2n2"}, json=body)
    assert doc.status_code == 200, doc.text
    doc = doc.json()
    state = [w for w in doc["warnings"] if w.get("state")]
    assert [w["input"] for w in state] == [sw["id"]]
    assert state[0]["code"] == "input_out_of_range" and "never seen in training" in \
        state[0]["message"]
    sv = np.array([v["sigma_vm_pu"] for v in doc["voltages"]])
    sv0 = np.array([v["sigma_vm_pu"] for v in normal["voltages"]])
    assert np.all(sv > sv0)
    auto = served.post(URL, json=body).json()
    assert sw["id"] in [w["input"] for w in auto["warnings"] if w.get("state")]
    assert "never seen in training" in auto["reason"], auto["reason"]
    text = served.get("/metrics").text
    assert 'dsse_warned_answers_total{code="input_out_of_range",feeder="ieee123-field"}' in text


def test_plan_models_answer_their_own_scenarios(served: TestClient, field_year: Path) -> None:
    for sc, name in (("2", "scenario-2"), ("3", "scenario-3")):
        if not (FIELD_DIR / f"manifest.{name}.json").is_file():
            pytest.skip(f"no {name} model in {FIELD_DIR}")
        body = _snapshot(field_year, 250, sc)
        doc = served.post(URL, params={"method": "p2n2"}, json=body).json()
        assert doc["model"]["scenario"] == name, doc["reason"]


def test_a_wls_answer_without_node_sigmas_says_why(make_client: Callable[..., TestClient],
                                                   field_year: Path, tmp_path: Path,
                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    """A WLS answer that cannot give node sigmas (here: neither the Kirchhoff basis nor
    the selected inverse) is never silent: a ``no_sigmas`` warning says why, and the
    metrics count it."""
    from grid import wls

    monkeypatch.setattr(wls, "_SPARSE_BASIS_MAX_ENTRIES", 10)
    monkeypatch.setattr(wls.SparseWlsEstimator, "_selected_covariance",
                        lambda self, h, v: None)
    (tmp_path / "ieee123-field").mkdir()
    shutil.copy(FIELD_DIR / "feeder.json", tmp_path / "ieee123-field" / "feeder.json")
    client = make_client(models_dir=tmp_path)  # no model: WLS answers every method but p2n2
    body = _snapshot(field_year, 300)
    for method in ("wls", "auto"):
        doc = client.post(URL, params={"method": method}, json=body)
        assert doc.status_code == 200, doc.text
        doc = doc.json()
        assert doc["method_used"] == "wls"
        assert all(v["sigma_vm_pu"] is None and v["sigma_va_deg"] is None
                   for v in doc["voltages"])
        (w,) = doc["warnings"]
        assert w["code"] == "no_sigmas" and "singular" in w["message"], w
        assert _max_error(doc, body) < 0.02
    text = client.get("/metrics").text
    assert 'dsse_warned_answers_total{code="no_sigmas",feeder="ieee123-field"} 2.0' in text
    # with the field networks beside it, auto still answers by WLS and says what lacks
    shutil.rmtree(tmp_path / "ieee123-field")
    shutil.copytree(FIELD_DIR, tmp_path / "ieee123-field")
    doc = make_client(models_dir=tmp_path).post(URL, json=body).json()
    assert doc["method_used"] == "wls", doc["reason"]
    assert "WLS gives no node sigmas for it, WLS answered" in doc["reason"]
    assert "no_sigmas" in [w["code"] for w in doc["warnings"]]
