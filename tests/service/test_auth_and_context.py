"""Bearer auth on /v1, open operational endpoints, request ids, logs without the token."""

from __future__ import annotations

import logging
import os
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
    assert a != b and len(a) == 32 and int(a, 16) >= 0
    bad = client.get("/healthz", headers={"x-request-id": "bad id with spaces\t"})
    assert bad.headers["x-request-id"] != "bad id with spaces\t"
    assert client.get("/nope", headers={"x-request-id": "r-1"}).headers["x-request-id"] == "r-1"


def test_an_access_line_is_an_ordinary_record(client: TestClient,
                                              caplog: pytest.LogCaptureFixture) -> None:
    with caplog.at_level(logging.INFO, logger="dsse.access"):
        client.get("/healthz", headers={"x-request-id": "req-7"})
    (rec,) = [r for r in caplog.records if r.name == "dsse.access"]
    assert rec.getMessage().startswith("req-7 GET /healthz 200 ")
    ordinary = logging.getLogger("dsse.access").makeRecord(
        "dsse.access", logging.INFO, rec.pathname, rec.lineno, rec.msg, rec.args, None,
        rec.funcName)
    assert rec.__dict__.keys() - {"message", "asctime"} == ordinary.__dict__.keys()  # formatted
    timed = {"created", "msecs", "relativeCreated", "thread", "threadName"}
    for k in ordinary.__dict__.keys() - timed:
        assert getattr(rec, k) == getattr(ordinary, k), k
    assert rec.funcName == "_record" and rec.filename == "middleware.py"
    assert 0 <= rec.msecs < 1000 and abs(rec.created - ordinary.created) < 60
    full = ("%(asctime)s %(levelname)s %(name)s %(filename)s:%(lineno)d %(funcName)s "
            "%(process)d %(processName)s %(threadName)s %(message)s")
    assert logging.Formatter(full).format(rec).endswith(rec.getMessage())


@pytest.mark.parametrize("created", [0.0, 1.0005, 1_766_300_000.999, 1_766_300_001.0,
                                     1_766_300_001.5, 2_000_000_000.123])
def test_the_log_formatter_writes_the_time_as_logging_does(created: float) -> None:
    from service.app import LogFormatter

    fmt = "%(asctime)s %(levelname)s %(name)s %(message)s"
    ours, std = LogFormatter(fmt), logging.Formatter(fmt)
    rec = logging.makeLogRecord({"name": "dsse", "levelname": "INFO", "msg": "m"})
    for t in (created, created, created + 0.25, created + 1):  # the second kept, then not
        rec.created, rec.msecs = t, int((t - int(t)) * 1000) + 0.0
        assert ours.format(rec) == std.format(rec)


def test_a_forked_worker_generates_other_ids_than_its_parent() -> None:
    from service import middleware

    read, write = os.pipe()
    pid = os.fork()
    if pid == 0:  # the child: its next id, to the parent
        os.write(write, b"%032x" % middleware._IDS.getrandbits(128))
        os._exit(0)
    os.waitpid(pid, 0)
    child = os.read(read, 64)
    assert len(child) == 32
    assert child != b"%032x" % middleware._IDS.getrandbits(128)
