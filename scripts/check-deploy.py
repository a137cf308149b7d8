#!/usr/bin/env python3
"""Offline checks of deploy/: every Kubernetes manifest against the Kubernetes schemas (kubernetes-validate,
strict: unknown fields are errors), and the manifests and compose file against the server itself: every
CAC_* variable they set is a flag of `cac-server` (crates/server/src/config.rs), the container ports are
the ports of the configured addresses, the probes name routes the server serves, and the termination grace
period covers preStop + drain + grace. Run by .ci/run; needs kubernetes-validate (scripts/check-deploy.sh
installs it)."""
import re
import subprocess
import sys
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parent.parent
K8S = ROOT / "deploy" / "k8s"
KUBERNETES_VERSION = "1.33.0"
errors = []


def fail(msg):
    errors.append(msg)


flags = set(re.findall(r'env = "(CAC_[A-Z0-9_]+)"', (ROOT / "crates/server/src/config.rs").read_text()))
routes = set(re.findall(r'\.add\("get", "([^"]+)"', (ROOT / "crates/server/src/transport/http.rs").read_text()))

kustomization = yaml.safe_load((K8S / "kustomization.yaml").read_text())
docs = {}
for name in kustomization["resources"]:
    path = K8S / name
    if not path.exists():
        fail(f"kustomization.yaml lists {name}, which does not exist")
        continue
    run = subprocess.run(
        [sys.executable, "-m", "kubernetes_validate", "--strict", "--quiet", "-k", KUBERNETES_VERSION, str(path)],
        capture_output=True,
        text=True,
    )
    if run.returncode != 0:
        fail(f"{name} does not validate against Kubernetes {KUBERNETES_VERSION}:\n{run.stdout}{run.stderr}")
    for doc in yaml.safe_load_all(path.read_text()):
        if doc:
            docs[(doc["kind"], doc["metadata"]["name"])] = doc
listed = {p.name for p in K8S.glob("*.yaml")} - {"kustomization.yaml"}
for extra in sorted(listed - set(kustomization["resources"])):
    fail(f"{extra} is not listed in kustomization.yaml")

config = docs[("ConfigMap", "cac-server")]["data"]
secret = docs[("Secret", "cac-server")]["stringData"]
deployment = docs[("Deployment", "cac-server")]
pod = deployment["spec"]["template"]["spec"]
container = pod["containers"][0]
env_names = set(config) | set(secret) | {e["name"] for e in container.get("env", [])}
for n in sorted(env_names - flags):
    fail(f"deploy/k8s sets {n}, which is not a cac-server flag")
for n in ("CAC_DATABASE_URL", "CAC_ADMIN_TOKEN", "CAC_INGEST_TOKEN"):
    if n not in secret:
        fail(f"{n} belongs in the Secret")
    if n in config:
        fail(f"{n} is a secret and must not be in the ConfigMap")

ports = {p["name"]: p["containerPort"] for p in container["ports"]}
for var, port_name in (("CAC_HTTP_ADDR", "http"), ("CAC_GRPC_ADDR", "grpc"), ("CAC_ADMIN_ADDR", "admin")):
    addr = config.get(var, "")
    if not addr.endswith(f":{ports.get(port_name)}"):
        fail(f"{var}={addr!r} does not listen on the container port {port_name}={ports.get(port_name)}")
for probe in ("readinessProbe", "livenessProbe", "startupProbe"):
    get = container.get(probe, {}).get("httpGet", {})
    if get.get("path") not in routes:
        fail(f"{probe} asks for {get.get('path')!r}, which the server does not serve ({sorted(routes)})")
    if get.get("port") != "http":
        fail(f"{probe} must probe the http port")
if container["readinessProbe"]["httpGet"]["path"] != "/readyz" or container["livenessProbe"]["httpGet"]["path"] != "/healthz":
    fail("readiness must be /readyz and liveness /healthz")

pre_stop = container.get("lifecycle", {}).get("preStop", {}).get("sleep", {}).get("seconds", 0)
drain = int(config.get("CAC_SHUTDOWN_DRAIN_SECS", 5))
grace = int(config.get("CAC_SHUTDOWN_GRACE_SECS", 10))
if pod.get("terminationGracePeriodSeconds", 30) <= pre_stop + drain + grace:
    fail(f"terminationGracePeriodSeconds must exceed preStop {pre_stop} + drain {drain} + grace {grace}")

security = container.get("securityContext", {})
if not security.get("readOnlyRootFilesystem") or not pod.get("securityContext", {}).get("runAsNonRoot"):
    fail("the container must run as non-root with a read-only root file system")
mounts = {m["mountPath"] for m in container.get("volumeMounts", [])}
for var in ("CAC_MODEL_DIR", "CAC_DATA_DIR"):
    if config.get(var) not in mounts:
        fail(f"{var}={config.get(var)!r} must be a mounted (writable) volume under the read-only root")

admin_service = docs[("Service", "cac-server-admin")]
if admin_service["spec"].get("type", "ClusterIP") != "ClusterIP":
    fail("the admin Service must stay inside the cluster (ClusterIP)")
if any(p.get("targetPort") == "admin" for p in docs[("Service", "cac-server")]["spec"]["ports"]):
    fail("the public Service must not expose the admin port")

compose = yaml.safe_load((ROOT / "deploy" / "compose.yaml").read_text())
for name, service in compose["services"].items():
    for n in service.get("environment", {}):
        if n.startswith("CAC_") and n not in flags:
            fail(f"compose service {name} sets {n}, which is not a cac-server flag")

if errors:
    print("deploy/ checks failed:", *errors, sep="\n- ", file=sys.stderr)
    sys.exit(1)
print(f"deploy/: {len(docs)} Kubernetes resources valid against {KUBERNETES_VERSION}; flags, ports, probes and "
      f"shutdown timing match the server; compose.yaml names only real flags")
