"""The Kubernetes manifests under deploy/: valid against the API's schemas (offline, with
kubernetes-validate), and consistent with the app they run."""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any

import pytest
import yaml

from tests.conftest import ROOT

kv = pytest.importorskip("kubernetes_validate")

DEPLOY = ROOT / "deploy"
VERSIONS = ("1.30.0", "1.37.0")  # an older cluster and the newest schemas shipped


def _docs() -> list[tuple[Path, dict[str, Any]]]:
    out = []
    for path in sorted(DEPLOY.glob("*.yaml")):
        out += [(path, d) for d in yaml.safe_load_all(path.read_text()) if d]
    return out


def _kind(kind: str) -> dict[str, Any]:
    (doc,) = [d for _, d in _docs() if d["kind"] == kind]
    return doc


def test_the_manifests_hold_what_a_deployment_needs() -> None:
    kinds = sorted(d["kind"] for _, d in _docs())
    assert kinds == ["ConfigMap", "Deployment", "HorizontalPodAutoscaler",
                     "PodDisruptionBudget", "Service"]


@pytest.mark.parametrize("version", VERSIONS)
def test_every_manifest_is_valid(version: str) -> None:
    for path, doc in _docs():
        kv.validate(doc, version, strict=True)  # raises on any schema error
        assert doc["metadata"]["name"], path


@pytest.mark.parametrize(("where", "value"), [
    (("spec", "replicas"), "two"),
    (("spec", "template", "spec", "containers", 0, "ports", 0, "containerPort"), "http"),
    (("spec", "template", "spec", "containers", 0, "readinessProbe", "httpGet", "pathh"),
     "/readyz"),
])
def test_a_broken_manifest_is_refused(where: tuple[Any, ...], value: Any) -> None:
    doc = copy.deepcopy(_kind("Deployment"))
    node = doc
    for key in where[:-1]:
        node = node[key]
    node[where[-1]] = value
    with pytest.raises(kv.ValidationError):
        kv.validate(doc, VERSIONS[0], strict=True)


def test_probes_ports_and_names_agree_with_the_app() -> None:
    from service.app import create_app
    from service.settings import Settings

    paths = create_app(Settings()).openapi()["paths"]
    dep = _kind("Deployment")
    (container,) = dep["spec"]["template"]["spec"]["containers"]
    assert container["readinessProbe"]["httpGet"]["path"] == "/readyz"
    assert container["livenessProbe"]["httpGet"]["path"] == "/healthz"
    for probe in ("readinessProbe", "livenessProbe", "startupProbe"):
        assert container[probe]["httpGet"]["path"] in paths
        assert container[probe]["httpGet"]["port"] == "http"
    port = container["ports"][0]
    assert port["name"] == "http"
    assert container["command"][container["command"].index("--port") + 1] == str(
        port["containerPort"])
    labels = dep["spec"]["template"]["metadata"]["labels"]
    assert dep["spec"]["selector"]["matchLabels"].items() <= labels.items()
    assert _kind("Service")["spec"]["selector"].items() <= labels.items()
    assert _kind("Service")["spec"]["ports"][0]["targetPort"] == "http"
    target = _kind("HorizontalPodAutoscaler")["spec"]["scaleTargetRef"]
    assert (target["kind"], target["name"]) == ("Deployment", dep["metadata"]["name"])
    assert container["resources"]["requests"]["cpu"]  # HPA utilization needs a request
    refs = [e["configMapRef"]["name"] for e in container["envFrom"]]
    assert refs == [_kind("ConfigMap")["metadata"]["name"]]


def test_the_configmap_sets_only_real_settings_with_valid_values() -> None:
    from service.settings import Settings

    data = _kind("ConfigMap")["data"]
    fields = {f"DSSE_{name.upper()}" for name in Settings.model_fields}
    assert set(data) <= fields, set(data) - fields
    # the values parse as the service parses them
    s = Settings.model_validate({k.removeprefix("DSSE_").lower(): v for k, v in data.items()})
    assert s.max_queue == int(data["DSSE_MAX_QUEUE"])
    assert str(s.models_dir) == data["DSSE_MODELS_DIR"]


def test_the_image_puts_the_models_where_the_configmap_says() -> None:
    dockerfile = (ROOT / "Dockerfile").read_text()
    assert "COPY models ./models" in dockerfile and "WORKDIR /app" in dockerfile
    assert _kind("ConfigMap")["data"]["DSSE_MODELS_DIR"] == "/app/models"
    dep = _kind("Deployment")
    run_as = dep["spec"]["template"]["spec"]["securityContext"]["runAsUser"]
    assert f"--uid {run_as}" in dockerfile
