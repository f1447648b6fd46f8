"""Every bad input gets a 4xx with the one error schema, never a 500."""

from __future__ import annotations

import json
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient

URL = "/v1/feeders/ieee123/estimate"
BATCH = URL + "/batch"
JSON = {"content-type": "application/json"}


def assert_error(r: Any, status: int, code: str | None = None, *needles: str) -> dict[str, Any]:
    assert r.status_code == status, r.text
    doc = r.json()
    assert set(doc) == {"error"}
    err = doc["error"]
    assert set(err) == {"code", "message", "details"}
    assert isinstance(err["message"], str) and err["message"]
    assert isinstance(err["details"], list) and all(isinstance(d, str) for d in err["details"])
    if code is not None:
        assert err["code"] == code, err
    text = err["message"] + "\n" + "\n".join(err["details"])
    for n in needles:
        assert n in text, (n, text)
    return err


@pytest.fixture
def snap(snapshot: Callable[..., dict[str, Any]]) -> dict[str, Any]:
    return snapshot("1", 4242)


def find(snap: dict[str, Any], mid: str) -> dict[str, Any]:
    return next(m for m in snap["measurements"] if m["id"] == mid)


def test_good_snapshot_p2n2(client: TestClient, snap: dict[str, Any]) -> None:
    r = client.post(URL, params={"method": "p2n2"}, json=snap)
    assert r.status_code == 200, r.text
    doc = r.json()
    assert doc["method_used"] == "p2n2" and doc["observable"] is None
    assert len(doc["voltages"]) == 247
    assert doc["model"]["arch"] == "p2n2" and len(doc["model"]["sha256"]) == 64
    assert doc["imputed"] == [] and doc["ignored"] == []
    assert doc["elapsed_ms"] > 0


def test_missing_inputs_are_imputed(client: TestClient, snap: dict[str, Any]) -> None:
    snap["measurements"] = [m for m in snap["measurements"] if m["id"] != "load-S1a"]
    r = client.post(URL, params={"method": "p2n2"}, json=snap)
    assert r.status_code == 200, r.text
    assert r.json()["imputed"] == ["load-S1a"]


@pytest.mark.parametrize("body", [b"{", b"not json", b'{"measurements": [}', b"\xff\xfe",
                                  b"[" * 100000])
def test_unparsable_json_is_400(client: TestClient, body: bytes) -> None:
    assert_error(client.post(URL, content=body, headers=JSON), 400, "invalid_json")


def test_empty_body_is_400(client: TestClient) -> None:
    assert_error(client.post(URL, content=b"", headers=JSON), 400, "invalid_json")


@pytest.mark.parametrize("literal", ["NaN", "Infinity", "-Infinity", "1e999"])
def test_non_finite_numbers_are_422(client: TestClient, snap: dict[str, Any], literal: str) -> None:
    text = json.dumps(snap).replace('"vm_pu": ' + json.dumps(find(snap, "pmu-149-va")["vm_pu"]),
                                    '"vm_pu": ' + literal, 1)
    assert literal in text
    r = client.post(URL, content=text.encode(), headers=JSON)
    assert r.status_code == 422, r.text
    assert_error(r, 422)


def test_non_finite_inside_other_fields_is_422(client: TestClient) -> None:
    assert_error(client.post(URL, content=b'{"measurements": [], "index": NaN}', headers=JSON),
                 422, "non_finite_number")


def test_huge_integer_is_refused_not_crashing(client: TestClient, snap: dict[str, Any]) -> None:
    m = find(snap, "load-S1a")
    text = json.dumps(snap).replace(json.dumps(m["p_kw"]), "1" + "0" * 400, 1)
    assert_error(client.post(URL, content=text.encode(), headers=JSON), 422)


def test_negative_magnitude_is_422(client: TestClient, snap: dict[str, Any]) -> None:
    find(snap, "pmu-60-vb")["vm_pu"] = -1.0
    find(snap, "pmu-149-L115-ia")["i_a"] = -5.0
    err = assert_error(client.post(URL, json=snap), 422, "invalid_measurement",
                       "pmu-60-vb", "pmu-149-L115-ia", "must not be negative")
    assert len(err["details"]) == 2


def test_non_positive_sigma_is_422(client: TestClient, snap: dict[str, Any]) -> None:
    find(snap, "load-S1a")["sigma_p_kw"] = 0.0
    assert_error(client.post(URL, json=snap), 422, "invalid_measurement", "sigma_p_kw")


def test_unknown_feeder_is_404(client: TestClient, snap: dict[str, Any]) -> None:
    assert_error(client.post("/v1/feeders/ieee13/estimate", json=snap), 404, "feeder_not_found",
                 "ieee13", "ieee123")
    assert_error(client.get("/v1/feeders/ieee13"), 404, "feeder_not_found")


def test_unknown_places_are_422_naming_each(client: TestClient, snap: dict[str, Any]) -> None:
    find(snap, "pmu-149-va")["bus"] = "9999"
    find(snap, "pmu-60-vb")["phase"] = "x"
    find(snap, "load-S1a")["load"] = "S1z"
    find(snap, "pmu-149-L115-ia")["element"] = "Line.nope"
    find(snap, "zi-3")["bus"] = "1"  # bus 1 has a load
    err = assert_error(client.post(URL, json=snap), 422, "invalid_measurement",
                       "unknown bus '9999'", "phase must be one of a, b, c", "unknown load 'S1z'",
                       "unknown element 'Line.nope'", "has a load")
    assert len(err["details"]) == 5


def test_phase_the_bus_lacks_is_422(client: TestClient, snap: dict[str, Any]) -> None:
    m = find(snap, "pmu-149-va")
    m["bus"], m["phase"] = "2", "a"  # bus 2 is phase b only
    assert_error(client.post(URL, json=snap), 422, "invalid_measurement", "has no phase 'a'")


def test_unknown_type_and_missing_values_are_422(client: TestClient, snap: dict[str, Any]) -> None:
    find(snap, "pmu-149-va")["type"] = "voltage"
    del find(snap, "load-S1a")["p_kw"]
    find(snap, "load-S2b")["q_kvar"] = "12"
    assert_error(client.post(URL, json=snap), 422, "invalid_measurement", "unknown type",
                 "missing 'p_kw'", "'q_kvar' must be a finite number")


def test_duplicate_ids_are_422(client: TestClient, snap: dict[str, Any]) -> None:
    snap["measurements"].append(dict(find(snap, "load-S1a")))
    assert_error(client.post(URL, json=snap), 422, "invalid_measurement", "duplicate id")


def test_empty_and_malformed_snapshots_are_422(client: TestClient) -> None:
    assert_error(client.post(URL, json={"measurements": []}), 422, "invalid_measurement")
    assert_error(client.post(URL, json={"measurements": {}}), 422, "invalid_measurement")
    assert_error(client.post(URL, json=[1, 2]), 422, "invalid_measurement")
    assert_error(client.post(URL, json={"measurements": [1, "x", None]}), 422,
                 "invalid_measurement", "is not an object")


def test_unknown_top_level_field_is_422(client: TestClient, snap: dict[str, Any]) -> None:
    snap["methdo"] = "wls"
    assert_error(client.post(URL, json=snap), 422, "invalid_measurement", "unknown field 'methdo'")


def test_snapshot_for_another_feeder_is_422(client: TestClient, snap: dict[str, Any]) -> None:
    snap["feeder"] = "ieee13"
    assert_error(client.post(URL, json=snap), 422, None, "for feeder 'ieee13'")


def test_bad_method_is_422(client: TestClient, snap: dict[str, Any]) -> None:
    assert_error(client.post(URL, params={"method": "fast"}, json=snap), 422, "invalid_request",
                 "method")
    snap["method"] = "fast"
    assert_error(client.post(URL, json=snap), 422, None, "method must be one of")
    snap["method"] = "wls"
    assert_error(client.post(URL, params={"method": "p2n2"}, json=snap), 422, "invalid_request",
                 "'wls' in the body but 'p2n2' in the query")


def test_measurement_the_model_does_not_know(client: TestClient, snap: dict[str, Any]) -> None:
    snap["measurements"].append({"id": "vm-1-a", "type": "voltage_magnitude", "bus": "1",
                                 "phase": "a", "vm_pu": 1.0, "sigma_vm_pu": 0.003})
    # p2n2 refuses it (the network cannot use it; dropping it silently would hide that)
    assert_error(client.post(URL, params={"method": "p2n2"}, json=snap), 422,
                 "invalid_measurement", "'vm-1-a': not an input of the P2N2 model")


def test_measurement_reusing_a_model_id_elsewhere_is_422(client: TestClient,
                                                         snap: dict[str, Any]) -> None:
    m = find(snap, "load-S1a")
    m["load"] = "S2b"
    snap["measurements"] = [x for x in snap["measurements"] if x["id"] != "load-S2b"]
    for method in ("p2n2", "auto"):
        assert_error(client.post(URL, params={"method": method}, json=snap), 422,
                     "invalid_measurement", "'load-S1a'", "load S2b", "load S1a")


def test_no_model_input_at_all_is_422_for_p2n2(client: TestClient) -> None:
    body = {"measurements": [{"id": "zi-3", "type": "zero_injection", "bus": "3"}]}
    assert_error(client.post(URL, params={"method": "p2n2"}, json=body), 422,
                 "invalid_measurement", "none of the P2N2 model's inputs")


def test_value_beyond_float32_is_422_for_p2n2(client: TestClient, snap: dict[str, Any]) -> None:
    find(snap, "load-S1a")["p_kw"] = 1e300
    assert_error(client.post(URL, params={"method": "p2n2"}, json=snap), 422,
                 "invalid_measurement", "'load-S1a'", "too large")


def test_too_many_measurements_is_422(client: TestClient, snap: dict[str, Any]) -> None:
    extra = [dict(m, id=f"{m['id']}-copy{k}") for k in range(3) for m in snap["measurements"]]
    snap["measurements"] += extra  # 584 > the client's limit of 500
    assert_error(client.post(URL, json=snap), 422, "invalid_measurement", "too many measurements")


@pytest.fixture
def small_client(make_client: Callable[..., TestClient], standin_models: Path) -> TestClient:
    return make_client(models_dir=standin_models, max_body_bytes=10_000, max_batch=2)


def test_body_over_the_limit_is_413(small_client: TestClient, snap: dict[str, Any]) -> None:
    body = json.dumps(snap).encode()
    assert len(body) > 10_000
    assert_error(small_client.post(URL, content=body, headers=JSON), 413, "body_too_large")


def test_streamed_body_over_the_limit_is_413(small_client: TestClient,
                                             snap: dict[str, Any]) -> None:
    body = json.dumps(snap).encode()

    def chunks() -> Iterator[bytes]:  # chunked transfer: no Content-Length to trust
        for i in range(0, len(body), 1000):
            yield body[i:i + 1000]

    r = small_client.post(URL, content=chunks(), headers=JSON)
    assert "content-length" not in r.request.headers
    assert_error(r, 413, "body_too_large")


def test_lying_content_length_is_refused(small_client: TestClient) -> None:
    r = small_client.post(URL, content=b"{}", headers={**JSON, "content-length": "abc"})
    assert r.status_code in (400, 422)


def test_too_many_snapshots_is_422(small_client: TestClient) -> None:
    body = {"snapshots": [{"measurements": [{"id": "zi-3", "type": "zero_injection",
                                             "bus": "3"}]}] * 3}
    assert_error(small_client.post(BATCH, json=body), 422, "too_many_snapshots")


@pytest.mark.parametrize("ctype", [None, "text/plain", "application/x-www-form-urlencoded",
                                   "multipart/form-data; boundary=x"])
def test_wrong_content_type_is_415(client: TestClient, snap: dict[str, Any],
                                   ctype: str | None) -> None:
    headers = {"content-type": ctype} if ctype else {}
    r = client.post(URL, content=json.dumps(snap).encode(), headers=headers)
    assert_error(r, 415, "unsupported_media_type", "application/json")


def test_json_with_charset_is_fine(client: TestClient, snap: dict[str, Any]) -> None:
    r = client.post(URL, params={"method": "p2n2"}, content=json.dumps(snap).encode(),
                    headers={"content-type": "application/json; charset=utf-8"})
    assert r.status_code == 200, r.text


def test_batch_errors_name_each_snapshot(client: TestClient, snap: dict[str, Any]) -> None:
    bad = json.loads(json.dumps(snap))
    find(bad, "pmu-60-vb")["vm_pu"] = -1
    body = {"snapshots": [snap, bad, {"measurements": []}], "method": "p2n2"}
    err = assert_error(client.post(BATCH, json=body), 422, "invalid_measurement")
    assert any(d.startswith("snapshots[1]: ") and "pmu-60-vb" in d for d in err["details"])
    assert any(d.startswith("snapshots[2]: ") for d in err["details"])
    assert not any(d.startswith("snapshots[0]") for d in err["details"])


@pytest.mark.parametrize("body", [{}, {"snapshots": []}, {"snapshots": {}}, [],
                                  {"snapshots": [{"measurements": []}], "x": 1},
                                  {"snapshots": [{"measurements": []}], "method": "fast"}])
def test_malformed_batches_are_422(client: TestClient, body: Any) -> None:
    assert_error(client.post(BATCH, json=body), 422)


def test_unknown_route_and_verb_use_the_error_schema(client: TestClient) -> None:
    assert_error(client.get("/v2/nothing"), 404, "not_found")
    assert_error(client.get(URL), 405, "method_not_allowed")
    assert_error(client.delete("/v1/feeders"), 405)


def test_p2n2_on_a_feeder_without_model_is_422(make_client: Callable[..., TestClient],
                                               tmp_path: Path, snap: dict[str, Any]) -> None:
    import shutil

    from tests.conftest import MODEL_DIR

    (tmp_path / "ieee123").mkdir()
    shutil.copy(MODEL_DIR / "feeder.json", tmp_path / "ieee123")
    c = make_client(models_dir=tmp_path)
    assert c.get("/v1/feeders/ieee123").json()["methods"] == ["auto", "wls"]
    assert_error(c.post(URL, params={"method": "p2n2"}, json=snap), 422, "method_unavailable")


def test_snapshot_with_truth_and_metadata_is_accepted(client: TestClient,
                                                      snap: dict[str, Any]) -> None:
    snap["truth"] = {"voltages": []}  # what dsse snapshot --with-truth adds; ignored
    assert {"feeder", "scenario", "index"} <= set(snap)
    r = client.post(URL, params={"method": "p2n2"}, json=snap)
    assert r.status_code == 200, r.text


def test_parameters_are_checked_as_declared(client: TestClient, snap: dict[str, Any]) -> None:
    """The estimate routes check their parameters themselves; as FastAPI does elsewhere."""
    long = "f" * 201
    a = assert_error(client.get(f"/v1/feeders/{long}"), 422, "invalid_request")
    for path in (f"/v1/feeders/{long}/estimate", f"/v1/feeders/{long}/estimate/batch"):
        b = assert_error(client.post(path, json=snap), 422, "invalid_request")
        assert (b["message"], b["details"]) == (a["message"], a["details"])
    fastapi_says = assert_error(client.post(URL, params={"method": "fast"}, json=snap), 422)
    assert fastapi_says["details"] == ["query.method: Input should be 'auto', 'p2n2' or 'wls'"]
    r = client.post(URL, params=[("method", "wls"), ("method", "p2n2")], json=snap)
    assert r.status_code == 200 and r.json()["method_used"] == "p2n2"  # the last one


def test_request_only_routes_take_the_request_alone() -> None:
    from fastapi import APIRouter

    from service.routers.common import RequestOnlyRoute

    router = APIRouter(route_class=RequestOnlyRoute)

    async def endpoint(request: Any, feeder: str) -> Any:  # pragma: no cover
        return None

    with pytest.raises(TypeError, match="RequestOnlyRoute endpoint"):
        router.post("/x/{feeder}")(endpoint)
