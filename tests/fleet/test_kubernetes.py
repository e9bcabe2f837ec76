"""deploy/kubernetes.yaml played for real with podman's Kubernetes engine (``podman kube play``),
on the service image: collected only with ``--container IMAGE`` (.ci/run's Kubernetes step).

The manifest is played as it is, but for two values: the container's image (the image under
test instead of the registry name the file carries) and the Deployment's name (so that the
pods of a test run never meet pods someone else played from the same file). The test checks
that those are the only lines that differ.

What podman 4.3's engine does with the file, and so what this test can and cannot catch:

* the Deployment: podman makes one pod per replica (``NAME-pod-0`` ...), each with its own
  network namespace on podman's kube network; it applies the image, the environment, the
  user and group, dropped capabilities and the CPU and memory limits, and turns the
  liveness probe into the container's health check (run by podman only on request without
  systemd; its httpGet becomes a curl inside the container, which the slim image does not
  have). It does not run the startup or readiness probes, roll updates, or restart pods.
  So the test probes each pod itself, as the kubelet would: the manifest's startup,
  readiness and liveness requests (path and port as written) from the host to the pod's
  address, until they pass; then it solves through every pod, over HTTP and WebSocket.
* the Service and the PodDisruptionBudget: podman ignores both. The test checks what a
  cluster would rely on instead: their selectors match the pods' labels, the Service's
  target port is the port the probes use and the image listens on, and the budget leaves
  a replica to disrupt.
"""
from __future__ import annotations

import importlib.util
import json
import re
import time
import uuid
from pathlib import Path

import httpx
import pytest
from websockets.sync.client import connect

PROJECT = Path(__file__).resolve().parents[2]
MANIFEST = PROJECT / "deploy" / "kubernetes.yaml"
PODMAN_MODULE = PROJECT / "tests" / "container" / "iik_podman.py"
READY_TIMEOUT = 180.0  # a pod's probes must pass within this (a bound against hanging)

yaml = pytest.importorskip("yaml", reason="PyYAML (installed with the test extra's schemathesis)")


def iik_podman():
    """tests/container/iik_podman.py, loaded by path as the service suite loads it."""
    import sys

    module = sys.modules.get("iik_podman")
    if module is None:
        spec = importlib.util.spec_from_file_location("iik_podman", PODMAN_MODULE)
        module = importlib.util.module_from_spec(spec)
        sys.modules["iik_podman"] = module
        spec.loader.exec_module(module)
    return module


def documents(text: str) -> dict:
    return {doc["kind"]: doc for doc in yaml.safe_load_all(text) if doc}


@pytest.fixture(scope="module")
def image(request) -> str:
    name = request.config.getoption("container")
    problem = iik_podman().problem(name)
    if problem:
        pytest.fail(f"--container {name}: {problem}", pytrace=False)
    return name


@pytest.fixture(scope="module")
def manifest() -> dict:
    return documents(MANIFEST.read_text())


@pytest.fixture(scope="module")
def played(image, manifest, tmp_path_factory):
    """The manifest played (image and Deployment name replaced); ``kube down`` at the end."""
    podman = iik_podman()
    name = f"iik-pose-test-{uuid.uuid4().hex[:8]}"
    original = MANIFEST.read_text()
    text = re.sub(r"(?m)^(\s+image:) \S+.*$", rf"\1 {image}", original, count=1)
    text = re.sub(r"(?m)^(  name:) iik-pose$", rf"\1 {name}", text, count=1)  # the Deployment's, the first
    changed = [(a, b) for a, b in zip(original.splitlines(), text.splitlines()) if a != b]
    assert len(changed) == 2 and "image:" in changed[1][0] and changed[0][0].strip() == "name: iik-pose", changed
    path = tmp_path_factory.mktemp("kube") / "kubernetes.yaml"
    path.write_text(text)
    try:
        done = podman.podman("kube", "play", "--build=false", str(path), check=False, timeout=300)
        assert done.returncode == 0, f"podman kube play {MANIFEST} failed:\n{done.stdout}\n{done.stderr}"
        yield name, path
    finally:
        podman.podman("kube", "down", str(path), check=False, timeout=300)


def pod_containers(name: str) -> list[dict]:
    """The service container of each pod podman made from the Deployment, by pod name."""
    podman = iik_podman()
    pods = json.loads(podman.podman("pod", "ps", "--filter", f"name={name}-pod", "--format", "json").stdout or "[]")
    found = []
    for pod in sorted(pods, key=lambda p: p["Name"]):
        container = f"{pod['Name']}-iik"
        inspect = json.loads(podman.podman("inspect", "--type", "container", container).stdout)[0]
        found.append(inspect)
    return found


def address(container: dict) -> str:
    networks = container["NetworkSettings"]["Networks"]
    addresses = [n["IPAddress"] for n in networks.values() if n.get("IPAddress")]
    assert addresses, f"{container['Name']} has no address on podman's network"
    return addresses[0]


def probe(url: str) -> int | None:
    try:
        return httpx.get(url, timeout=2).status_code
    except httpx.TransportError:
        return None


def test_the_manifest_is_consistent_where_podman_does_not_look(manifest, image):
    deployment, service, budget = manifest["Deployment"], manifest["Service"], manifest["PodDisruptionBudget"]
    labels = deployment["spec"]["template"]["metadata"]["labels"]
    assert deployment["spec"]["selector"]["matchLabels"].items() <= labels.items()
    assert service["spec"]["selector"].items() <= labels.items()
    assert budget["spec"]["selector"]["matchLabels"].items() <= labels.items()
    replicas = deployment["spec"]["replicas"]
    assert replicas == 3 and budget["spec"]["minAvailable"] < replicas

    container = deployment["spec"]["template"]["spec"]["containers"][0]
    env = dict(line.split("=", 1) for line in iik_podman().podman(
        "image", "inspect", image, "--format", "{{range .Config.Env}}{{println .}}{{end}}").stdout.split())
    port = int(env["IIK_PORT"])
    probes = {kind: container[kind]["httpGet"] for kind in ("startupProbe", "readinessProbe", "livenessProbe")}
    assert {kind: p["port"] for kind, p in probes.items()} == dict.fromkeys(probes, port)
    assert probes["readinessProbe"]["path"] == "/readyz"
    assert probes["startupProbe"]["path"] == probes["livenessProbe"]["path"] == "/healthz"
    assert [p["targetPort"] for p in service["spec"]["ports"]] == [port]
    pod_spec = deployment["spec"]["template"]["spec"]
    assert pod_spec["securityContext"]["runAsUser"] == 10001
    # The preStop pause and the server's shutdown both fit in the grace period.
    pause = int(container["lifecycle"]["preStop"]["exec"]["command"][-1])
    assert pod_spec["terminationGracePeriodSeconds"] > pause + 10


def test_kube_play_brings_every_pod_to_ready_and_they_answer(played, manifest, image):
    name, _ = played
    deployment = manifest["Deployment"]
    spec = deployment["spec"]["template"]["spec"]
    declared = spec["containers"][0]
    containers = pod_containers(name)
    # podman 4.3 makes one pod per replica.
    assert len(containers) == deployment["spec"]["replicas"], [c["Name"] for c in containers]

    answers = []
    for container in containers:
        assert container["State"]["Running"], container["State"]
        assert container["Config"]["User"].split(":")[0] == str(spec["securityContext"]["runAsUser"])
        env = dict(item.split("=", 1) for item in container["Config"]["Env"])
        assert {e["name"]: e["value"] for e in declared["env"]}.items() <= env.items()
        # The liveness probe, as podman turned it into the container's health check: the
        # same request (a probe naming a port podman cannot resolve would check port 0).
        check = " ".join(container["Config"]["Healthcheck"]["Test"])
        live = declared["livenessProbe"]["httpGet"]
        assert f"http://localhost:{live['port']}{live['path']}" in check, check

        # The kubelet's part: startup, then readiness and liveness, from outside the pod.
        host = address(container)
        deadline = time.monotonic() + READY_TIMEOUT
        for kind in ("startupProbe", "readinessProbe", "livenessProbe"):
            get = declared[kind]["httpGet"]
            url = f"http://{host}:{get['port']}{get['path']}"
            while probe(url) != 200:
                if time.monotonic() > deadline:
                    logs = iik_podman().logs(container["Name"])
                    pytest.fail(f"{container['Name']}: {kind} {url} did not pass within {READY_TIMEOUT:.0f} s:\n{logs}")
                time.sleep(0.5)

        port = declared["readinessProbe"]["httpGet"]["port"]
        solved = httpx.post(f"http://{host}:{port}/v1/models/cmu/right_leg/solve",
                            json={"target": [-3.0, -14.0, 1.0], "refine": True}, timeout=30)
        assert solved.status_code == 200, solved.text
        answer = solved.json()
        assert answer["refined"] and answer["reachable"] and answer["error"] < 0.01
        with connect(f"ws://{host}:{port}/v1/stream") as ws:
            frames = []
            for frame in range(3):
                ws.send(json.dumps({"id": frame, "op": "solve", "model": "cmu/right_leg", "track": "foot",
                                    "target": [-3.0, -14.0, 1.0 + 0.05 * frame]}))
                frames.append(json.loads(ws.recv(timeout=30)))
        assert [f["id"] for f in frames] == [0, 1, 2]
        assert [f["result"]["tracked"] for f in frames] == [False, True, True]
        answers.append((answer["dofs"], [f["result"]["dofs"] for f in frames]))

        # IIK_LOG_FORMAT=json from the manifest: one JSON object per log line.
        lines = [line for line in iik_podman().logs(container["Name"]).splitlines() if line.startswith("{")]
        assert any("listening on" in json.loads(line)["message"] for line in lines)
    assert all(a == answers[0] for a in answers), "the replicas answer differently"


def test_kube_down_removes_the_pods(played):
    name, path = played
    podman = iik_podman()
    done = podman.podman("kube", "down", str(path), check=False, timeout=300)
    assert done.returncode == 0, done.stderr
    assert pod_containers(name) == []
