"""One model per measurement plan: each snapshot is estimated by the model of its plan."""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient

from tests.conftest import MODEL_DIR

URL = "/v1/feeders/ieee123/estimate"


@pytest.fixture(scope="module")
def two_plans(tmp_path_factory: pytest.TempPathFactory, real_models: Path) -> Path:
    """ieee123 with its scenario-1 model, and the same network declared for scenario 2.

    Scenario 2 has scenario 1's layout with 50 % pseudo errors, so the copy is a valid
    model of that plan: which one answers is then decided by the snapshot's sigmas alone.
    """
    from grid.measurements import load_scenario

    root = tmp_path_factory.mktemp("plans")
    d = root / "ieee123"
    d.mkdir()
    for name in ("feeder.json", "p2n2.onnx", "manifest.json"):
        shutil.copy(MODEL_DIR / name, d / name)
    man = json.loads((d / "manifest.json").read_text())
    man["scenario"] = load_scenario("2").to_dict()
    man["calibration"]["sigma_vm_pu"] = [1.5 * s for s in man["calibration"]["sigma_vm_pu"]]
    (d / "manifest.scenario-2.json").write_text(json.dumps(man))
    return root


def test_the_snapshots_sigmas_pick_the_plan(two_plans: Path,
                                            snapshot: Callable[..., dict[str, Any]]) -> None:
    from service.registry import PlanModels, load_entry

    entry = load_entry(two_plans / "ieee123", 10_000)
    assert isinstance(entry.model, PlanModels), entry.reason
    assert entry.model.names == ["scenario-1", "scenario-2"]
    for sc in ("1", "2"):
        ms = entry.parser.parse(snapshot(sc, 4242))  # type: ignore[union-attr]
        k, why = entry.model.pick(ms)
        assert entry.model.names[k] == f"scenario-{sc}", why
        assert why.startswith(f"model for scenario-{sc}: its plan's sigmas match")
    # the scenario-2 snapshot's sigmas left out: the default plan's fill them, scenario 1
    body = snapshot("2", 4242)
    for m in body["measurements"]:
        for key in [k for k in m if k.startswith("sigma_")]:
            del m[key]
    k, _ = entry.model.pick(entry.parser.parse(body))  # type: ignore[union-attr]
    assert entry.model.names[k] == "scenario-1"


def test_a_pick_is_kept_for_its_snapshot_only(two_plans: Path,
                                              snapshot: Callable[..., dict[str, Any]]) -> None:
    from service.registry import load_entry

    entry = load_entry(two_plans / "ieee123", 10_000)
    plans = entry.model
    parse = entry.parser.parse  # type: ignore[union-attr]
    one, two = parse(snapshot("1", 4242)), parse(snapshot("2", 4242))
    first = plans.pick(one)  # type: ignore[union-attr]
    assert plans.pick(one) is first  # type: ignore[union-attr]
    # another snapshot (even of the same layout) is picked anew
    assert plans.names[plans.pick(two)[0]] == "scenario-2"  # type: ignore[union-attr]
    assert plans.pick(one) == first  # type: ignore[union-attr]


@pytest.mark.parametrize("n", [0, 1, 2, 3, 4, 61])
def test_the_pick_ratio_is_numpys_median(n: int) -> None:
    """The compiled sigma ratio is NumPy's median of sigma / |value| / plan's over the
    inputs whose |value| exceeds 1e-3, and 1.0 where there are none."""
    import numpy as np

    from service._p2n2_kernels import sigma_ratio

    rng = np.random.default_rng(n)
    values = rng.standard_normal(2 * n + 5) * 50
    values[::3] = 1e-4  # too small to tell a relative sigma: left out
    sigmas = rng.uniform(0.1, 3.0, 2 * n + 5)
    at = rng.permutation(2 * n + 5)[:n].astype(np.intp)
    sig_at = rng.permutation(2 * n + 5)[:n].astype(np.intp)
    rel = rng.uniform(0.05, 0.5, n)
    v = np.abs(values[at])
    ok = v > 1e-3
    want = float(np.median(sigmas[sig_at][ok] / v[ok] / rel[ok])) if ok.any() else 1.0
    assert sigma_ratio(values, sigmas, at, sig_at, rel) == want


def test_the_answer_names_the_model(make_client: Callable[..., TestClient], two_plans: Path,
                                    snapshot: Callable[..., dict[str, Any]]) -> None:
    c = make_client(models_dir=two_plans)
    bodies = [snapshot("2", 4242), snapshot("1", 4242)]
    for method in ("p2n2", "auto"):
        one = c.post(URL, params={"method": method}, json=bodies[0]).json()
        assert one["model"]["scenario"] == "scenario-2", one["reason"]
        assert "P2N2 model for scenario-2" in one["reason"]
        batch = c.post(URL + "/batch", json={"snapshots": bodies, "method": method}).json()
        assert [e["model"]["scenario"] for e in batch["estimates"]] == ["scenario-2",
                                                                        "scenario-1"]
    plans = c.get("/v1/feeders/ieee123").json()["model"]["plans"]
    assert plans == ["scenario-1", "scenario-2"]


@pytest.mark.parametrize("method", ["p2n2", "auto"])
def test_a_batchs_rows_are_picked_once_each(make_client: Callable[..., TestClient],
                                            two_plans: Path, monkeypatch: pytest.MonkeyPatch,
                                            snapshot: Callable[..., dict[str, Any]],
                                            method: str) -> None:
    """A layout both plans' models accept needs no pick for its check: one a row."""
    from dsse.bench_http import columnar
    from service.registry import PlanModels

    picked: list[int] = []
    pick = PlanModels.pick

    def counted(self: PlanModels, ms: Any) -> tuple[int, str]:
        picked.append(id(ms))
        return pick(self, ms)

    monkeypatch.setattr(PlanModels, "pick", counted)
    c = make_client(models_dir=two_plans)
    snaps = [snapshot("2", 4242, seed) for seed in range(3)] + [snapshot("1", 4242, 3)]
    r = c.post(URL + "/batch", json=columnar(snaps, method))
    assert r.status_code == 200, r.text
    assert [m["scenario"] for m in r.json()["model"]] == ["scenario-2"] * 3 + ["scenario-1"]
    assert len(picked) == len(set(picked)) == 4


def test_shipped_plan_models_answer_their_scenarios(
        make_client: Callable[..., TestClient], real_models: Path,
        snapshot: Callable[..., dict[str, Any]]) -> None:
    if not all((MODEL_DIR / f"manifest.scenario-{s}.json").is_file() for s in ("2", "3")):
        pytest.skip("models/ieee123 ships no scenario-2 and -3 models")
    c = make_client(models_dir=real_models)
    for sc in ("1", "2", "3"):
        doc = c.post(URL, params={"method": "p2n2"}, json=snapshot(sc, 4242)).json()
        assert doc["model"]["scenario"] == f"scenario-{sc}", doc["reason"]
        assert doc["imputed"] == [] and doc["ignored"] == []
        assert doc["warnings"] == []
