"""The estimator policy: auto combines P2N2 and WLS where both vouch for their answers."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient

from grid.errors import ConvergenceError, DsseError, NotObservableError
from grid.estimate import Estimate, WlsDiagnostics
from grid.feeder import Feeder
from service import policy
from tests.service.conftest import wls_works

URL = "/v1/feeders/ieee123/estimate"


@pytest.fixture(scope="module")
def wls() -> None:
    why = wls_works()
    if why:
        pytest.skip(why)


@pytest.fixture(scope="module", params=["standin", "trained"])
def served(request: pytest.FixtureRequest, make_client: Callable[..., TestClient],
           wls: None) -> TestClient:
    """The stand-in model always; the trained one where models/ieee123 has it."""
    models = request.getfixturevalue("standin_models" if request.param == "standin"
                                     else "real_models")
    return make_client(models_dir=models)


def _calibrated(served: TestClient, body: dict[str, Any]) -> bool:
    """Whether the served model gives sigmas (the trained one; the stand-in has none)."""
    doc = served.post(URL, params={"method": "p2n2"}, json=body).json()
    return doc["voltages"][0]["sigma_vm_pu"] is not None


def _auto_method(served: TestClient, body: dict[str, Any]) -> str:
    """What auto answers an observable snapshot with: the combination where P2N2 has sigmas."""
    return "p2n2+wls" if _calibrated(served, body) else "wls"


def test_auto_on_an_observable_snapshot(served: TestClient,
                                        snapshot: Callable[..., dict[str, Any]]) -> None:
    body = snapshot("1", 4242)
    doc = served.post(URL, json=body).json()
    assert doc["method_used"] == _auto_method(served, body), doc["reason"]
    assert doc["observable"] is True
    assert doc["reason"].startswith("observable: WLS from P2N2's estimate converged")
    if doc["method_used"] == "p2n2+wls":
        assert "combined node by node by least variance" in doc["reason"]
        assert doc["warnings"] == []
    else:
        assert "no calibrated sigmas" in doc["reason"]
    assert doc["wls"]["converged"] and doc["wls"]["chi2_passed"]
    assert doc["model"]["arch"] == "p2n2"  # P2N2 gave the start
    assert all(v["sigma_vm_pu"] is not None for v in doc["voltages"])


def test_auto_falls_back_to_p2n2_when_unobservable(served: TestClient,
                                                   snapshot: Callable[..., dict[str, Any]]) -> None:
    doc = served.post(URL, json=snapshot("3", 4242)).json()
    assert doc["method_used"] == "p2n2"
    assert doc["observable"] is False
    assert doc["reason"].startswith("not observable: ") and "node(s)" in doc["reason"]
    assert "P2N2 answered" in doc["reason"]
    assert len(doc["voltages"]) == 247 and doc["wls"] is None


def test_wls_forced_on_unobservable_names_the_nodes(
        served: TestClient, snapshot: Callable[..., dict[str, Any]]) -> None:
    r = served.post(URL, params={"method": "wls"}, json=snapshot("3", 4242))
    assert r.status_code == 422
    err = r.json()["error"]
    assert err["code"] == "not_observable"
    assert err["details"] and all("." in node for node in err["details"])
    assert "not observable" in err["message"]


def test_wls_forced_answers_an_observable_snapshot(served: TestClient,
                                                   snapshot: Callable[..., dict[str, Any]]) -> None:
    doc = served.post(URL, params={"method": "wls"}, json=snapshot("1", 4242)).json()
    assert doc["method_used"] == "wls" and doc["reason"].startswith("WLS (requested)")


def test_auto_accepts_measurements_the_model_does_not_know(
        served: TestClient, snapshot: Callable[..., dict[str, Any]]) -> None:
    body = snapshot("3", 4242)
    body["measurements"].append({"id": "vm-48-a", "type": "voltage_magnitude", "bus": "48",
                                 "phase": "a", "vm_pu": 1.0, "sigma_vm_pu": 0.003})
    r = served.post(URL, json=body)
    assert r.status_code == 200, r.text
    assert r.json()["ignored"] == ["vm-48-a"]


def test_metrics_count_choices_and_fallbacks(served: TestClient,
                                             snapshot: Callable[..., dict[str, Any]]) -> None:
    method = _auto_method(served, snapshot("1", 4242))
    served.post(URL, json=snapshot("1", 4242))
    served.post(URL, json=snapshot("3", 4242))
    text = served.get("/metrics").text
    assert f'dsse_auto_choices_total{{feeder="ieee123",method="{method}"}}' in text
    assert 'dsse_auto_fallbacks_total{feeder="ieee123",reason="not_observable"}' in text
    assert 'dsse_unobservable_snapshots_total{feeder="ieee123"}' in text
    assert 'dsse_estimate_duration_seconds_count{feeder="ieee123",method="p2n2",status="ok"}' \
        in text
    assert 'route="/v1/feeders/{feeder}/estimate"' in text


def test_auto_batch_equals_single_calls(served: TestClient,
                                        snapshot: Callable[..., dict[str, Any]]) -> None:
    bodies = [snapshot("1", 4242), snapshot("3", 4242), snapshot("1", 9000, seed=2)]
    r = served.post(URL + "/batch", json={"snapshots": bodies})
    assert r.status_code == 200, r.text
    many = r.json()["estimates"]
    method = _auto_method(served, bodies[0])
    assert [e["method_used"] for e in many] == [method, "p2n2", method]
    for body, est in zip(bodies, many, strict=True):
        one = served.post(URL, json=body).json()
        one.pop("elapsed_ms")
        est.pop("elapsed_ms")
        assert est == one


def test_wls_batch_names_the_unobservable_snapshots(
        served: TestClient, snapshot: Callable[..., dict[str, Any]]) -> None:
    bodies = [snapshot("1", 4242), snapshot("3", 4242)]
    r = served.post(URL + "/batch?method=wls", json={"snapshots": bodies})
    assert r.status_code == 422
    err = r.json()["error"]
    assert err["code"] == "not_observable"
    assert err["details"] and all(d.startswith("snapshots[1]: ") for d in err["details"])


# --- the choice itself, on made-up outcomes -----------------------------------------------


def _est(feeder: Feeder, method: str, **kw: Any) -> Estimate:
    return Estimate(feeder=feeder, v_pu=np.ones(feeder.n_nodes, complex), method=method, **kw)


def _diag(converged: bool = True, passed: bool = True) -> WlsDiagnostics:
    return WlsDiagnostics(iterations=7, objective=120.0 if not passed else 30.0,
                          chi2_threshold=58.6, chi2_passed=passed, degrees_of_freedom=36,
                          largest_normalized_residual=9.0, largest_residual_id="load-S1a",
                          converged=converged, bad_data_removed=["load-S7a"])


def test_choice_chi2_failed(ieee123: Feeder) -> None:
    fast = _est(ieee123, "p2n2", model={"arch": "p2n2"})
    out = policy._choose(fast, _est(ieee123, "wls", wls=_diag(passed=False)))
    assert out is fast and out.observable is True
    assert out.reason.startswith("WLS chi-square test failed (J = 120 > 58.6)")
    assert out.wls is not None and out.wls.bad_data_removed == ["load-S7a"]
    assert policy.fallback_kind(out) == "chi2_failed"


def test_choice_not_converged(ieee123: Feeder) -> None:
    out = policy._choose(_est(ieee123, "p2n2"), ConvergenceError("30 iterations"))
    assert out.method == "p2n2"
    assert out.reason == "WLS did not converge (30 iterations); P2N2 answered"
    assert policy.fallback_kind(out) == "not_converged"
    out = policy._choose(_est(ieee123, "p2n2"), _est(ieee123, "wls", wls=_diag(converged=False)))
    assert out.method == "p2n2" and "did not converge" in out.reason


def test_choice_not_observable(ieee123: Feeder) -> None:
    out = policy._choose(_est(ieee123, "p2n2"), NotObservableError(["48.a", "48.b"]))
    assert out.observable is False
    assert out.reason == ("not observable: 2 node(s) (48.a, 48.b) cannot be estimated by WLS; "
                          "P2N2 answered")
    assert policy.fallback_kind(out) == "not_observable"


def test_choice_wls_when_p2n2_cannot(ieee123: Feeder) -> None:
    w = _est(ieee123, "wls", wls=_diag())
    out = policy._choose(DsseError("none of the inputs"), w)
    assert out is w and out.reason.startswith("P2N2 cannot answer (none of the inputs)")
    assert policy.fallback_kind(out) is None


def test_non_finite_answers_become_errors(ieee123: Feeder) -> None:
    e = _est(ieee123, "wls")
    e.v_pu[3] = np.nan
    (out,) = policy._timed([e], 0.0)
    assert isinstance(out, DsseError) and "non-finite" in str(out)


def test_unknown_method_is_refused(ieee123: Feeder) -> None:
    with pytest.raises(ValueError):
        policy.estimate(ieee123, None, [], "fastest")


def test_standin_models_fixture_is_used(standin_models: Path) -> None:
    assert (standin_models / "ieee123" / "p2n2.onnx").is_file()


def test_choice_when_wls_refuses_the_snapshot(ieee123: Feeder) -> None:
    from grid.errors import InvalidMeasurement

    out = policy._choose(_est(ieee123, "p2n2"), InvalidMeasurement(["vm-1-a: no such meter"]))
    assert out.method == "p2n2"
    assert out.reason == ("WLS cannot estimate this snapshot (vm-1-a: no such meter); "
                          "P2N2 answered")
    assert policy.fallback_kind(out) == "wls_error"


def _sig(feeder: Feeder, vm: float, s_vm: float, method: str, **kw: Any) -> Estimate:
    n = feeder.n_nodes
    return Estimate(feeder=feeder, v_pu=np.full(n, vm, complex), method=method,
                    sigma_vm_pu=np.full(n, s_vm), sigma_va_deg=np.full(n, 0.01), **kw)


def test_choice_combines_by_least_variance_for_correlated_errors(ieee123: Feeder) -> None:
    rho = policy.ERROR_CORRELATION
    fast = _sig(ieee123, 1.0, 1e-3, "p2n2", model={"arch": "p2n2"})
    out = policy._choose(fast, _sig(ieee123, 1.002, 1.2e-3, "wls", wls=_diag()))
    assert out.method == "p2n2+wls" and out.warnings == []
    wa = (1.44 - 1.2 * rho) / (1.0 + 1.44 - 2.4 * rho)
    assert np.allclose(out.vm_pu, 1.0 + (1 - wa) * 0.002)
    assert f"P2N2's weight: median {wa:.3f}" in out.reason
    assert out.wls is not None and out.model == {"arch": "p2n2"}
    # a WLS sigma ten times P2N2's adds nothing when their errors are correlated
    out = policy._choose(_sig(ieee123, 1.0, 1e-4, "p2n2"),
                         _sig(ieee123, 1.002, 1e-3, "wls", wls=_diag()))
    assert out.method == "p2n2+wls" and np.allclose(out.vm_pu, 1.0)
    assert np.allclose(out.sigma_vm_pu, 1e-4)


def test_choice_wls_when_the_estimates_disagree(ieee123: Feeder) -> None:
    fast = _sig(ieee123, 1.0, 1e-4, "p2n2")
    out = policy._choose(fast, _sig(ieee123, 1.01, 1e-3, "wls", wls=_diag()))
    assert out.method == "wls"
    (warn,) = out.warnings
    assert warn["code"] == "estimates_disagree" and warn["median_z"] > policy.DISAGREE_Z
    assert "disagrees with it by" in out.reason


def test_choice_wls_when_an_input_is_out_of_range(ieee123: Feeder) -> None:
    far = {"code": "input_out_of_range", "input": "pmu-149-va", "excess_sigmas": 20.0}
    fast = _sig(ieee123, 1.0, 0.05, "p2n2", warnings=[far])  # sigmas widened by the guard
    out = policy._choose(fast, _sig(ieee123, 1.08, 2e-3, "wls", wls=_diag(passed=False)))
    assert out.method == "wls"
    assert [w["code"] for w in out.warnings] == ["input_out_of_range", "wls_chi2_failed"]
    assert out.reason.startswith("1 input(s) outside P2N2's training range (first "
                                 "pmu-149-va, 20.0 training standard deviations out)")
    # barely out, its widened sigmas still far below WLS's: the combination answers
    near = dict(far, excess_sigmas=3.2)
    fast = _sig(ieee123, 1.0, 4e-4, "p2n2", warnings=[near])
    out = policy._choose(fast, _sig(ieee123, 1.0, 2e-3, "wls", wls=_diag()))
    assert out.method == "p2n2+wls" and out.warnings == [near]


def test_choice_chi2_failed_warns(ieee123: Feeder) -> None:
    fast = _sig(ieee123, 1.0, 1e-4, "p2n2")
    out = policy._choose(fast, _sig(ieee123, 1.0, 1e-3, "wls", wls=_diag(passed=False)))
    assert out is fast
    assert [w["code"] for w in out.warnings] == ["wls_chi2_failed"]
    assert out.warnings[0]["objective"] == 120.0


def test_choice_keeps_p2n2_where_wls_has_no_sigma(ieee123: Feeder) -> None:
    """A WLS sigma of zero is a missing figure, not certainty: those nodes keep P2N2's."""
    fast = _sig(ieee123, 1.0, 1e-3, "p2n2", model={"arch": "p2n2"})
    w = _sig(ieee123, 1.002, 1.2e-3, "wls", wls=_diag())
    missing = np.arange(ieee123.n_nodes) % 3 == 0
    w.sigma_vm_pu[missing] = 0.0  # type: ignore[index]
    w.sigma_va_deg[missing] = 0.0  # type: ignore[index]
    out = policy._choose(fast, w)
    assert out.method == "p2n2+wls"
    assert np.allclose(out.vm_pu[missing], 1.0)
    assert np.allclose(out.sigma_vm_pu[missing], 1e-3)  # type: ignore[index]
    rho = policy.ERROR_CORRELATION
    wa = (1.44 - 1.2 * rho) / (1.0 + 1.44 - 2.4 * rho)
    assert np.allclose(out.vm_pu[~missing], 1.0 + (1 - wa) * 0.002)
    assert np.all(out.sigma_vm_pu > 0)  # type: ignore[operator]
    assert f"P2N2's weight: median {wa:.3f}" in out.reason
    assert f"{int(missing.sum())} node(s) without a WLS sigma keep P2N2's answer" in out.reason


def test_choice_wls_for_a_state_never_trained_on(ieee123: Feeder) -> None:
    """A switch state (a network configuration) P2N2 never saw: WLS carries the answer,
    even where P2N2's widened sigmas would still outweigh it."""
    state = {"code": "input_out_of_range", "input": "sw-Sw7", "excess_sigmas": 1.0,
             "state": True}
    fast = _sig(ieee123, 1.0, 2e-4, "p2n2", warnings=[state])
    out = policy._choose(fast, _sig(ieee123, 1.001, 2e-3, "wls", wls=_diag()))
    assert out.method == "wls" and out.warnings == [state]
    assert out.reason.startswith("state(s) never seen in P2N2's training (sw-Sw7)")
    # not observable (the open switch islands part of the feeder): P2N2, saying so
    fast = _sig(ieee123, 1.0, 2e-4, "p2n2", warnings=[dict(state)])
    out = policy._choose(fast, NotObservableError(["300_open.a"]))
    assert out.method == "p2n2" and out.warnings[0]["state"] is True
    assert "never seen in training: sw-Sw7" in out.reason
