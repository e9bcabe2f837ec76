"""The service image as a studio runs it: user, health check, models, settings, shutdown.

Collected only with ``--container IMAGE``. Each test starts its own containers (podman, host
network, a free port) and removes them afterwards; the service suite itself runs against the
image too (tests/service with the same option).
"""
from __future__ import annotations

import hashlib
import json
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

import httpx
import numpy as np
import pytest
from websockets.sync.client import connect

import iik_podman as pod
from iik_core.model_file import load_model
from iik_core.serialize import solution_to_dict
from iik_core.solver import Solver

SHIPPED = pod.PROJECT / "models"
# Every model file the project ships (models/SKELETON/LIMB.iikm), as the image must serve them.
SHIPPED_IDS = sorted(f"{p.parent.name}/{p.stem}" for p in SHIPPED.glob("*/*.iikm"))
assert len(SHIPPED_IDS) >= 8, f"expected the shipped models under {SHIPPED}"
IMAGE_MODELS_DIR = "/opt/iik/models"
UID = 10001
STOP_TIMEOUT = 10  # podman stop's grace period before SIGKILL (exit code 137)


@dataclass
class Running:
    name: str
    url: str

    def log(self) -> str:
        return pod.logs(self.name)

    def state(self) -> dict:
        return pod.state(self.name)


@pytest.fixture
def start(image):
    """``start(models_dir=None, *podman_options, env=..., command=..., ready=True)``: a container of the image."""
    names: list[str] = []

    def _start(models_dir: Path | None = None, *extra: str, env: dict | None = None,
               command: tuple[str, ...] = (), ready: bool = True, publish: bool = False) -> Running:
        name = pod.new_name()
        names.append(name)
        port = pod.free_port()
        if publish:  # as `docker run -p`: bridge network, the image's own port 8000
            pod.run_container(image, None, models_dir, "-p", f"127.0.0.1:{port}:8000", *extra, env=env,
                              command=command, name=name, network="bridge")
        else:
            pod.run_container(image, port, models_dir, *extra, env=env, command=command, name=name)
        running = Running(name, f"http://127.0.0.1:{port}")
        if ready:
            pod.wait_ready(running.url, name)
        return running

    try:
        yield _start
    finally:
        for name in names:
            pod.remove(name)


@pytest.fixture(scope="module")
def default(image):
    """The image as shipped: no mount, default settings except the port (the host network is shared)."""
    name = pod.new_name()
    port = pod.free_port()
    try:
        pod.run_container(image, port, name=name)
        running = Running(name, f"http://127.0.0.1:{port}")
        pod.wait_ready(running.url, name)
        yield running
    finally:
        pod.remove(name)


def models_dir_with(root: Path, model_ids, broken: bool = True) -> Path:
    """A models directory of some shipped models, plus a truncated file and a badly named one."""
    models = root / "models"
    for model_id in model_ids:
        skeleton, limb = model_id.split("/")
        (models / skeleton).mkdir(parents=True, exist_ok=True)
        shutil.copy(SHIPPED / skeleton / f"{limb}.iikm", models / skeleton / f"{limb}.iikm")
    if broken:
        good = (SHIPPED / "cmu" / "left_leg.iikm").read_bytes()
        (models / "cmu").mkdir(parents=True, exist_ok=True)
        (models / "cmu" / "broken.iikm").write_bytes(good[: len(good) // 2])
        (models / "cmu" / "Bad Name.iikm").write_bytes(good)
    return models


def listed(url: str) -> list[str]:
    answer = httpx.get(url + "/v1/models", timeout=30)
    assert answer.status_code == 200, answer.text
    return sorted(m["id"] for m in answer.json()["models"])


def assert_solves_like_core(url: str, model_id: str) -> None:
    """One solve per model: the container answers what the project's core computes from the repo's file."""
    skeleton, limb = model_id.split("/")
    solver = Solver(load_model(SHIPPED / skeleton / f"{limb}.iikm"))
    target = solver.model.fk_table.end_effectors[7] * 1.01
    answer = httpx.post(f"{url}/v1/models/{model_id}/solve", json={"target": target.tolist(), "refine": True}, timeout=30)
    assert answer.status_code == 200, answer.text
    expected = solution_to_dict(solver.limb, solver.solve(target, refine=True))
    np.testing.assert_allclose(answer.json()["dofs"], expected["dofs"], rtol=1e-9, atol=1e-9)
    assert answer.json()["neuron"] == expected["neuron"]


def wait_exited(name: str, timeout: float = 60) -> dict:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        state = pod.state(name)
        if state and not state.get("Running") and state.get("Status") in ("exited", "stopped"):
            return state
        time.sleep(0.3)
    pytest.fail(f"container {name} still runs after {timeout:.0f} s:\n{pod.logs(name)}")


# --- the image ---------------------------------------------------------------------------------


def test_image_configuration(image):
    inspected = json.loads(pod.podman("image", "inspect", image).stdout)[0]
    config = inspected["Config"]
    assert config["User"] == "iik"
    assert config["Entrypoint"] == ["iik", "serve"]
    env = dict(item.split("=", 1) for item in config["Env"])
    assert env["IIK_MODELS_DIR"] == IMAGE_MODELS_DIR
    assert env["IIK_HOST"] == "0.0.0.0" and env["IIK_PORT"] == "8000"
    assert "8000/tcp" in config["ExposedPorts"]
    # Kept only in Docker format (`podman build --format docker`); OCI images drop it.
    health = inspected.get("Healthcheck") or {}
    assert any("/healthz" in part for part in health.get("Test", [])), inspected


def test_runs_as_non_root(default):
    assert pod.podman("exec", default.name, "id", "-u").stdout.strip() == str(UID)
    # The server itself (PID 1, the exec-form entrypoint), not just a shell started by exec.
    status = pod.podman("exec", default.name, "cat", "/proc/1/status").stdout
    uids = next(line for line in status.splitlines() if line.startswith("Uid:")).split()[1:]
    assert uids == [str(UID)] * 4
    cmdline = pod.podman("exec", default.name, "cat", "/proc/1/cmdline").stdout.split("\0")
    assert cmdline[-3:] == ["/opt/venv/bin/iik", "serve", ""]
    users = pod.podman("top", default.name, "user").stdout.split()[1:]  # the server and its heavy-work processes
    assert users and set(users) == {"iik"}, users


def test_health_check_passes(default):
    check = pod.podman("healthcheck", "run", default.name, check=False)
    assert check.returncode == 0, check.stdout + check.stderr
    state = default.state()
    health = state.get("Health") or state.get("Healthcheck") or {}
    assert health.get("Status") == "healthy", state


def test_health_check_fails_when_the_server_does_not_answer(start):
    running = start()
    pod.podman("kill", "--signal", "STOP", running.name)  # the server hangs; the container still runs
    try:
        check = pod.podman("healthcheck", "run", running.name, check=False, timeout=60)
        assert check.returncode != 0 and "unhealthy" in check.stdout + check.stderr
    finally:
        pod.podman("kill", "--signal", "CONT", running.name)
    assert pod.podman("healthcheck", "run", running.name, check=False).returncode == 0


def test_image_ships_the_projects_models_and_serves_them(default):
    assert listed(default.url) == SHIPPED_IDS
    log = default.log()
    assert f"{len(SHIPPED_IDS)} model(s) ready from {IMAGE_MODELS_DIR}" in log and "0 file(s) skipped" in log
    assert f"listening on http://0.0.0.0:{default.url.rsplit(':', 1)[1]} (1 worker)" in log
    # Byte for byte the repository's model files, and nothing else under the models directory.
    paths = [f"{IMAGE_MODELS_DIR}/{model_id}.iikm" for model_id in SHIPPED_IDS]
    sums = pod.podman("exec", default.name, "sha256sum", *paths).stdout.split()
    assert sums[0::2] == [hashlib.sha256((SHIPPED / f"{m}.iikm").read_bytes()).hexdigest() for m in SHIPPED_IDS]
    files = pod.podman("exec", default.name, "find", IMAGE_MODELS_DIR, "-type", "f").stdout.split()
    assert sorted(files) == sorted(paths)
    for model_id in SHIPPED_IDS:
        assert_solves_like_core(default.url, model_id)


# --- models mounted from outside -----------------------------------------------------------------


def test_mounted_models_dir_replaces_the_defaults(start, tmp_path):
    mounted = ["cmu/right_arm", "deepmimic/left_leg"]
    running = start(models_dir_with(tmp_path, mounted))
    assert listed(running.url) == mounted
    assert httpx.get(running.url + "/v1/models/cmu/right_leg").status_code == 404  # a default, not mounted
    for model_id in mounted:
        assert_solves_like_core(running.url, model_id)


def test_bad_model_file_is_skipped_with_a_log_line(start, tmp_path):
    running = start(models_dir_with(tmp_path, ["cmu/right_leg", "deepmimic/right_leg"]))
    log = running.log()
    assert "skipped model file /models/cmu/broken.iikm: checksum mismatch" in log
    assert "Bad Name.iikm: cmu/Bad Name is not a valid model id" in log
    assert "2 model(s) ready from /models" in log and "2 file(s) skipped" in log
    assert listed(running.url) == ["cmu/right_leg", "deepmimic/right_leg"]
    assert httpx.get(running.url + "/v1/models/cmu/broken").status_code == 404
    for model_id in ("cmu/right_leg", "deepmimic/right_leg"):
        assert_solves_like_core(running.url, model_id)
    assert httpx.get(running.url + "/healthz").status_code == 200


# --- settings --------------------------------------------------------------------------------------


def test_settings_come_from_environment_variables(start):
    running = start(env={"IIK_BATCH_LIMIT": "5", "IIK_CORS_ORIGINS": "https://game.example",
                         "IIK_ACCESS_LOG": "true"})
    batch = running.url + "/v1/models/cmu/right_leg/solve/batch"
    too_many = httpx.post(batch, json={"targets": [[1, -14, 2]] * 6})
    assert too_many.status_code == 413 and "limit of 5" in too_many.json()["error"]["message"]
    assert httpx.post(batch, json={"targets": [[1, -14, 2]] * 5}).status_code == 200
    preflight = httpx.options(running.url + "/v1/models/cmu/right_leg/solve", headers={
        "Origin": "https://game.example", "Access-Control-Request-Method": "POST"})
    assert preflight.headers.get("access-control-allow-origin") == "https://game.example"
    assert '"POST /v1/models/cmu/right_leg/solve/batch HTTP/1.1" 413' in running.log()


@pytest.mark.parametrize("env, words", [
    ({"IIK_BATCH_LIMIT": "0"}, "IIK_BATCH_LIMIT"),
    ({"IIK_MODELS_DIR": "/nowhere"}, "models directory /nowhere does not exist"),
])
def test_bad_setting_stops_the_container_with_one_line(start, env, words):
    running = start(env=env, ready=False)
    state = wait_exited(running.name)
    assert state["ExitCode"] != 0
    lines = running.log().strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("iik serve: ") and words in lines[0], lines


def test_several_workers_in_one_container(start):
    running = start(command=("--workers", "2"))
    # /healthz answers once the first worker is up; wait (bounded) for both workers (the parent
    # loads no models).
    deadline = time.monotonic() + 180
    while running.log().count("model(s) ready from") < 2 and time.monotonic() < deadline:
        time.sleep(0.3)
    with httpx.Client(base_url=running.url) as client:
        for _ in range(10):
            answer = client.post("/v1/models/cmu/left_arm/solve", json={"target": [0.0, -7.0, 0.5]},
                                 headers={"connection": "close"})
            assert answer.status_code == 200
    assert running.log().count("model(s) ready from") == 2  # each worker; the parent loads none
    seconds = pod.stop(running.name, timeout=STOP_TIMEOUT)
    assert seconds < STOP_TIMEOUT / 2 and running.state()["ExitCode"] in (0, 143), running.log()


# --- how it runs -----------------------------------------------------------------------------------


def test_stops_cleanly_on_sigterm(start):
    """`podman stop` (SIGTERM) with a WebSocket client connected: uvicorn shuts down, exit code 0."""
    running = start()
    with connect(running.url.replace("http", "ws") + "/v1/stream", open_timeout=30) as ws:
        ws.send(json.dumps({"id": 1, "op": "solve", "model": "cmu/right_leg", "target": [1.5, -14.0, 2.0]}))
        assert "result" in json.loads(ws.recv(timeout=30))
        seconds = pod.stop(running.name, timeout=STOP_TIMEOUT)
    state = running.state()
    assert state["Status"] == "exited"
    # 0 is uvicorn's graceful shutdown; 143 would be death by SIGTERM; 137 means SIGKILL after the grace period.
    assert state["ExitCode"] in (0, 143), running.log()
    assert seconds < STOP_TIMEOUT / 2, f"podman stop took {seconds:.1f} s"
    assert "Finished server process" in running.log()


def test_published_port_like_docker_run(start):
    """`-p HOST:8000` on podman's bridge network: the image's defaults (0.0.0.0:8000) reach the host."""
    running = start(publish=True)
    assert listed(running.url) == SHIPPED_IDS
    assert "listening on http://0.0.0.0:8000 (1 worker)" in running.log()
