"""deploy/k8s against the Kubernetes API schemas, and against the image and service they deploy.

No cluster is available, so the manifests are never applied; kubernetes-validate checks every resource
against the OpenAPI schemas of the Kubernetes API, strictly (an unknown field fails), at the oldest
version the manifests claim (1.30: the preStop `sleep` action) and at the newest the package ships.
The one custom resource (the Prometheus Operator's PodMonitor) has no schema there: it is checked
against what it must select and scrape. The prometheus-adapter rules are Helm values, not a manifest:
they are checked to expose the metric the HPA scales on, under the name the service exports.
"""

from __future__ import annotations

import re
from pathlib import Path

import kubernetes_validate
import pytest
import yaml
from prometheus_client import generate_latest

from app.metrics import Metrics
from app.settings import Settings

REPO = Path(__file__).resolve().parents[2]
K8S = REPO / "deploy" / "k8s"
MANIFESTS = ["deployment.yaml", "service.yaml", "hpa.yaml"]
VERSIONS = ["1.30.0", kubernetes_validate.utils.latest_version()]
CUSTOM = {("monitoring.coreos.com/v1", "PodMonitor")}


def resources() -> list[dict]:
    out = []
    for name in MANIFESTS:
        out += [d for d in yaml.safe_load_all((K8S / name).read_text()) if d]
    return out


def by_kind(kind: str) -> dict:
    (found,) = [r for r in resources() if r["kind"] == kind]
    return found


def test_every_file_in_deploy_k8s_is_checked():
    assert sorted(p.name for p in K8S.iterdir()) == sorted(MANIFESTS + ["prometheus-adapter-rules.yaml"])


@pytest.mark.parametrize("version", VERSIONS)
def test_manifests_match_the_api_schemas(version):
    checked = []
    for r in resources():
        if (r["apiVersion"], r["kind"]) in CUSTOM:
            with pytest.raises(kubernetes_validate.utils.SchemaNotFoundError):
                kubernetes_validate.validate(r, version, strict=True)
            continue
        kubernetes_validate.validate(r, version, strict=True)  # raises ValidationError on any mismatch
        checked.append(r["kind"])
    assert sorted(checked) == ["Deployment", "HorizontalPodAutoscaler", "Ingress", "PodDisruptionBudget", "Service"]


def test_strict_validation_catches_a_misspelt_field():
    dep = by_kind("Deployment")
    dep["spec"]["template"]["spec"]["containers"][0]["readinessProbes"] = {}
    with pytest.raises(kubernetes_validate.utils.ValidationError):
        kubernetes_validate.validate(dep, VERSIONS[-1], strict=True)


def test_deployment_agrees_with_the_image_and_the_service():
    dep = by_kind("Deployment")
    pod = dep["spec"]["template"]["spec"]
    (c,) = pod["containers"]
    dockerfile = (REPO / "Dockerfile").read_text()
    # the image's numeric user (USER 10001:10001) is the pod's
    assert re.search(r"^USER 10001:10001$", dockerfile, re.M)
    assert pod["securityContext"]["runAsUser"] == 10001 and pod["securityContext"]["runAsGroup"] == 10001
    assert pod["securityContext"]["runAsNonRoot"] is True
    # /home/silica/.cache (HF_HOME, NUMBA_CACHE_DIR) and /tmp are writable under a read-only root
    assert c["securityContext"]["readOnlyRootFilesystem"] is True
    mounts = {m["mountPath"] for m in c["volumeMounts"]}
    assert {"/home/silica/.cache", "/tmp", "/models"} <= mounts
    for var in ("HF_HOME", "NUMBA_CACHE_DIR"):
        assert re.search(rf"{var}=/home/silica/\.cache/", dockerfile), var
    env = {e["name"]: e.get("value") for e in c["env"]}
    assert env["SILICA_PORT"] == str(c["ports"][0]["containerPort"]) == "8000"
    assert c["readinessProbe"]["httpGet"]["path"] == c["startupProbe"]["httpGet"]["path"] == "/readyz"
    assert c["livenessProbe"]["httpGet"]["path"] == "/healthz"
    # SIGTERM drains for up to SILICA_DRAIN_TIMEOUT_S after the preStop sleep: the grace period covers both
    grace = pod["terminationGracePeriodSeconds"]
    assert grace > float(env["SILICA_DRAIN_TIMEOUT_S"]) + c["lifecycle"]["preStop"]["sleep"]["seconds"]
    assert dep["spec"]["selector"]["matchLabels"] == dep["spec"]["template"]["metadata"]["labels"]


def test_service_ingress_and_pdb_select_the_pods():
    labels = by_kind("Deployment")["spec"]["template"]["metadata"]["labels"]
    svc = by_kind("Service")
    assert svc["spec"]["selector"] == labels
    assert svc["spec"]["ports"][0]["targetPort"] == "http"
    assert by_kind("PodDisruptionBudget")["spec"]["selector"]["matchLabels"] == labels
    ing = by_kind("Ingress")
    backend = ing["spec"]["rules"][0]["http"]["paths"][0]["backend"]["service"]
    assert backend == {"name": svc["metadata"]["name"], "port": {"name": svc["spec"]["ports"][0]["name"]}}
    ann = ing["metadata"]["annotations"]
    assert ann["nginx.ingress.kubernetes.io/proxy-body-size"] == "32m"
    assert 32 * 1024 * 1024 == Settings().max_upload_bytes


def test_podmonitor_scrapes_the_pods_metrics():
    pm = by_kind("PodMonitor")
    labels = by_kind("Deployment")["spec"]["template"]["metadata"]["labels"]
    assert set(pm) == {"apiVersion", "kind", "metadata", "spec"} and pm["metadata"]["name"]
    assert pm["spec"]["selector"]["matchLabels"] == labels
    (ep,) = pm["spec"]["podMetricsEndpoints"]
    ports = {p["name"] for p in by_kind("Deployment")["spec"]["template"]["spec"]["containers"][0]["ports"]}
    assert ep["port"] in ports and ep["path"] == "/metrics"


def test_hpa_scales_on_a_metric_the_service_exports():
    hpa = by_kind("HorizontalPodAutoscaler")
    assert hpa["spec"]["scaleTargetRef"] == {"apiVersion": "apps/v1", "kind": "Deployment",
                                             "name": by_kind("Deployment")["metadata"]["name"]}
    (metric,) = hpa["spec"]["metrics"]
    name = metric["pods"]["metric"]["name"]
    rules = yaml.safe_load((K8S / "prometheus-adapter-rules.yaml").read_text())["rules"]["custom"]
    (rule,) = rules
    assert rule["name"]["as"] == name and name in rule["seriesQuery"]
    exported = generate_latest(Metrics().registry).decode()
    assert re.search(rf"^# TYPE {name} gauge$", exported, re.M), f"/metrics has no gauge {name}"
    # the target (frames waiting per pod) lies below the queue bound at which a replica refuses with 503
    assert 0 < float(metric["pods"]["target"]["averageValue"]) < Settings().max_queue
