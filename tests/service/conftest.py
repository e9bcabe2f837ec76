"""Fixtures for the service tests: a REAL server, reached over loopback.

By default a session starts ``iik serve`` as a subprocess on a free port with its own models
directory: three shipped model files copied into a temporary directory, plus files that must
be skipped (a corrupt one, one with an invalid name). Readiness is awaited by polling
``/healthz``; the server is always terminated at the end, and its log is printed when a test
failed.

With ``--container IMAGE`` (the README's section on the service image) the server under test is that image instead,
started with podman on the host network and a free port, the same test models directory
mounted read-only at /models (``IIK_MODELS_DIR=/models``) and ``IIK_HOST=127.0.0.1`` (on the
host network the default 0.0.0.0 would expose it on every interface of the machine). Its log is
``podman logs``; the container is removed at the end, whatever happened. Every test runs against
it, those reading the server's log and models directory (``local_server``) included.

With ``IIK_TEST_SERVER_URL`` set, the tests talk to that server instead. It must serve the
shipped models with default settings. Skipped then, because they read the test server's own
models directory or log (they use the ``local_server`` fixture):
``test_start_up_logs_models_and_skipped_files``, ``test_skipped_files_are_not_listed`` and
``test_no_access_log_by_default``.

In every mode the tests of the ``iik serve`` command itself (``launch``, ``run_iik``) start
local processes: they test the command, not the server under test.
"""
from __future__ import annotations

import importlib.util
import os
import shutil
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import httpx
import pytest

from iik_core.model_file import load_model
from iik_core.solver import Solver

PROJECT = Path(__file__).resolve().parents[2]
SHIPPED = PROJECT / "models"
TEST_MODELS = ("cmu/right_leg", "cmu/left_arm", "deepmimic/right_leg")
REMOTE_URL = os.environ.get("IIK_TEST_SERVER_URL", "").rstrip("/")
STARTUP_TIMEOUT = 600.0  # a first start on a fresh machine compiles the numerical kernels (minutes on 2 busy cores)
IIK = Path(sys.executable).with_name("iik")

LOCAL_ONLY = "needs the server started by the tests (its models directory and log), not IIK_TEST_SERVER_URL"
CONTAINER_MODELS_DIR = Path("/models")  # where the container sees the mounted test models
PODMAN_HELPERS = PROJECT / "tests" / "container" / "iik_podman.py"


def podman_helpers():
    """tests/container/iik_podman.py (loaded by path: tests/container need not be on sys.path)."""
    module = sys.modules.get("iik_podman")
    if module is None:
        spec = importlib.util.spec_from_file_location("iik_podman", PODMAN_HELPERS)
        module = importlib.util.module_from_spec(spec)
        sys.modules["iik_podman"] = module  # the container tests' `import iik_podman` finds the same module
        try:
            spec.loader.exec_module(module)
        except BaseException:
            del sys.modules["iik_podman"]
            raise
    return module


@dataclass
class Server:
    url: str
    process: subprocess.Popen | None = None  # a local `iik serve`
    log_path: Path | None = None
    models_dir: Path | None = None  # the models directory as the server sees it (/models in a container)
    container: str | None = None  # the podman container's name

    @property
    def ws_url(self) -> str:
        return "ws" + self.url.removeprefix("http") + "/v1/stream"

    @property
    def started_by_tests(self) -> bool:
        return self.process is not None or self.container is not None

    def log(self) -> str:
        if self.container is not None:
            return podman_helpers().logs(self.container)
        return self.log_path.read_text(errors="replace") if self.log_path else ""


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def iik_command() -> list[str]:
    return [str(IIK)] if IIK.exists() else [sys.executable, "-m", "iik_core.cli"]


def make_models_dir(root: Path) -> Path:
    models = root / "models"
    for model_id in TEST_MODELS:
        skeleton, limb = model_id.split("/")
        (models / skeleton).mkdir(parents=True, exist_ok=True)
        shutil.copy(SHIPPED / skeleton / f"{limb}.iikm", models / skeleton / f"{limb}.iikm")
    # Must be skipped, each with its reason in the log: a truncated file and a bad id.
    good = (SHIPPED / "cmu" / "left_leg.iikm").read_bytes()
    (models / "cmu" / "broken.iikm").write_bytes(good[: len(good) // 2])
    (models / "cmu" / "Bad Name.iikm").write_bytes(good)
    return models


def start_server(models_dir: Path, log_path: Path, *extra: str, env: dict | None = None,
                 prefix: tuple[str, ...] = (), preexec_fn=None, warm: bool = True) -> Server:
    """``iik serve`` on a free port; ``prefix`` runs it under another command (e.g. setpriv),
    ``preexec_fn`` runs in the child before it starts (e.g. to set resource limits). With
    ``warm`` (the default) it returns once the server's background warm-up is over, as if every
    kernel had been compiled before serving; else as soon as it answers."""
    port = free_port()
    log = log_path.open("wb")
    process = subprocess.Popen(
        [*prefix, *iik_command(), "serve", "--models-dir", str(models_dir), "--port", str(port), *extra],
        stdout=log, stderr=subprocess.STDOUT, env={**os.environ, **(env or {})}, cwd=models_dir.parent,
        preexec_fn=preexec_fn,
    )
    log.close()
    server = Server(f"http://127.0.0.1:{port}", process, log_path, models_dir)
    wait_ready(server)
    if warm:
        wait_warm(server)
    return server


def wait_warm(server: Server, timeout: float = STARTUP_TIMEOUT) -> None:
    """Until ``/readyz`` lists no step still warming (see service/routes/health.py); a server
    with no model (503) has nothing to warm."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        ready = httpx.get(server.url + "/readyz", timeout=10)
        if ready.status_code != 200 or "warming" not in ready.json():
            return
        time.sleep(0.2)
    stop_server(server)
    pytest.fail(f"iik serve was still warming up after {timeout:.0f} s:\n{server.log()}")


def wait_ready(server: Server, timeout: float = STARTUP_TIMEOUT) -> None:
    if server.container is not None:
        try:
            podman_helpers().wait_ready(server.url, server.container, timeout)
        except RuntimeError as err:
            pytest.fail(str(err))
        return
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if server.process is not None and server.process.poll() is not None:
            stop_server(server)
            pytest.fail(f"iik serve exited with {server.process.returncode}:\n{server.log()}")
        try:
            if httpx.get(server.url + "/healthz", timeout=2).status_code == 200:
                return
        except httpx.TransportError:
            pass
        time.sleep(0.2)
    stop_server(server)
    pytest.fail(f"iik serve was not ready after {timeout:.0f} s:\n{server.log()}")


def stop_server(server: Server) -> None:
    process = server.process
    if process is None or process.poll() is not None:
        return
    process.terminate()
    try:
        process.wait(timeout=20)
    except subprocess.TimeoutExpired:
        process.kill()
        process.wait(timeout=10)


def serve_for_tests(root: Path, request, env: dict | None = None):
    """A local ``iik serve`` on the test models under ``root``, for other test folders' fixtures
    (``yield from``): stopped at the end, its log printed when a test failed."""
    started = start_server(make_models_dir(root), root / "server.log", env=env)
    try:
        yield started
    finally:
        stop_server(started)
        if request.session.testsfailed:
            sys.stderr.write(f"\n----- iik serve log ({started.log_path}) -----\n{started.log()}\n")


def container_server(image: str, models_dir: Path, request):
    """The image as the server under test (see the module's docstring); removed when done."""
    podman = podman_helpers()
    problem = podman.problem(image)
    if problem:
        pytest.fail(f"--container {image}: {problem}", pytrace=False)
    name = podman.new_name()
    port = free_port()
    try:
        podman.run_container(image, port, models_dir, env={"IIK_HOST": "127.0.0.1"}, name=name)
        started = Server(f"http://127.0.0.1:{port}", models_dir=CONTAINER_MODELS_DIR, container=name)
        wait_ready(started)
        wait_warm(started)
        yield started
        if request.session.testsfailed:
            sys.stderr.write(f"\n----- podman logs {name} ({image}) -----\n{started.log()}\n")
    finally:  # also after a failed start, a failed test or Ctrl-C
        podman.remove(name)


@pytest.fixture(scope="session")
def server(tmp_path_factory, request) -> Server:
    image = request.config.getoption("container")
    if REMOTE_URL:
        if image:
            pytest.fail("IIK_TEST_SERVER_URL and --container both name a server under test; give one", pytrace=False)
        remote = Server(REMOTE_URL)
        wait_ready(remote, timeout=60)
        wait_warm(remote, timeout=60)
        yield remote
        return
    root = tmp_path_factory.mktemp("service")
    if image:
        yield from container_server(image, make_models_dir(root), request)
        return
    yield from serve_for_tests(root, request)


@pytest.fixture(scope="session")
def local_server(server) -> Server:
    """The server started by the tests, a local process or a container (skips for ``IIK_TEST_SERVER_URL``)."""
    if not server.started_by_tests:
        pytest.skip(LOCAL_ONLY)
    return server


@pytest.fixture(scope="session")
def http(server):
    with httpx.Client(base_url=server.url, timeout=60) as client:
        yield client


@pytest.fixture(scope="session")
def solvers() -> dict[str, Solver]:
    """The core, called directly on the same model files the server loaded."""
    out = {}
    for model_id in TEST_MODELS:
        skeleton, limb = model_id.split("/")
        out[model_id] = Solver(load_model(SHIPPED / skeleton / f"{limb}.iikm"))
    return out


def _assert_same(got, expected, path: str = "answer") -> None:
    """Equal structure, equal ints/bools/strings, floats equal to 1e-9 relative (JSON round trip).

    ``warnings`` is the service's own addition to an answer (a target far outside the limb's
    reach; the core knows nothing of it): where the core's answer has none, it may be present,
    as a list of messages. tests/service/test_scale.py checks when it is.
    """
    if isinstance(expected, dict):
        if isinstance(got, dict) and "warnings" in got and "warnings" not in expected:
            assert got["warnings"] and all(isinstance(w, str) and w for w in got["warnings"]), f"{path}.warnings"
            got = {k: v for k, v in got.items() if k != "warnings"}
        assert isinstance(got, dict) and set(got) == set(expected), f"{path}: keys {sorted(got)} != {sorted(expected)}"
        for key in expected:
            _assert_same(got[key], expected[key], f"{path}.{key}")
    elif isinstance(expected, (list, tuple)):
        assert isinstance(got, list) and len(got) == len(expected), f"{path}: length {len(got)} != {len(expected)}"
        for i, (g, e) in enumerate(zip(got, expected)):
            _assert_same(g, e, f"{path}[{i}]")
    elif isinstance(expected, bool) or expected is None or isinstance(expected, (str, int)) and not isinstance(expected, float):
        assert got == expected and type(got) is type(expected), f"{path}: {got!r} != {expected!r}"
    else:
        assert isinstance(got, (int, float)) and not isinstance(got, bool), f"{path}: {got!r} is not a number"
        assert abs(got - expected) <= 1e-9 * max(1.0, abs(expected)), f"{path}: {got!r} != {expected!r}"


@pytest.fixture(scope="session")
def assert_same():
    """``assert_same(server_answer, core_answer)``: the service answers what the core computes."""
    return _assert_same



def _child_pids(pid: int) -> list[int]:
    """The live (not zombie) processes whose parent is ``pid``, read from /proc."""
    found = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue  # gone meanwhile
            if int(fields[1]) == pid and fields[0] != "Z":
                found.append(int(entry.name))
    return found


@pytest.fixture(scope="session")
def child_pids():
    """``child_pids(pid)``: the live child processes of ``pid`` (a server's workers)."""
    return _child_pids


@pytest.fixture
def test_models_dir(tmp_path) -> Path:
    """A fresh copy of the test models directory (with the files that must be skipped)."""
    return make_models_dir(tmp_path)


@pytest.fixture
def launch(tmp_path):
    """``launch(models_dir, *options, env=..., prefix=..., preexec_fn=..., warm=...)``: one more
    ``iik serve`` (see :func:`start_server`), stopped after the test."""
    started: list[Server] = []

    def _launch(models_dir: Path, *options: str, env: dict | None = None, prefix: tuple[str, ...] = (),
                preexec_fn=None, warm: bool = True) -> Server:
        server = start_server(models_dir, tmp_path / f"server-{len(started)}.log", *options, env=env,
                              prefix=prefix, preexec_fn=preexec_fn, warm=warm)
        started.append(server)
        return server

    yield _launch
    for server in started:
        stop_server(server)


@pytest.fixture
def run_iik(tmp_path):
    """``run_iik(*args, env=...)``: run ``iik`` to completion (bounded) and return the finished process."""

    def _run(*args: str, env: dict | None = None, timeout: float = 120) -> subprocess.CompletedProcess:
        return subprocess.run([*iik_command(), *args], capture_output=True, text=True, timeout=timeout,
                              cwd=tmp_path, env={**os.environ, **(env or {})})

    return _run
