"""openapi.yaml is the app's schema, and the app honours it: fuzzed by schemathesis, no 5xx."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
import yaml
from fastapi.testclient import TestClient

from tests.conftest import ROOT

OPENAPI = ROOT / "openapi.yaml"


def test_openapi_yaml_is_the_apps_schema() -> None:
    from service.app import create_app
    from service.settings import Settings

    live = json.loads(json.dumps(create_app(Settings()).openapi()))
    kept = yaml.safe_load(OPENAPI.read_text())
    assert live == kept, "openapi.yaml is stale: run `dsse openapi --out openapi.yaml`"


def test_schema_describes_the_bodies_and_errors() -> None:
    doc = yaml.safe_load(OPENAPI.read_text())
    op = doc["paths"]["/v1/feeders/{feeder}/estimate"]["post"]
    body = op["requestBody"]["content"]["application/json"]["schema"]
    assert body == {"$ref": "#/components/schemas/SnapshotIn"}
    for status in ("200", "400", "401", "404", "413", "415", "422", "503"):
        assert status in op["responses"]
    assert op["responses"]["422"]["content"]["application/json"]["schema"]["$ref"].endswith(
        "/ErrorOut")
    schemas = doc["components"]["schemas"]
    assert {"SnapshotIn", "BatchIn", "VoltagePhasorIn", "PowerIn", "EstimateOut"} <= set(schemas)
    assert "/echo" not in doc["paths"]


def test_openapi_command_writes_the_file(tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from dsse.cli import app

    out = tmp_path / "openapi.yaml"
    r = CliRunner().invoke(app, ["openapi", "--out", str(out)])
    assert r.exit_code == 0, r.output
    assert yaml.safe_load(out.read_text()) == yaml.safe_load(OPENAPI.read_text())


schemathesis = pytest.importorskip("schemathesis")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402
from schemathesis.config import SchemathesisConfig  # noqa: E402
from schemathesis.specs.openapi.checks import (  # noqa: E402
    content_type_conformance,
    response_schema_conformance,
    status_code_conformance,
)

# Valid and invalid data (mode all). The path's feeder is pinned to the served one so
# that bodies reach the estimators; unknown feeders have their own tests.
# positive_data_acceptance is not checked: the schema cannot say which buses and loads a
# feeder has, so schema-valid bodies may be 422.
schema = schemathesis.openapi.from_path(OPENAPI, config=SchemathesisConfig.from_dict(
    {"parameters": {"feeder": "ieee123"}, "generation": {"mode": "all"}}))


@pytest.fixture(scope="module")
def fuzz_app(make_client: Callable[..., TestClient], standin_models: Path) -> object:
    return make_client(models_dir=standin_models, max_batch=20).app


@schema.parametrize()
@settings(max_examples=25, deadline=None, derandomize=True,
          suppress_health_check=list(HealthCheck))
def test_no_server_errors(case: schemathesis.Case, fuzz_app: object) -> None:
    if case.method.upper() == "POST" and "method" not in (case.query or {}):
        case.query = {**(case.query or {}), "method": "p2n2"}  # keep WLS out of the fuzz
    case.call_and_validate(
        app=fuzz_app,
        checks=[schemathesis.checks.not_a_server_error, status_code_conformance,
                content_type_conformance, response_schema_conformance])


@settings(max_examples=60, deadline=None, derandomize=True,
          suppress_health_check=list(HealthCheck))
@given(data=st.data())
def test_fuzzed_values_of_a_real_snapshot(data: st.DataObject, client: TestClient,
                                          snapshot: Callable[..., dict[str, Any]]) -> None:
    """Real snapshots with values replaced by anything JSON can hold: 200 or 422, never 5xx."""
    body = snapshot()
    numbers = st.one_of(st.floats(allow_nan=False, allow_infinity=False), st.integers(),
                        st.sampled_from([0, -0.0, 1e-308, 3.5e38, -3.5e38, 1e308]))
    anything = st.one_of(numbers, st.none(), st.booleans(), st.text(max_size=5),
                         st.lists(st.integers(), max_size=2))
    for _ in range(data.draw(st.integers(1, 5))):
        m = data.draw(st.sampled_from(body["measurements"]))
        key = data.draw(st.sampled_from(sorted(m)))
        m[key] = data.draw(numbers if key not in ("id", "type") else anything)
    r = client.post("/v1/feeders/ieee123/estimate", params={"method": "p2n2"}, json=body)
    assert r.status_code in (200, 422), r.text
    if r.status_code == 200:
        assert all(v["vm_pu"] is not None for v in r.json()["voltages"])
