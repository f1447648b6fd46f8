"""The operator's page without a browser: its routes, its drawing of a feeder, the store
of latest estimates."""

from __future__ import annotations

import copy
import json
import re
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient

from grid.feeder import Feeder
from service.latest import LatestEstimates
from service.settings import Settings
from service.ui.layout import branch_lengths_km, build_view, feeder_view
from tests.conftest import MODEL_DIR, ROOT
from tests.service.ui_feeders import synthetic_estimate, synthetic_feeder

SNAPSHOT = ROOT / "examples" / "snapshot-scenario1.json"
JSON = {"Content-Type": "application/json"}


@pytest.fixture(scope="module")
def doc() -> dict[str, Any]:
    return json.loads((MODEL_DIR / "feeder.json").read_text())


# ---- the drawing --------------------------------------------------------------------------


def test_ieee123_is_drawn_at_its_bus_coordinates(doc: dict[str, Any]) -> None:
    view = build_view(doc)
    assert view["buses"] == [b["name"] for b in doc["buses"]]
    assert view["placed"] == "coordinates"
    assert view["x"] == [b["x"] for b in doc["buses"]]
    assert view["y"] == [b["y"] for b in doc["buses"]]
    pairs = {frozenset((b["bus1"], b["bus2"])) for b in doc["branches"]}
    assert len(view["edges"]) == len(pairs)
    assert {frozenset((view["buses"][i], view["buses"][j])) for i, j, _ in view["edges"]} == pairs
    assert [view["buses"][i] for i in view["pmus"]] == ["149", "60"]
    assert {c["bus"] for c in view["capacitors"]} == {"83", "88", "90", "92"}
    assert view["regulators"] == [] and view["open_switches"] == []


def test_distances_are_the_line_lengths_of_the_opendss_source(doc: dict[str, Any]) -> None:
    # lines.dss: L115 149-1 0.4 kft, L1 1-2 0.175 kft
    lengths = branch_lengths_km(doc)
    assert lengths["line.l115"] == pytest.approx(0.4 * 0.3048)
    view = build_view(doc)
    assert view["distance_unit"] == "km"
    at = dict(zip(view["buses"], view["distance"], strict=True))
    assert at["149"] == 0.0
    assert at["1"] == pytest.approx(0.4 * 0.3048)
    assert at["2"] == pytest.approx((0.4 + 0.175) * 0.3048)
    assert view["buses"][view["parent"][view["buses"].index("2")]] == "1"
    assert all(d is not None for d in view["distance"])


def test_a_line_of_unknown_length_makes_the_distance_hops(doc: dict[str, Any]) -> None:
    d = copy.deepcopy(doc)
    files = d["opendss"]["files"]
    files["lines.dss"] = re.sub(r"(New Line\.L1 [^\n]*?) units=kft", r"\1", files["lines.dss"])
    assert branch_lengths_km(d)["line.l1"] is None
    view = build_view(d)
    assert view["distance_unit"] == "hops"
    at = dict(zip(view["buses"], view["distance"], strict=True))
    assert (at["149"], at["1"], at["2"]) == (0, 1, 2)


def test_length_km_of_a_branch_comes_first(doc: dict[str, Any]) -> None:
    d = copy.deepcopy(doc)
    for br in d["branches"]:
        br["length_km"] = 1.0
    view = build_view(d)
    at = dict(zip(view["buses"], view["distance"], strict=True))
    assert at["2"] == pytest.approx(2.0)


def test_the_second_format_s_marks_are_drawn(doc: dict[str, Any]) -> None:
    d = copy.deepcopy(doc)
    d["regulators"] = [{"name": "RegControl.creg1a", "transformer": "reg1a", "winding": 2,
                        "bus": "150r", "bus1": "150", "bus2": "150r"},
                       {"name": "RegControl.creg2a", "transformer": "reg2a", "winding": 2,
                        "bus": "9", "bus1": "9", "bus2": "9r"}]
    d["capacitors"] = [{"name": "Capacitor.c83", "bus": "83", "nodes": [], "kvar": 600.0,
                        "controlled": False}]
    d["switches"] = [{"name": "Line.sw7", "bus1": "54", "bus2": "94", "normally_open": True},
                     {"name": "Line.sw1", "bus1": "13", "bus2": "152", "normally_open": False}]
    d["branches"].append({**d["branches"][0], "name": "Transformer.t1", "kind": "transformer",
                          "bus1": "61", "bus2": "610", "bus3": "62"})
    view = build_view(d)
    assert view["regulators"] == [{"name": "RegControl.creg2a", "bus": "9"}]  # 150r: no bus
    assert view["capacitors"] == [{"name": "Capacitor.c83", "bus": "83"}]
    assert view["open_switches"] == [{"name": "Line.sw7", "bus1": "54", "bus2": "94"}]
    edges = {frozenset((view["buses"][i], view["buses"][j])): k for i, j, k in view["edges"]}
    assert edges[frozenset(("61", "62"))] == "transformer"  # its third winding


def test_buses_without_coordinates_are_placed() -> None:
    for coordinates, placed in (("some", "mixed"), ("none", "computed")):
        d = synthetic_feeder(400, coordinates=coordinates)
        view = build_view(d)
        assert view["placed"] == placed
        points = set(zip(view["x"], view["y"], strict=True))
        assert len(points) > 0.95 * len(view["buses"])  # placed apart, not on one spot
        if coordinates == "some":
            for k, b in enumerate(d["buses"]):
                if "x" in b:
                    assert (view["x"][k], view["y"][k]) == (b["x"], b["y"])
        else:  # a tree: x is the hops from the source
            hops = {0: 0}
            for k in range(1, len(view["buses"])):
                hops[k] = hops[view["parent"][k]] + 1
            assert view["x"] == [float(hops[k]) for k in range(len(view["buses"]))]


def test_the_drawing_is_made_once_per_feeder(ieee123: Feeder) -> None:
    assert feeder_view(ieee123) is feeder_view(ieee123)


# ---- the store ----------------------------------------------------------------------------


def test_the_store_keeps_one_reference_per_feeder(ieee123: Feeder) -> None:
    store = LatestEstimates()
    assert store.get("ieee123") is None and store.seq("ieee123") == 0
    first, second = synthetic_estimate(ieee123, 1), synthetic_estimate(ieee123, 2)
    store.record("ieee123", first)
    store.record("other", first)
    store.record("ieee123", second)
    assert len(store) == 2
    latest = store.get("ieee123")
    assert latest is not None and latest.estimate is second and latest.seq == 3
    assert store.get("ieee123") is latest  # serialised once
    doc = json.loads(latest.to_json_bytes())
    assert doc["seq"] == 3 and doc["estimate"] == json.loads(second.to_json_bytes())
    assert latest.to_json_bytes() is latest.to_json_bytes()


# ---- the routes ---------------------------------------------------------------------------


@pytest.fixture(scope="module")
def ui_client(make_client: Callable[..., TestClient], real_models: Path) -> TestClient:
    return make_client(models_dir=real_models)


def test_the_page_and_its_files(ui_client: TestClient) -> None:
    r = ui_client.get("/ui/")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/html")
    config = json.loads(re.search(r'id="config">(.*?)</script>', r.text).group(1))
    assert config == {"vmin_pu": 0.95, "vmax_pu": 1.05, "token_required": False,
                      "poll_ms": 250}
    assert ui_client.get("/ui", follow_redirects=False).headers["location"] == "/ui/"
    for name, kind in (("app.js", "javascript"), ("app.css", "text/css")):
        r = ui_client.get(f"/ui/static/{name}")
        assert r.status_code == 200 and kind in r.headers["content-type"]
    assert ui_client.get("/ui/static/nothing.js").status_code == 404
    assert "/ui/" not in json.dumps(ui_client.get("/openapi.json").json()["paths"])


def test_limits_are_settings(make_client: Callable[..., TestClient], real_models: Path) -> None:
    c = make_client(models_dir=real_models, ui_vmin_pu=0.9, ui_vmax_pu=1.1, api_token="t")
    config = json.loads(re.search(r'id="config">(.*?)</script>', c.get("/ui/").text).group(1))
    assert (config["vmin_pu"], config["vmax_pu"], config["token_required"]) == (0.9, 1.1, True)
    with pytest.raises(ValueError, match="DSSE_UI_VMIN_PU"):
        Settings(ui_vmin_pu=1.05, ui_vmax_pu=0.95)


def test_the_view_route(ui_client: TestClient, ieee123: Feeder) -> None:
    r = ui_client.get("/ui/api/feeders/ieee123/view")
    assert r.status_code == 200
    assert r.json() == build_view(ieee123.data)
    assert ui_client.get("/ui/api/feeders/nope/view").status_code == 404


def test_latest_follows_every_estimate_route(ui_client: TestClient) -> None:
    base = "/ui/api/feeders/ieee123/latest"
    seq = ui_client.app.state.latest.seq("ieee123")
    assert ui_client.get(f"{base}?after={seq}").status_code == 204
    r = ui_client.post("/v1/feeders/ieee123/estimate?method=p2n2", content=SNAPSHOT.read_bytes(),
                       headers=JSON)
    assert r.status_code == 200
    latest = ui_client.get(f"{base}?after={seq}")
    assert latest.status_code == 200
    doc = latest.json()
    assert doc["seq"] > seq and doc["estimate"] == r.json()
    assert ui_client.get(f"{base}?after={doc['seq']}").status_code == 204

    snaps = [json.loads(SNAPSHOT.read_text()) for _ in range(2)]
    snaps[1]["measurements"] = snaps[1]["measurements"][:-1]
    r = ui_client.post("/v1/feeders/ieee123/estimate/batch", json={"snapshots": snaps,
                                                                   "method": "p2n2"})
    assert r.status_code == 200
    doc2 = ui_client.get(f"{base}?after={doc['seq']}").json()
    assert doc2["estimate"] == r.json()["estimates"][-1]  # a batch: its last estimate
    assert ui_client.get(f"{base}?after=-1").status_code == 422
    assert ui_client.get("/ui/api/feeders/nope/latest").status_code == 404


def test_the_page_s_calls_need_the_token(make_client: Callable[..., TestClient],
                                         real_models: Path) -> None:
    c = make_client(models_dir=real_models, api_token="s3cret")
    assert c.get("/ui/").status_code == 200
    assert c.get("/ui/static/app.js").status_code == 200
    for path in ("/ui/api/feeders/ieee123/view", "/ui/api/feeders/ieee123/latest"):
        assert c.get(path).status_code == 401
        assert c.get(path, headers={"Authorization": "Bearer wrong"}).status_code == 401
        assert c.get(path, headers={"Authorization": "Bearer s3cret"}).status_code in (200, 204)
