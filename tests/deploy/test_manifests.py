"""deploy/: the Kubernetes manifests against the Kubernetes schemas, and what they must say for this service."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
import yaml

pytestmark = pytest.mark.deploy

DEPLOY = Path(__file__).resolve().parents[2] / "deploy"
MANIFESTS = sorted((DEPLOY / "k8s").glob("*.yaml"))
RESOURCES = [m for m in MANIFESTS if m.name != "kustomization.yaml"]


def documents(name: str) -> list[dict]:
    return list(yaml.safe_load_all((DEPLOY / "k8s" / name).read_text()))


def test_every_manifest_passes_strict_schema_validation():
    result = subprocess.run([sys.executable, "-m", "kubernetes_validate", "--strict", *map(str, RESOURCES)],
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stdout + result.stderr
    assert result.stdout.count("passed") == sum(len(documents(m.name)) for m in RESOURCES)


def test_the_kustomization_lists_every_resource():
    (kustomization,) = documents("kustomization.yaml")
    assert sorted(kustomization["resources"]) == sorted(m.name for m in RESOURCES)


def test_the_deployment_probes_drains_and_runs_locked_down():
    (deployment,) = documents("deployment.yaml")
    pod = deployment["spec"]["template"]["spec"]
    (container,) = pod["containers"]
    assert container["readinessProbe"]["httpGet"]["path"] == "/readyz"
    assert container["livenessProbe"]["httpGet"]["path"] == "/healthz"
    assert container["lifecycle"]["preStop"] and pod["terminationGracePeriodSeconds"] > 10
    assert container["resources"]["requests"] and container["resources"]["limits"]
    security = container["securityContext"]
    assert security["readOnlyRootFilesystem"] and not security["allowPrivilegeEscalation"]
    assert pod["securityContext"]["runAsNonRoot"] and pod["securityContext"]["runAsUser"] != 0
    env = {e["name"]: e.get("value") for e in container["env"]}
    redis_service = next(d for d in documents("redis.yaml") if d["kind"] == "Service")["metadata"]["name"]
    assert env["MGCN_SESSION_STORE"].startswith(f"redis://{redis_service}:")  # the Redis dependency, wired


def test_compose_runs_replicas_redis_and_the_balancer():
    compose = yaml.safe_load((DEPLOY / "compose.yaml").read_text())
    services = compose["services"]
    assert {"redis", "mgcn-1", "mgcn-2", "balancer"} <= set(services)
    assert services["mgcn-1"]["environment"]["MGCN_SESSION_STORE"] == "redis://redis:6379/0"
    balancer = services["balancer"]["environment"]
    assert balancer["MGCN_REPLICA_1"] == "mgcn-1:8000" and balancer["MGCN_REPLICA_2"] == "mgcn-2:8000"
