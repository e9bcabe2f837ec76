"""Running the service image with podman for the tests (the same settings as podman-env.sh).

No Docker engine and no systemd run on these machines: podman with the runc runtime, cgroupfs
and no default ulimits. Containers run on the host network (``--network=host``) so the tests
reach them on loopback like the venv server. Every container the tests start is named
``iik-test-*`` and labelled ``iik-test`` (value: ``$IIK_TEST_RUN``, else the pytest process id);
the tests remove each one they start. After a run that was killed outright,
``podman ps -a --filter label=iik-test`` lists any left behind.

The service suite (tests/service/conftest.py) and the container tests both use this module.
"""
from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import time
import uuid
from pathlib import Path

import httpx

PROJECT = Path(__file__).resolve().parents[2]
RUNC = os.environ.get("IIK_RUNC", "/usr/sbin/runc")
CONF = Path(os.environ.get("IIK_CONTAINER_CACHE", PROJECT / "build" / "container")) / "containers.conf"
CONF_TEXT = '[containers]\ndefault_ulimits = []\n[engine]\ncgroup_manager = "cgroupfs"\n'
# The label's value tells one run's containers from another's (CI sets IIK_TEST_RUN).
LABEL = f"iik-test={os.environ.get('IIK_TEST_RUN') or f'pid{os.getpid()}'}"
BUILD_HINT = "build it with: bash tests/container/build.sh"


class PodmanError(RuntimeError):
    pass


def _conf() -> Path:
    if not CONF.exists() or CONF.read_text() != CONF_TEXT:
        CONF.parent.mkdir(parents=True, exist_ok=True)
        partial = CONF.with_name(f"{CONF.name}.{os.getpid()}")
        partial.write_text(CONF_TEXT)
        partial.replace(CONF)  # atomic: another run may be reading it
    return CONF


def podman(*args: str, check: bool = True, timeout: float = 120) -> subprocess.CompletedProcess:
    """``podman --runtime runc ARGS`` with the machine's containers.conf; raises on failure if ``check``."""
    env = {**os.environ, "CONTAINERS_CONF": str(_conf())}
    done = subprocess.run(["podman", "--runtime", RUNC, *args], capture_output=True, text=True,
                          timeout=timeout, env=env)
    if check and done.returncode != 0:
        raise PodmanError(f"podman {' '.join(args)} failed ({done.returncode}): {done.stderr.strip()}")
    return done


def problem(image: str) -> str | None:
    """Why the container tests cannot run with ``image`` here, or None when they can."""
    if shutil.which("podman") is None:
        return "podman is not installed (apt-get install -y podman runc debootstrap)"
    if not os.access(RUNC, os.X_OK):
        return f"runc not found at {RUNC} (apt-get install -y runc, or set IIK_RUNC)"
    info = podman("info", check=False)
    if info.returncode != 0:
        return f"podman does not work here: {info.stderr.strip()}"
    if podman("image", "exists", image, check=False).returncode != 0:
        return f"image {image} not found; {BUILD_HINT}"
    return None


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def new_name() -> str:
    return f"iik-test-{uuid.uuid4().hex[:10]}"


def readable_by_all(models_dir: Path) -> None:
    """The container's user (uid 10001) must be able to read a mounted directory."""
    for path in [models_dir, *models_dir.rglob("*")]:
        path.chmod(0o755 if path.is_dir() else 0o644)


def run_container(image: str, port: int | None, models_dir: Path | None = None, *extra: str,
                  env: dict[str, str] | None = None, command: tuple[str, ...] = (),
                  name: str | None = None, network: str = "host") -> str:
    """Start ``image`` detached and return the container's name.

    ``port`` becomes ``IIK_PORT`` (None: the image's default, 8000); ``models_dir`` is mounted
    read-only at /models with ``IIK_MODELS_DIR=/models``; ``env`` adds variables; ``extra``
    are more ``podman run`` options; ``command`` follows the image's ``iik serve`` entrypoint.
    """
    name = name or new_name()
    args = ["run", "-d", "--name", name, "--label", LABEL, f"--network={network}", "--log-driver=k8s-file"]
    if port is not None:
        args += ["-e", f"IIK_PORT={port}"]
    if models_dir is not None:
        readable_by_all(models_dir)
        args += ["-v", f"{models_dir}:/models:ro", "-e", "IIK_MODELS_DIR=/models"]
    for key, value in (env or {}).items():
        args += ["-e", f"{key}={value}"]
    podman(*args, *extra, image, *command)
    return name


def state(name: str) -> dict:
    """The container's ``State`` (Status, Running, ExitCode, ...); {} when there is no such container."""
    done = podman("inspect", "--type", "container", "--format", "{{json .State}}", name, check=False)
    return json.loads(done.stdout) if done.returncode == 0 and done.stdout.strip() else {}


def running(name: str) -> bool:
    return bool(state(name).get("Running"))


def wait_ready(url: str, name: str, timeout: float = 180) -> None:
    """Poll ``url``/healthz until it answers 200; raises (with the log) if the container exits or times out."""
    deadline = time.monotonic() + timeout
    next_state_check = 0.0
    while time.monotonic() < deadline:
        try:
            if httpx.get(url + "/healthz", timeout=2).status_code == 200:
                return
        except httpx.TransportError:
            pass
        if time.monotonic() >= next_state_check:
            current = state(name)
            if not current.get("Running"):
                raise PodmanError(f"container {name} is {current.get('Status', 'gone')} "
                                  f"(exit code {current.get('ExitCode')}):\n{logs(name)}")
            next_state_check = time.monotonic() + 1.0
        time.sleep(0.2)
    raise PodmanError(f"container {name} was not ready after {timeout:.0f} s:\n{logs(name)}")


def logs(name: str) -> str:
    """The container's output (``podman logs``): stdout and stderr as the server wrote them."""
    done = podman("logs", name, check=False)
    return done.stdout + done.stderr


def stop(name: str, timeout: int = 10) -> float:
    """``podman stop`` (SIGTERM, SIGKILL after ``timeout`` s); returns the seconds it took."""
    started = time.monotonic()
    podman("stop", "-t", str(timeout), name, timeout=timeout + 60)
    return time.monotonic() - started


def remove(name: str) -> None:
    """Stop (SIGTERM, then SIGKILL after 5 s) and remove the container; quiet when it is gone."""
    podman("rm", "-f", "-t", "5", name, check=False, timeout=90)
