"""Bearer auth on /v1, open operational endpoints, request ids, logs without the token."""

from __future__ import annotations

import logging
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient

TOKEN = "s3cr3t-token-value"


@pytest.fixture(scope="module")
def secured(make_client: Callable[..., TestClient], standin_models: Path) -> TestClient:
    return make_client(models_dir=standin_models, api_token=TOKEN)


@pytest.mark.parametrize("path", ["/v1/feeders", "/v1/feeders/ieee123", "/v1/feeders/nope"])
@pytest.mark.parametrize("header", [None, "Bearer wrong", f"Basic {TOKEN}", TOKEN, "Bearer "])
def test_v1_needs_the_token(secured: TestClient, path: str, header: str | None) -> None:
    headers = {"authorization": header} if header else {}
    r = secured.get(path, headers=headers)
    assert r.status_code == 401, r.text
    assert r.json()["error"]["code"] == "unauthorized"
    assert r.headers["www-authenticate"] == "Bearer"


def test_estimate_needs_the_token(secured: TestClient,
                                  snapshot: Callable[..., dict[str, Any]]) -> None:
    url = "/v1/feeders/ieee123/estimate?method=p2n2"
    assert secured.post(url, json=snapshot()).status_code == 401
    assert secured.post("/v1/feeders/ieee123/estimate/batch", json={}).status_code == 401
    r = secured.post(url, json=snapshot(), headers={"authorization": f"Bearer {TOKEN}"})
    assert r.status_code == 200, r.text


def test_right_token_passes(secured: TestClient) -> None:
    r = secured.get("/v1/feeders", headers={"authorization": f"Bearer {TOKEN}"})
    assert r.status_code == 200
    assert secured.get("/v1/feeders", headers={"authorization": f"bearer {TOKEN}"}).status_code \
        == 200


@pytest.mark.parametrize("path", ["/healthz", "/readyz", "/metrics"])
def test_operational_endpoints_stay_open(secured: TestClient, path: str) -> None:
    assert secured.get(path).status_code == 200


def test_no_token_configured_means_open(client: TestClient) -> None:
    assert client.get("/v1/feeders").status_code == 200


def test_logs_carry_request_id_never_the_token(secured: TestClient,
                                               caplog: pytest.LogCaptureFixture) -> None:
    with caplog.at_level(logging.DEBUG, logger="dsse"):
        r = secured.get("/v1/feeders", headers={"authorization": f"Bearer {TOKEN}",
                                                "x-request-id": "req-42"})
        secured.get("/v1/feeders", headers={"authorization": "Bearer wrong-guess"})
    assert r.headers["x-request-id"] == "req-42"
    text = "\n".join(rec.getMessage() for rec in caplog.records)
    assert "req-42" in text and "/v1/feeders" in text
    assert TOKEN not in text and "wrong-guess" not in text


def test_request_id_is_generated_or_replaced(client: TestClient) -> None:
    a = client.get("/healthz").headers["x-request-id"]
    b = client.get("/healthz").headers["x-request-id"]
    assert a != b and len(a) == 32
    bad = client.get("/healthz", headers={"x-request-id": "bad id with spaces\t"})
    assert bad.headers["x-request-id"] != "bad id with spaces\t"
    assert client.get("/nope", headers={"x-request-id": "r-1"}).headers["x-request-id"] == "r-1"
