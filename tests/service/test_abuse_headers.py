"""Header blocks and request lines no client should send: over the documented limit (16 KiB by
default: 431 before more is stored, memory flat under 40 parallel 32 MB headers, a health check
still answered), raw non-ASCII bytes in the path (a JSON 400), requests that are not HTTP at
all (answered, and logged once per 10 s rather than once each), and a model route with a
trailing slash (a 404 naming the right path, not a 405 saying "use POST").

Against the server under test and servers started here (``launch``), over loopback.
"""
from __future__ import annotations

import json
import threading

import httpx
import pytest

import wire
from service.logs import INVALID_HTTP
from service.settings import Settings

LEG = "cmu/right_leg"
LIMIT = Settings(models_dir=".").max_header_bytes
MEMORY_BAR = 20 * 1024 * 1024


def exchange(url: str, data: bytes) -> bytes:
    """Send ``data`` on a fresh connection and read until the server closes it."""
    with wire.connect(url) as sock:
        sock.sendall(data)
        received = b""
        try:
            while chunk := sock.recv(65536):
                received += chunk
        except ConnectionResetError:
            pass
    return received


def json_error(answer: bytes, status: int) -> dict:
    head, _, body = answer.partition(b"\r\n\r\n")
    assert head.startswith(b"HTTP/1.1 %d " % status), answer[:300]
    assert b"content-type: application/json" in head.lower()
    return json.loads(body)["error"]


def request_with_header(size: int, path: bytes = b"/healthz") -> bytes:
    """A GET whose header block (request line and headers) is ``size`` bytes long."""
    start = b"GET " + path + b" HTTP/1.1\r\nHost: test\r\nX-Padding: "
    return start + b"a" * (size - len(start) - 4) + b"\r\n\r\n"


@pytest.fixture
def started(test_models_dir, launch):
    return launch(test_models_dir)


def test_a_header_block_within_the_limit_is_served(server):
    answer = exchange(server.url, request_with_header(LIMIT - 200)[:-2] + b"Connection: close\r\n\r\n")
    assert answer.startswith(b"HTTP/1.1 200 ")


@pytest.mark.parametrize("size", [LIMIT + 200, 4 * LIMIT, 1024 * 1024])
def test_a_header_block_over_the_limit_gets_431(server, size):
    error = json_error(exchange(server.url, request_with_header(size)), 431)
    assert error["code"] == "headers_too_large" and str(LIMIT) in error["message"]


def test_many_small_headers_over_the_limit_get_431(server):
    headers = b"".join(b"X-H%d: %s\r\n" % (i, b"v" * 40) for i in range(LIMIT // 40))
    answer = exchange(server.url, b"GET /healthz HTTP/1.1\r\nHost: test\r\n" + headers + b"\r\n")
    assert json_error(answer, 431)["code"] == "headers_too_large"


def test_a_websocket_upgrade_with_a_huge_header_gets_431(server):
    upgrade = (b"GET /v1/stream HTTP/1.1\r\nHost: test\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
               b"Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\nX-Padding: "
               + b"a" * (2 * LIMIT) + b"\r\n\r\n")
    assert json_error(exchange(server.url, upgrade), 431)["code"] == "headers_too_large"


def test_a_pipelined_request_with_a_huge_header_gets_431(server):
    first = b"GET /healthz HTTP/1.1\r\nHost: test\r\n\r\n"
    answer = exchange(server.url, first + request_with_header(3 * LIMIT))
    assert answer.startswith(b"HTTP/1.1 200 ")
    assert b"HTTP/1.1 431 " in answer


def test_forty_parallel_32_mb_headers_leave_memory_flat(started):
    pid = started.process.pid
    assert httpx.get(f"{started.url}/healthz", timeout=30).status_code == 200
    before = wire.rss_bytes(pid)
    chunk = b"a" * (1024 * 1024)
    closed, health = [], []

    def send_huge() -> None:
        with wire.connect(started.url) as sock:
            sock.sendall(b"GET /healthz HTTP/1.1\r\nHost: test\r\nX-Huge: ")
            closed.append(wire.send_until_closed(sock, chunk, 32 * len(chunk)))

    threads = [threading.Thread(target=send_huge) for _ in range(40)]
    for thread in threads:
        thread.start()
    health.append(httpx.get(f"{started.url}/healthz", timeout=30).status_code)
    for thread in threads:
        thread.join(timeout=300)
    health.append(httpx.get(f"{started.url}/healthz", timeout=30).status_code)
    grown = wire.rss_bytes(pid) - before
    assert closed == [True] * 40, "a 32 MB header was read to its end"
    assert health == [200, 200]
    assert grown < MEMORY_BAR, f"the server grew by {grown / 2**20:.1f} MiB"


def test_raw_non_ascii_bytes_in_the_path_get_a_json_400(server):
    for path in (b"/v1/models/cmu/\xc3\xa9/solve", b"/v1/\xff"):
        error = json_error(exchange(server.url, b"GET " + path + b" HTTP/1.1\r\nHost: test\r\n\r\n"), 400)
        assert error["code"] == "invalid_http" and "ASCII" in error["message"] and "percent-encode" in error["message"]


def test_a_request_that_is_not_http_gets_a_json_400(server):
    error = json_error(exchange(server.url, b"\x16\x03\x01\x02\x00\x01\x00\x01\xfc\x03\x03 not http\r\n\r\n"), 400)
    assert error["code"] == "invalid_http"


def test_invalid_requests_are_logged_once_per_interval(started):
    for _ in range(500):
        exchange(started.url, b"NOT HTTP AT ALL\r\n\r\n")
    lines = [line for line in started.log().splitlines() if INVALID_HTTP in line]
    assert 1 <= len(lines) <= 2, lines[:5]
    assert httpx.get(f"{started.url}/healthz", timeout=30).status_code == 200


@pytest.mark.parametrize("route", ["solve", "solve/batch", "candidates", "refine"])
def test_a_trailing_slash_names_the_right_path(http, route):
    response = http.post(f"/v1/models/{LEG}/{route}/", json={"target": [1.5, -14.0, 2.0]})
    assert response.status_code == 404
    error = response.json()["error"]
    assert error["code"] == "not_found"
    assert f"use POST /v1/models/{LEG}/{route}" in error["message"] and "trailing slash" in error["message"]
    assert "not allowed" not in error["message"]


def test_a_trailing_slash_on_the_model_detail_names_the_right_path(http):
    response = http.get(f"/v1/models/{LEG}/")
    assert response.status_code == 404 and f"use GET /v1/models/{LEG}" in response.json()["error"]["message"]


def test_the_wrong_method_without_a_slash_is_still_405(http):
    response = http.get(f"/v1/models/{LEG}/solve")
    assert response.status_code == 405 and response.json()["error"]["code"] == "method_not_allowed"
