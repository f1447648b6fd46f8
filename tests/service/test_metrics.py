"""/metrics: Prometheus text from the app's own registry."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient


def test_metrics_of_estimates_and_rejections(make_client: Callable[..., TestClient],
                                             standin_models: Path,
                                             snapshot: Callable[..., dict[str, Any]]) -> None:
    c = make_client(models_dir=standin_models)
    url = "/v1/feeders/ieee123/estimate"
    assert c.post(url, params={"method": "p2n2"}, json=snapshot()).status_code == 200
    assert c.post(url, json={"measurements": []}).status_code == 422
    assert c.post("/v1/feeders/made-up/estimate", json={}).status_code == 404
    r = c.get("/metrics")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/plain")
    text = r.text
    assert ('dsse_http_request_duration_seconds_count{feeder="ieee123",method="p2n2",'
            'route="/v1/feeders/{feeder}/estimate",status="200"} 1.0') in text
    assert 'dsse_estimate_duration_seconds_count{feeder="ieee123",method="p2n2",status="ok"} 1.0' \
        in text
    assert 'dsse_rejected_requests_total{code="invalid_measurement"} 1.0' in text
    assert 'dsse_rejected_requests_total{code="feeder_not_found"} 1.0' in text
    assert 'feeder="unknown"' in text and "made-up" not in text  # no label per made-up name
    assert 'dsse_p2n2_batched_inferences_total{feeder="ieee123"} 1.0' in text
    assert 'dsse_p2n2_batched_rows_total{feeder="ieee123"} 1.0' in text


def test_each_app_counts_alone(make_client: Callable[..., TestClient],
                               standin_models: Path) -> None:
    a = make_client(models_dir=standin_models)
    b = make_client(models_dir=standin_models)
    for _ in range(3):
        a.get("/healthz")
    line = 'dsse_http_request_duration_seconds_count{feeder="",method="",route="/healthz",' \
           'status="200"}'
    assert f"{line} 3.0" in a.get("/metrics").text
    assert line not in b.get("/metrics").text


def test_the_bench_reads_the_mean_batch_from_metrics(
        make_client: Callable[..., TestClient], standin_models: Path,
        snapshot: Callable[..., dict[str, Any]]) -> None:
    from dsse.bench_http import _mean_batch

    c = make_client(models_dir=standin_models)
    for _ in range(3):
        r = c.post("/v1/feeders/ieee123/estimate", params={"method": "p2n2"}, json=snapshot())
        assert r.status_code == 200
    assert _mean_batch(c.get("/metrics").text) == 1.0  # one after another: alone each time


@pytest.mark.parametrize("on", [False, True])
def test_fastapis_opentelemetry_runs_only_when_turned_on(
        monkeypatch: pytest.MonkeyPatch, make_client: Callable[..., TestClient],
        standin_models: Path, on: bool) -> None:
    from opentelemetry import trace

    asked: list[str] = []

    class Recording(trace.TracerProvider):
        def get_tracer(self, name: str, *args: Any, **kwargs: Any) -> trace.Tracer:
            asked.append(name)
            return trace.NoOpTracer()

    provider = Recording()
    monkeypatch.setattr(trace, "get_tracer_provider", lambda: provider)  # a configured one
    c = make_client(models_dir=standin_models, opentelemetry=on)
    assert c.get("/healthz").status_code == 200
    assert asked == (["fastapi"] if on else [])
