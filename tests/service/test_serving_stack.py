"""The serving stack: httptools and uvloop where installed, h11 and asyncio where not, and the
start-up line says which; the same answers and the same connection guards on either.

The fallback is an installation without the two packages: a folder first on ``PYTHONPATH``
whose ``httptools`` and ``uvloop`` fail to import, as a missing package does.
"""
from __future__ import annotations

import socket
import time
from urllib.parse import urlsplit

import httpx
import pytest
from websockets.sync.client import connect

from service import codec

LEG = "cmu/right_leg"
TARGET = [1.5, -14.0, 2.0]
SHORT = {"IIK_HEADER_TIMEOUT": "1", "IIK_BODY_TIMEOUT": "1", "IIK_IDLE_TIMEOUT": "1"}


@pytest.fixture
def without_extras(tmp_path) -> dict:
    folder = tmp_path / "missing"
    folder.mkdir()
    for name in ("httptools", "uvloop"):
        (folder / f"{name}.py").write_text(f'raise ImportError("No module named {name!r}")\n')
    return {"PYTHONPATH": str(folder)}


def _start_up_line(log: str) -> str:
    return next(line for line in log.splitlines() if "listening on http://" in line)


def _answers(server) -> tuple[dict, dict]:
    body = {"target": TARGET}
    http_answer = httpx.post(f"{server.url}/v1/models/{LEG}/solve", json=body, timeout=30).json()
    with connect(server.ws_url, open_timeout=30) as ws:
        ws.send(codec.dumps({"id": 1, "op": "solve", "model": LEG, "target": TARGET}).decode())
        ws_answer = codec.loads(ws.recv(timeout=30))
    return http_answer, ws_answer


def _cut_off_dripping_headers(server) -> None:
    """A client dripping its headers is closed after the header timeout (1 s here)."""
    parts = urlsplit(server.url)
    with socket.create_connection((parts.hostname, parts.port), timeout=20) as sock:
        try:
            for byte in b"POST /v1/models/cmu/right_leg/solve HTTP/1.1\r\nHost: x\r\nContent-Type: a\r\n":
                sock.sendall(bytes([byte]))
                time.sleep(0.1)
            assert sock.recv(65536) == b"", "the server answered a request it never finished receiving"
        except (BrokenPipeError, ConnectionResetError):
            pass  # closed while we were still sending: cut off too


def test_the_fast_stack_is_used_and_named(test_models_dir, launch):
    server = launch(test_models_dir)
    line = _start_up_line(server.log())
    assert "stack: httptools, uvloop, websockets" in line, line


def test_without_httptools_and_uvloop_it_serves_on_h11_and_asyncio(test_models_dir, launch, without_extras):
    fast = launch(test_models_dir)
    plain = launch(test_models_dir, env={**SHORT, **without_extras})
    line = _start_up_line(plain.log())
    assert "h11 (httptools not installed), asyncio (uvloop not installed)" in line, line
    assert "Traceback" not in plain.log()
    assert _answers(plain) == _answers(fast)
    _cut_off_dripping_headers(plain)


def test_the_fast_stack_keeps_the_connection_guards(test_models_dir, launch):
    server = launch(test_models_dir, env=SHORT)
    _cut_off_dripping_headers(server)
    with connect(server.ws_url, open_timeout=30) as ws:  # an upgraded connection is not timed out
        time.sleep(2.5)
        ws.send(codec.dumps({"id": 2, "op": "solve", "model": LEG, "target": TARGET}).decode())
        assert codec.loads(ws.recv(timeout=30))["id"] == 2


def test_workers_run_on_the_same_stack(test_models_dir, launch):
    server = launch(test_models_dir, "--workers", "2")
    assert "stack: httptools, uvloop" in _start_up_line(server.log())
    answers = {httpx.post(f"{server.url}/v1/models/{LEG}/solve", json={"target": TARGET}, timeout=30)
               .status_code for _ in range(8)}
    assert answers == {200}
