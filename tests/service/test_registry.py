"""Broken, mismatched or model-less feeder folders: the others are served, /readyz explains."""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient

from tests.conftest import MODEL_DIR


def copy_model(src: Path, dst: Path) -> Path:
    dst.mkdir(parents=True)
    for name in ("feeder.json", "p2n2.onnx", "manifest.json"):
        if (src / name).is_file():
            shutil.copy(src / name, dst / name)
    return dst


def rename_feeder(folder: Path, name: str) -> None:
    """Make the folder's feeder (and model) carry another name, consistently."""
    from grid.feeder import Feeder

    doc = json.loads((folder / "feeder.json").read_text())
    doc["name"] = name
    (folder / "feeder.json").write_text(json.dumps(doc))
    if (folder / "manifest.json").is_file():
        man = json.loads((folder / "manifest.json").read_text())
        man["feeder"] = name
        man["feeder_sha256"] = Feeder.load(folder).sha256
        (folder / "manifest.json").write_text(json.dumps(man))


def edit_manifest(folder: Path, fn: Callable[[dict[str, Any]], None]) -> None:
    man = json.loads((folder / "manifest.json").read_text())
    fn(man)
    (folder / "manifest.json").write_text(json.dumps(man))


def garbage_onnx(folder: Path) -> None:
    """An ONNX file that is not a graph, with a manifest that vouches for it."""
    import hashlib

    (folder / "p2n2.onnx").write_bytes(b"garbage")
    edit_manifest(folder, lambda m: m["onnx"].update(sha256=hashlib.sha256(b"garbage")
                                                     .hexdigest()))


BREAKAGES: dict[str, tuple[Callable[[Path], None], str]] = {
    "feeder_hash": (lambda d: edit_manifest(d, lambda m: m.update(feeder_sha256="0" * 64)),
                    "feeder_sha256 differs"),
    "node_order": (lambda d: edit_manifest(d, lambda m: m["outputs"]["nodes"].reverse()),
                   "node order"),
    "input_size": (lambda d: edit_manifest(d, lambda m: m.update(input_size=7)), "input_size"),
    "unknown_bus": (lambda d: edit_manifest(d, lambda m: m["inputs"][0].update(bus="nowhere")),
                    "bus 'nowhere'"),
    "unknown_load": (lambda d: edit_manifest(
        d, lambda m: next(i for i in m["inputs"] if i["type"] == "power").update(load="S0x")),
        "load 'S0x'"),
    "onnx_changed": (lambda d: (d / "p2n2.onnx").write_bytes((d / "p2n2.onnx").read_bytes()
                                                            + b"\0"), "SHA-256"),
    "onnx_missing": (lambda d: (d / "p2n2.onnx").unlink(), "no ONNX file"),
    "manifest_missing": (lambda d: (d / "manifest.json").unlink(), "has no manifest.json"),
    "manifest_not_json": (lambda d: (d / "manifest.json").write_text("{"), "not valid JSON"),
    "feeder_not_json": (lambda d: (d / "feeder.json").write_text("[]"), "does not hold"),
    "onnx_garbage": (lambda d: garbage_onnx(d), "onnxruntime cannot load"),
}


@pytest.mark.parametrize("breakage", sorted(BREAKAGES))
def test_a_broken_folder_leaves_the_others_served(
        make_client: Callable[..., TestClient], standin_models: Path, tmp_path: Path,
        breakage: str, snapshot: Callable[..., dict[str, Any]]) -> None:
    copy_model(standin_models / "ieee123", tmp_path / "ieee123")
    broken = copy_model(standin_models / "ieee123", tmp_path / "other")
    rename_feeder(broken, "other")
    spoil, needle = BREAKAGES[breakage]
    spoil(broken)
    c = make_client(models_dir=tmp_path)
    ready = c.get("/readyz")
    assert ready.status_code == 200
    doc = ready.json()
    assert doc["status"] == "ready"
    status = {f["name"]: f for f in doc["feeders"]}
    assert status["ieee123"]["available"] and status["ieee123"]["methods"] == ["auto", "p2n2",
                                                                               "wls"]
    assert not status["other"]["available"] and needle in status["other"]["reason"]
    assert any(r.startswith("other: ") and needle in r for r in doc["reasons"])
    r = c.post("/v1/feeders/other/estimate", json=snapshot())
    assert r.status_code == 503 and r.json()["error"]["code"] == "feeder_unavailable"
    assert needle in r.json()["error"]["message"]
    ok = c.post("/v1/feeders/ieee123/estimate?method=p2n2", json=snapshot())
    assert ok.status_code == 200, ok.text


def test_folder_name_must_match_the_feeder(make_client: Callable[..., TestClient],
                                           tmp_path: Path) -> None:
    copy_model(MODEL_DIR, tmp_path / "renamed")
    c = make_client(models_dir=tmp_path)
    r = c.get("/readyz")
    assert r.status_code == 503 and r.json()["status"] == "not ready"
    assert "names feeder 'ieee123' but its folder is 'renamed'" in r.json()["reasons"][0]


def test_feeder_without_model_is_served_by_wls(make_client: Callable[..., TestClient],
                                               tmp_path: Path) -> None:
    (tmp_path / "ieee123").mkdir()
    shutil.copy(MODEL_DIR / "feeder.json", tmp_path / "ieee123")
    c = make_client(models_dir=tmp_path)
    assert c.get("/readyz").status_code == 200
    f = c.get("/v1/feeders/ieee123").json()
    assert f["methods"] == ["auto", "wls"] and f["reason"] == "no P2N2 model"
    assert f["model"] is None and f["scenario"] == "scenario-1"


def test_nothing_to_serve_is_not_ready(make_client: Callable[..., TestClient],
                                       tmp_path: Path) -> None:
    c = make_client(models_dir=tmp_path / "absent")
    r = c.get("/readyz")
    assert r.status_code == 503 and r.json()["reasons"]
    assert c.get("/healthz").status_code == 200
    assert c.get("/v1/feeders").json() == {"feeders": []}


def test_feeder_detail_describes_the_plan(client: TestClient) -> None:
    d = client.get("/v1/feeders/ieee123").json()
    assert len(d["nodes"]) == 247 and d["source_bus"] in d["buses"]
    assert {p["bus"] for p in d["pmus"]} == {"149", "60"}
    plan = {m["id"]: m for m in d["measurement_plan"]}
    assert plan["pmu-149-va"] == {"id": "pmu-149-va", "type": "voltage_phasor", "bus": "149",
                                  "phase": "a", "channels": ["vm_pu", "va_deg"],
                                  "rel_sigma": pytest.approx(0.01 / 3),
                                  "angle_sigma_deg": pytest.approx(0.190985931)}
    assert plan["load-S1a"]["load"] == "S1a" and plan["load-S1a"]["source"] == "pseudo"
    assert plan["load-S1a"]["rel_sigma"] == pytest.approx(0.1)
    assert d["model"]["arch"] == "p2n2" and d["scenario"] == "scenario-1"


_FIRST_REQUESTS = """
import json, os, sys
from fastapi.testclient import TestClient
from numba.core.registry import CPUDispatcher
from service.app import create_app
from service.settings import Settings

def forms():
    return {f"{name}.{k}": len(v.signatures) for name, m in list(sys.modules.items())
            if name.split(".")[0] in ("grid", "service")
            for k, v in vars(m).items() if isinstance(v, CPUDispatcher)}

body = open(sys.argv[2], "rb").read()
with TestClient(create_app(Settings(models_dir=sys.argv[1]))) as c:
    before = forms()
    for method in ("p2n2", "wls", "auto", "p2n2", "auto"):
        r = c.post(f"/v1/feeders/ieee123/estimate?method={method}", content=body,
                   headers={"content-type": "application/json"})
        assert r.status_code == 200, r.text
    after = forms()
print(json.dumps({"kernels": len(after),
                  "new": {k: [before.get(k, 0), n] for k, n in after.items()
                          if n != before.get(k, 0)}}), flush=True)
# the check is done: leave without the interpreter's teardown, which once (1 fresh-clone
# run in 5) ended this script with status 120 after its answer was printed
os._exit(0)
"""


def test_a_started_server_compiles_nothing_for_its_first_answers(real_models: Path) -> None:
    """Every compiled kernel a P2N2, WLS or ``auto`` answer calls was loaded at start-up in
    the types that answer calls it with: a form no warm-up made was compiled (on a fresh
    install: 1.6-2.1 s) by the first request that asked for it. In a process of its own,
    so that no other test has loaded a form already."""
    import subprocess
    import sys

    from tests.conftest import ROOT

    out = subprocess.run(
        [sys.executable, "-c", _FIRST_REQUESTS, str(real_models),
         str(ROOT / "examples" / "snapshot-scenario1.json")],
        cwd=ROOT, capture_output=True, text=True, timeout=600, check=False)
    assert out.returncode == 0, out.stderr[-4000:]
    got = json.loads(out.stdout.strip().splitlines()[-1])
    assert got["kernels"] > 20
    assert got["new"] == {}
