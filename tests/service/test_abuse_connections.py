"""Connections are bounded: sockets that send nothing, drip, or promise a body they never send
are closed; a full server sheds idle connections; the open-files limit is raised at start and
accept failures are logged once per interval, not once per attempt (asyncio's loop; uvloop
closes the connections past the limit at once).

Servers started here with short timeouts (``launch``), over loopback.
"""
from __future__ import annotations

import contextlib
import json
import resource
import socket
import time
from pathlib import Path
from urllib.parse import urlsplit

import httpx
import pytest
from websockets.sync.client import connect


LEG = "cmu/right_leg"
TARGET = [1.5, -14.0, 2.0]
SHORT = {"IIK_HEADER_TIMEOUT": "1", "IIK_BODY_TIMEOUT": "1", "IIK_IDLE_TIMEOUT": "1"}
WAIT = 30.0  # longest any closing is waited for (the timeouts above are 1 s)


@pytest.fixture
def guarded(test_models_dir, launch):
    return launch(test_models_dir, env=SHORT)


def _connect(server) -> socket.socket:
    parts = urlsplit(server.url)
    sock = socket.create_connection((parts.hostname, parts.port), timeout=WAIT)
    return sock


def _closed_by_server(sock: socket.socket) -> bytes:
    """Everything the server sent until it closed the connection (fails if it never does)."""
    received = b""
    deadline = time.monotonic() + WAIT
    while time.monotonic() < deadline:
        try:
            chunk = sock.recv(65536)
        except TimeoutError:
            break
        except ConnectionResetError:
            return received
        if not chunk:
            return received
        received += chunk
    pytest.fail(f"the server kept the connection open for {WAIT:.0f} s (received {received[:200]!r})")


def test_a_socket_that_sends_nothing_is_closed(guarded):
    with _connect(guarded) as sock:
        assert _closed_by_server(sock) == b""


def test_dripped_headers_are_cut_off(guarded):
    with _connect(guarded) as sock:
        request = b"GET /healthz HTTP/1.1\r\nHost: x\r\nX-Slow: " + b"a" * 200
        for i in range(len(request)):
            try:
                sock.sendall(request[i:i + 1])
            except (BrokenPipeError, ConnectionResetError):
                break  # closed while dripping: what this test wants
            time.sleep(0.05)
        else:
            pytest.fail("a header dripped for 10 s was still being read")
        assert b"200" not in _closed_by_server(sock)


@pytest.mark.parametrize("head, body", [
    (b"Content-Length: 1000\r\n", b'{"target": [1.5, -14.0, 2.0]'),  # promises more than it sends
    (b"Transfer-Encoding: chunked\r\n", b"ffffffffffffffffff\r\n{"),  # an absurd chunk size
])
def test_a_body_that_never_ends_is_cut_off(guarded, head, body):
    with _connect(guarded) as sock:
        sock.sendall(b"POST /v1/models/cmu/right_leg/solve HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
                     + head + b"\r\n" + body)
        answer = _closed_by_server(sock)
        assert b" 200 " not in answer[:20]
    assert httpx.get(f"{guarded.url}/healthz", timeout=10).status_code == 200


def test_a_kept_alive_connection_is_closed_when_idle(guarded):
    with _connect(guarded) as sock:
        sock.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n")
        answer = _closed_by_server(sock)
        assert answer.startswith(b"HTTP/1.1 200") and answer.endswith(b'{"status":"ok"}')


def test_a_quiet_websocket_is_not_cut_off(guarded):
    # The header and idle timers belong to HTTP: an open stream may pause for longer.
    with connect(guarded.ws_url, open_timeout=30) as ws:
        time.sleep(2.5)
        ws.send(json.dumps({"id": 1, "op": "solve", "model": LEG, "target": TARGET}))
        assert "result" in json.loads(ws.recv(timeout=30))


def test_a_full_server_sheds_its_idle_connections(test_models_dir, launch):
    started = launch(test_models_dir, env={"IIK_MAX_CONNECTIONS": "16"})
    idle = [_connect(started) for _ in range(40)]
    try:
        time.sleep(0.5)
        assert httpx.get(f"{started.url}/healthz", timeout=10).status_code == 200
        # The oldest idle connections were closed to make room.
        idle[0].settimeout(WAIT)
        assert idle[0].recv(1) == b""
    finally:
        for sock in idle:
            sock.close()


def test_busy_connections_past_the_limit_get_503(test_models_dir, launch):
    started = launch(test_models_dir, env={"IIK_MAX_CONNECTIONS": "16"})
    with contextlib.ExitStack() as streams:
        for _ in range(16):
            streams.enter_context(connect(started.ws_url, open_timeout=30))
        response = httpx.get(f"{started.url}/readyz", timeout=10)
        assert response.status_code == 503  # promptly refused, not left waiting
        assert response.json()["error"]["code"] == "server_full"
    assert httpx.get(f"{started.url}/readyz", timeout=10).status_code == 200


def _launch_with_file_limits(launch, models_dir: Path, soft: int, hard: int):
    def limits() -> None:
        resource.setrlimit(resource.RLIMIT_NOFILE, (soft, hard))

    return launch(models_dir, preexec_fn=limits)


def _healthy_again(url: str, timeout: float = 60) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            if httpx.get(f"{url}/healthz", timeout=2).status_code == 200:
                return
        except httpx.TransportError:
            pass
        time.sleep(0.2)
    pytest.fail(f"the server did not answer /healthz within {timeout:.0f} s")


def _open_files_limit(pid: int) -> tuple[int, int]:
    for line in Path(f"/proc/{pid}/limits").read_text().splitlines():
        if line.startswith("Max open files"):
            soft, hard = line.split()[3:5]
            return int(soft), int(hard)
    raise AssertionError("no open-files line in /proc/PID/limits")


def test_the_open_files_soft_limit_is_raised_to_the_hard_one(test_models_dir, launch):
    _, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    hard = min(hard, 4096)
    started = _launch_with_file_limits(launch, test_models_dir, 256, hard)
    assert _open_files_limit(started.process.pid) == (hard, hard)


def test_running_out_of_files_logs_once_per_interval(test_models_dir, launch):
    started = _launch_with_file_limits(launch, test_models_dir, 160, 160)
    with contextlib.ExitStack() as held:
        for _ in range(400):  # far more than the server can accept
            try:
                held.enter_context(_connect(started))
            except OSError:
                break
        time.sleep(3)  # ~3 retries of asyncio's accept loop, each failing
        on_uvloop = ", uvloop," in started.log()  # the start-up line names the loop
        if on_uvloop:
            # libuv keeps a descriptor in reserve: past the limit it accepts and closes the
            # waiting connections at once (nothing to log), so a client is not left hanging.
            _closed_by_server(held.enter_context(_connect(started)))
    _healthy_again(started.url)  # it serves again once descriptors are free
    log = started.log()
    if not on_uvloop:
        assert log.count("socket.accept() out of system resource") in (1, 2), log[-3000:]
    assert "Traceback" not in log
    assert len(log.encode()) < 64 * 1024
