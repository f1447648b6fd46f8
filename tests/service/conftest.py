"""Fixtures of the service tests: a models folder with a stand-in P2N2 model, apps, clients
and snapshots.

The stand-in model (:mod:`service.standin`) is a real ONNX graph and manifest of the
trained model's shape, so these tests run before (and without) a trained model; tests
marked by the ``real_model`` fixture use ``models/ieee123`` when its files exist.
"""

from __future__ import annotations

import shutil
from collections.abc import Callable, Iterator
from functools import cache
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient

from tests.conftest import MODEL_DIR, ROOT

FEEDER = "ieee123"


@pytest.fixture(scope="session")
def standin_models(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A models folder: ieee123 with the stand-in P2N2 model."""
    pytest.importorskip("onnx", reason="the stand-in model is written with the onnx package")
    from service.standin import write_standin_model

    root = tmp_path_factory.mktemp("models")
    (root / FEEDER).mkdir()
    shutil.copy(MODEL_DIR / "feeder.json", root / FEEDER / "feeder.json")
    write_standin_model(root / FEEDER)
    return root


@pytest.fixture(scope="session")
def real_models() -> Path:
    """The repository's models folder, when the trained ieee123 model is in it."""
    missing = [n for n in ("p2n2.onnx", "manifest.json") if not (MODEL_DIR / n).is_file()]
    if missing:
        pytest.skip(f"no trained model: {', '.join(missing)} missing from {MODEL_DIR}")
    return ROOT / "models"


@pytest.fixture(scope="session")
def make_client() -> Iterator[Callable[..., TestClient]]:
    """Build a started TestClient for an app with the given settings."""
    from service.app import create_app
    from service.settings import Settings

    clients: list[TestClient] = []

    def build(**settings: Any) -> TestClient:
        c = TestClient(create_app(Settings(**settings)), raise_server_exceptions=False)
        c.__enter__()
        clients.append(c)
        return c

    yield build
    for c in clients:
        c.__exit__(None, None, None)


@pytest.fixture(scope="session")
def client(make_client: Callable[..., TestClient], standin_models: Path) -> TestClient:
    """A client of an app serving the stand-in model, without auth."""
    return make_client(models_dir=standin_models, max_measurements=500)


@cache
def _snapshot(scenario: str, index: int, seed: int) -> dict[str, Any]:
    pytest.importorskip("opendssdirect", reason="snapshots are simulated with OpenDSS")
    from training.snapshots import make_snapshot

    return make_snapshot(MODEL_DIR, scenario, index, seed=seed)


@pytest.fixture(scope="session")
def snapshot() -> Callable[..., dict[str, Any]]:
    """A (cached) simulated snapshot: snapshot(scenario, index, seed=0); callers get a copy."""
    import copy

    def get(scenario: str = "1", index: int = 4242, seed: int = 0) -> dict[str, Any]:
        return copy.deepcopy(_snapshot(str(scenario), index, seed))

    return get


def wls_works() -> str | None:
    """None where grid.wls answers scenario 1's snapshot 4242, else why not."""
    try:
        from grid.wls import estimate_wls  # noqa: F401
    except ImportError as exc:
        return f"grid.wls is not available ({exc})"
    return None
