"""The columnar batch: layout once, numbers as rows; answered as single calls would be."""

from __future__ import annotations

import json
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient

from dsse.bench_http import columnar
from grid.measurements import CHANNELS
from tests.service.test_api_errors import assert_error, find

URL = "/v1/feeders/ieee123/estimate"
BATCH = URL + "/batch"
JSON = {"content-type": "application/json"}


@pytest.fixture
def snaps(snapshot: Callable[..., dict[str, Any]]) -> list[dict[str, Any]]:
    return [snapshot("1", 4242, seed=s) for s in range(3)]


def without_sigmas(snap: dict[str, Any]) -> dict[str, Any]:
    """The snapshot with every channel sigma left out (defaults from the scenario)."""
    out = json.loads(json.dumps(snap))
    for m in out["measurements"]:
        for c in CHANNELS[m["type"]]:
            m.pop(f"sigma_{c}", None)
    return out


def assert_rows_equal_singles(client: TestClient, snaps: list[dict[str, Any]],
                              doc: dict[str, Any], method: str) -> None:
    assert len(doc["vm_pu"]) == len(snaps)
    assert [(n["bus"], n["phase"]) for n in doc["nodes"]] == [
        (v["bus"], v["phase"]) for v in client.post(URL, params={"method": method},
                                                    json=snaps[0]).json()["voltages"]]
    for k, snap in enumerate(snaps):
        r = client.post(URL, params={"method": method}, json=snap)
        assert r.status_code == 200, r.text
        one = r.json()
        for key in ("method_used", "observable", "reason", "wls", "model", "imputed",
                    "ignored"):
            assert doc[key][k] == one[key], key
        for key in ("vm_pu", "va_deg", "sigma_vm_pu", "sigma_va_deg"):
            row = doc[key][k]
            single = [v[key] for v in one["voltages"]]
            if row is None:
                assert all(x is None for x in single), key
                continue
            assert row == single, key


@pytest.mark.parametrize("method", ["p2n2", "auto", "wls"])
def test_columnar_batch_equals_single_calls(client: TestClient, snaps: list[dict[str, Any]],
                                            method: str) -> None:
    r = client.post(BATCH, json=columnar(snaps, method))
    assert r.status_code == 200, r.text
    doc = r.json()
    assert doc["feeder"] == "ieee123" and doc["elapsed_ms"] > 0
    assert_rows_equal_singles(client, snaps, doc, method)


def test_default_sigmas_are_those_of_a_snapshot_without_them(
        client: TestClient, snaps: list[dict[str, Any]]) -> None:
    bare = [without_sigmas(s) for s in snaps]
    body = columnar(bare, "auto", with_sigmas=False)
    r = client.post(BATCH, json=body)
    assert r.status_code == 200, r.text
    assert_rows_equal_singles(client, bare, r.json(), "auto")


def test_sigmas_in_the_layout_hold_for_every_row(client: TestClient,
                                                 snaps: list[dict[str, Any]]) -> None:
    body = columnar(snaps, "wls")
    del body["sigmas"]
    fixed = {"sigma_vm_pu": 0.003, "sigma_va_deg": 0.2}
    for d in body["layout"]:
        if d["type"] == "voltage_phasor":
            d.update(fixed)
    rows = [json.loads(json.dumps(s)) for s in snaps]
    for s in rows:
        for m in s["measurements"]:
            if m["type"] != "voltage_phasor":
                for c in CHANNELS[m["type"]]:
                    m.pop(f"sigma_{c}", None)
            else:
                m.update(fixed)
    r = client.post(BATCH, json=body)
    assert r.status_code == 200, r.text
    assert_rows_equal_singles(client, rows, r.json(), "wls")


def test_query_method_and_classic_batches_still_work(client: TestClient,
                                                     snaps: list[dict[str, Any]]) -> None:
    r = client.post(BATCH, params={"method": "p2n2"}, json=columnar(snaps))
    assert r.status_code == 200 and set(r.json()["method_used"]) == {"p2n2"}
    r = client.post(BATCH, json={"snapshots": snaps, "method": "p2n2"})
    assert r.status_code == 200, r.text
    doc = r.json()
    assert len(doc["estimates"]) == 3 and doc["estimates"][0]["method_used"] == "p2n2"
    assert_error(client.post(BATCH, params={"method": "wls"}, json=columnar(snaps, "p2n2")),
                 422, "invalid_request", "'p2n2' in the body but 'wls' in the query")


def bad(body: dict[str, Any], **change: Any) -> dict[str, Any]:
    out = json.loads(json.dumps(body))
    out.update(change)
    return out


def test_wrong_row_lengths_are_422(client: TestClient, snaps: list[dict[str, Any]]) -> None:
    body = columnar(snaps, "p2n2")
    short = bad(body)
    short["values"][1] = short["values"][1][:-1]
    err = assert_error(client.post(BATCH, json=short), 422, "invalid_measurement", "values[1]",
                       f"{len(body['values'][0])} numbers")
    assert len(err["details"]) == 1
    assert_error(client.post(BATCH, json=bad(body, values=[5.0], sigmas=None)), 422,
                 "invalid_measurement", "values[0]")
    sig = bad(body)
    sig["sigmas"] = sig["sigmas"][:2]
    assert_error(client.post(BATCH, json=sig), 422, "invalid_measurement", "'sigmas' has 2 rows")


@pytest.mark.parametrize("literal", ["NaN", "Infinity", "-Infinity", "1e999"])
def test_non_finite_values_are_422(client: TestClient, snaps: list[dict[str, Any]],
                                   literal: str) -> None:
    body = columnar(snaps, "p2n2")
    body["values"][2][5] = 123.25
    text = json.dumps(body).replace("123.25", literal, 1)
    assert_error(client.post(BATCH, content=text.encode(), headers=JSON), 422)


def test_bad_numbers_name_row_and_measurement(client: TestClient,
                                              snaps: list[dict[str, Any]]) -> None:
    body = columnar(snaps, "p2n2")
    ids = [d["id"] for d in body["layout"]]
    first_vm = next(k for k, d in enumerate(body["layout"]) if d["type"] == "voltage_phasor")
    neg = bad(body)
    neg["values"][1][0] = -1.0  # the first channel: a PMU voltage magnitude
    assert_error(client.post(BATCH, json=neg), 422, "invalid_measurement", "values[1]",
                 repr(ids[first_vm]), "must not be negative")
    text = bad(body)
    text["values"][2][3] = "12"
    assert_error(client.post(BATCH, json=text), 422, "invalid_measurement", "values[2]",
                 "must be a finite number, got '12'")
    flag = bad(body)
    flag["values"][0][3] = True
    assert_error(client.post(BATCH, json=flag), 422, "invalid_measurement", "values[0]",
                 "got True")
    off = bad(body)
    off["sigmas"][1][0] = False
    assert_error(client.post(BATCH, json=off), 422, "invalid_measurement", "sigmas[1]",
                 "got False")
    whole = bad(body)
    whole["values"][0] = [int(v) for v in whole["values"][0]]  # integers are numbers
    assert client.post(BATCH, json=whole).status_code == 200
    zero = bad(body)
    zero["sigmas"][2][1] = 0.0
    assert_error(client.post(BATCH, json=zero), 422, "invalid_measurement", "sigmas[2]",
                 "must be positive")
    many = bad(body)
    many["values"] = [[-1.0] * len(r) for r in many["values"]]
    err = assert_error(client.post(BATCH, json=many), 422, "invalid_measurement")
    assert len(err["details"]) == 21 and err["details"][-1].startswith("... and ")


def test_bad_layouts_name_the_measurement(client: TestClient,
                                          snaps: list[dict[str, Any]]) -> None:
    body = columnar(snaps, "p2n2")
    unknown = bad(body)
    unknown["layout"][0]["id"] = "pmu-999-va"
    assert_error(client.post(BATCH, json=unknown), 422, "invalid_measurement",
                 "'pmu-999-va': not an input of the P2N2 model")
    place = bad(body)
    find({"measurements": place["layout"]}, "pmu-149-va")["bus"] = "9999"
    err = assert_error(client.post(BATCH, json=place), 422, "invalid_measurement",
                       "measurement 'pmu-149-va': unknown bus '9999'")
    assert len(err["details"]) == 1
    dup = bad(body)
    dup["layout"][1]["id"] = dup["layout"][0]["id"]
    assert_error(client.post(BATCH, json=dup), 422, "invalid_measurement", "duplicate id")
    valued = bad(body)
    valued["layout"][0]["vm_pu"] = 1.0
    assert_error(client.post(BATCH, json=valued), 422, "invalid_measurement",
                 "'vm_pu' belong in 'values'")
    both = bad(body)
    both["layout"][0]["sigma_vm_pu"] = 0.003
    assert_error(client.post(BATCH, json=both), 422, "invalid_measurement",
                 "given both in the layout and in 'sigmas'")
    typed = bad(body)
    typed["layout"][0]["type"] = "voltage"
    assert_error(client.post(BATCH, json=typed), 422, "invalid_measurement", "unknown type")
    assert_error(client.post(BATCH, json=bad(body, layout=[1, "x"])), 422,
                 "invalid_measurement", "layout[0] is not an object")


@pytest.mark.parametrize("change", [{"layout": []}, {"layout": {}}, {"values": []},
                                    {"values": 3}, {"sigmas": {}}, {"method": "fast"},
                                    {"extra": 1}])
def test_malformed_columnar_bodies_are_422(client: TestClient, snaps: list[dict[str, Any]],
                                           change: dict[str, Any]) -> None:
    assert_error(client.post(BATCH, json=bad(columnar(snaps, "p2n2"), **change)), 422,
                 "invalid_request")


def test_too_many_rows_is_422(make_client: Callable[..., TestClient], standin_models: Any,
                              snaps: list[dict[str, Any]]) -> None:
    c = make_client(models_dir=standin_models, max_batch=2)
    assert_error(c.post(BATCH, json=columnar(snaps, "p2n2")), 422, "too_many_snapshots")


def test_unobservable_rows_are_named(client: TestClient,
                                     snapshot: Callable[..., dict[str, Any]]) -> None:
    rows = [snapshot("3", 30000, seed=s) for s in range(2)]
    err = assert_error(client.post(BATCH, json=columnar(rows, "wls")), 422, "not_observable")
    assert {d.split(":")[0] for d in err["details"]} == {"values[0]", "values[1]"}
    r = client.post(BATCH, json=columnar(rows, "auto"))
    assert r.status_code == 200, r.text
    assert r.json()["observable"] == [False, False]


_LAYOUT = '[{"id":"pmu-149-va","type":"voltage_phasor","bus":"149","phase":"a"}]'


def _body(rest: str) -> bytes:
    """A columnar body of the one-measurement layout and ``rest``."""
    return ('{"layout":' + _LAYOUT + "," + rest + "}").encode()


@pytest.mark.parametrize("raw", [
    b"not json",
    b'[{"layout": []}]',
    b'{"values": [[1.0, 2.0]]}',  # no layout: a list of snapshot objects, or wrong
    b'{"snapshots": [{"measurements": [], "layout": [[1.0]]}]}',  # snapshot objects
    _body('"values":[[1.0,2.0]],"values":[[3.0,4.0]]'),
    _body('"values":[[1.0,"2"]]'),
    _body('"values":[[1.0,true]]'),
    _body('"values":[[1.0,null]]'),
    _body('"values":[[1.0,1e999]]'),
    _body('"values":[[1.0,123456789012345678901234567890]]'),
    _body('"values":[[1.0,2.0],[3.0]]'),
    _body('"values":[[1.0,[2.0]]]'),
    _body('"values":[[1.0,{"v":2.0}]]'),
    _body('"values":[1.0,2.0]'),
    _body('"values":[]'),
    _body('"values":3'),
    _body('"values":[[1.0,2.0]],"sigmas":{}'),
    _body('"values":[[1.0,2.0]],"sigmas":[[0.1,"x"]]'),
])
def test_anything_but_plain_rows_of_numbers_is_decoded_as_usual(raw: bytes) -> None:
    from service.columnar import decode_columnar

    assert decode_columnar(raw) is None


def test_rows_of_numbers_decode_to_the_numbers_orjson_reads(
        snaps: list[dict[str, Any]]) -> None:
    import json

    import orjson

    from service.columnar import decode_columnar

    doc = columnar(snaps, "p2n2")
    doc["values"][0][0] = 1  # an integer among them, as JSON allows
    raw = json.dumps(doc).encode()
    fast = decode_columnar(raw)
    slow = orjson.loads(raw)
    assert fast is not None and set(fast) == set(slow)
    for key in ("values", "sigmas"):
        assert fast[key].dtype == np.float64
        assert np.array_equal(fast[key], np.array(slow[key], dtype=float))
    assert fast["layout"] == slow["layout"] and fast["method"] == "p2n2"


def test_a_decoded_matrix_of_the_wrong_width_is_named_row_by_row(
        client: TestClient, snaps: list[dict[str, Any]]) -> None:
    doc = columnar(snaps[:2], "p2n2")
    doc["values"] = [row[:-1] for row in doc["values"]]
    r = client.post(BATCH, json=doc)
    assert r.status_code == 422
    details = r.json()["error"]["details"]
    assert len(details) == 2 and all("must be a list of" in d for d in details)
    assert details[0].startswith("values[0]") and details[1].startswith("values[1]")


def test_escaped_strings_and_brackets_in_the_layout_keep_the_count_right(
        snaps: list[dict[str, Any]]) -> None:
    import json

    from service.columnar import decode_columnar

    doc = columnar(snaps[:2], "p2n2")
    doc["layout"][0]["id"] = "odd [id], with [brackets]"
    assert decode_columnar(json.dumps(doc).encode()) is not None
    doc["values"][1][3] = [doc["values"][1][3]]  # one number nested: not a row of numbers
    assert decode_columnar(json.dumps(doc).encode()) is None
    doc["values"][1][3] = doc["values"][1][3][0]
    doc["layout"][0]["id"] = 'with a \\"quote'
    assert decode_columnar(json.dumps(doc).encode()) is None  # escaped: decoded as usual
