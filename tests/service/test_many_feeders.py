"""Many feeders in one process: renamed copies of the shipped model, each served on its own
name, sharing one onnxruntime session for their identical ONNX files."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from tests.conftest import ROOT

BODY = json.loads((ROOT / "examples" / "snapshot-scenario1.json").read_text())


@pytest.fixture(scope="module")
def copies(tmp_path_factory: pytest.TempPathFactory, real_models: Path) -> Path:
    from dsse.bench_scale import make_feeder_copies

    root = tmp_path_factory.mktemp("many")
    names = make_feeder_copies(real_models / "ieee123", root, 4)
    assert names == ["feeder-000", "feeder-001", "feeder-002", "feeder-003"]
    return root


def test_every_copy_is_served_and_answers_as_the_original(copies: Path, make_client) -> None:
    client = make_client(models_dir=copies)
    ready = client.get("/readyz").json()
    assert [(f["name"], f["available"], f["methods"]) for f in ready["feeders"]] == [
        (f"feeder-{k:03d}", True, ["auto", "p2n2", "wls"]) for k in range(4)]
    answers = []
    for name in ("feeder-000", "feeder-003"):
        r = client.post(f"/v1/feeders/{name}/estimate?method=auto",
                        json={**BODY, "feeder": name})
        assert r.status_code == 200, r.text
        doc = r.json()
        assert doc["feeder"] == name
        answers.append({k: v for k, v in doc.items() if k not in ("feeder", "elapsed_ms")})
    assert answers[0] == answers[1]
    # a snapshot naming another feeder is refused, not estimated on the wrong one
    r = client.post("/v1/feeders/feeder-001/estimate", json={**BODY, "feeder": "feeder-002"})
    assert r.status_code == 422


def test_identical_onnx_files_share_one_session(copies: Path) -> None:
    from service.registry import Registry

    reg = Registry.load(copies, 10_000)
    sessions = {id(e.model.session) for e in reg.entries.values()}  # type: ignore[union-attr]
    assert len(reg.entries) == 4 and len(sessions) == 1
    # each model keeps its own batcher and identity
    batchers = {id(e.model.batcher) for e in reg.entries.values()}  # type: ignore[union-attr]
    assert len(batchers) == 4
