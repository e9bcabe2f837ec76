"""WebSocket streams count against the connection limit, each client address gets a share, an
idle stream times out, and every refusal at the door is the service's JSON.

A client once opened 15,000 idle streams past ``IIK_MAX_CONNECTIONS`` (RSS 361 → 850 MB), and
meanwhile every HTTP request got a plain-text 503. Servers started here with small limits, over
loopback; clients connect from other loopback addresses (127.0.0.2, ...) to stand for other
machines.
"""
from __future__ import annotations

import contextlib
import json
import socket
import time
from urllib.parse import urlsplit

import httpx
import pytest
from websockets.exceptions import ConnectionClosed, InvalidStatus
from websockets.sync.client import connect

LEG = "cmu/right_leg"
TARGET = [1.5, -14.0, 2.0]
WAIT = 30.0


def stream_from(server, address: str = "127.0.0.1"):
    """A WebSocket client connected from ``address`` (a loopback address other than the server's)."""
    parts = urlsplit(server.url)
    sock = socket.create_connection((parts.hostname, parts.port), timeout=WAIT, source_address=(address, 0))
    return connect(server.ws_url, sock=sock, open_timeout=WAIT)


def refusal_of(server, address: str = "127.0.0.1") -> InvalidStatus:
    with pytest.raises(InvalidStatus) as refused:
        stream_from(server, address).close()
    return refused.value


def json_error(response, status: int, code: str) -> dict:
    assert response.status_code == status
    content_type = response.headers["content-type"]
    assert content_type.startswith("application/json"), content_type
    body = json.loads(response.body if hasattr(response, "body") else response.content)
    assert body["error"]["code"] == code and body["error"]["message"], body
    return body["error"]


def solved(ws) -> bool:
    ws.send(json.dumps({"id": 1, "op": "solve", "model": LEG, "target": TARGET}))
    return "result" in json.loads(ws.recv(timeout=WAIT))


def test_streams_count_against_the_connection_limit(test_models_dir, launch):
    server = launch(test_models_dir, env={"IIK_MAX_CONNECTIONS": "16", "IIK_IDLE_TIMEOUT": "60"})
    with contextlib.ExitStack() as held:
        streams = [held.enter_context(stream_from(server, f"127.0.0.{2 + i % 4}")) for i in range(16)]
        refused = refusal_of(server, "127.0.0.9")
        error = json_error(refused.response, 503, "server_full")
        assert "16" in error["message"] and refused.response.headers["retry-after"] == "1"
        # Plain HTTP meanwhile: the same JSON refusal, never uvicorn's plain text.
        answer = httpx.get(f"{server.url}/v1/models", timeout=WAIT)
        json_error(answer, 503, "server_full")
        # A liveness probe is still answered: the server is busy, not dead.
        assert httpx.get(f"{server.url}/healthz", timeout=WAIT).status_code == 200
        assert solved(streams[0])  # the streams it holds are served as ever
        streams.pop().close()
        time.sleep(0.5)
        with stream_from(server, "127.0.0.9") as ws:
            assert solved(ws)
    refused_total = httpx.get(f"{server.url}/metrics", timeout=WAIT).text
    assert 'iik_refused_connections_total{reason="server_full"} 2.0' in refused_total


def test_each_address_gets_its_share_of_streams(test_models_dir, launch):
    server = launch(test_models_dir, env={"IIK_MAX_STREAMS_PER_ADDRESS": "4"})
    with contextlib.ExitStack() as held:
        mine = [held.enter_context(stream_from(server, "127.0.0.2")) for _ in range(4)]
        refused = refusal_of(server, "127.0.0.2")
        error = json_error(refused.response, 429, "too_many_streams")
        assert "IIK_MAX_STREAMS_PER_ADDRESS" in error["message"]
        with stream_from(server, "127.0.0.3") as other:  # another address is not held up
            assert solved(other)
        mine.pop().close()
        deadline = time.monotonic() + WAIT
        while True:  # the server counts the closed stream out once its connection has ended
            try:
                with stream_from(server, "127.0.0.2") as again:
                    assert solved(again)
                break
            except InvalidStatus:
                assert time.monotonic() < deadline, "a closed stream still counted against its address"
                time.sleep(0.1)
        assert all(solved(ws) for ws in mine)


def test_an_idle_stream_is_closed_and_a_busy_one_is_not(test_models_dir, launch):
    server = launch(test_models_dir, env={"IIK_STREAM_IDLE_TIMEOUT": "1.5"})
    with stream_from(server) as idle, stream_from(server) as busy:
        started = time.monotonic()
        for _ in range(8):  # 4 s of a message every half second: never idle
            assert solved(busy)
            time.sleep(0.5)
        with pytest.raises(ConnectionClosed) as closed:
            idle.recv(timeout=WAIT)
        assert closed.value.rcvd is not None and closed.value.rcvd.code == 1001
        assert "idle" in closed.value.rcvd.reason
        assert time.monotonic() - started < WAIT
        assert solved(busy)


def test_a_full_server_closes_a_quiet_stream_to_make_room(test_models_dir, launch):
    server = launch(test_models_dir, env={"IIK_MAX_CONNECTIONS": "16", "IIK_IDLE_TIMEOUT": "1"})
    with contextlib.ExitStack() as held:
        streams = [held.enter_context(stream_from(server, f"127.0.0.{2 + i % 4}")) for i in range(16)]
        time.sleep(1.5)
        assert solved(streams[-1])  # this one has just been busy: not the one to go
        assert httpx.get(f"{server.url}/v1/models", timeout=WAIT).status_code == 200
        codes = []
        for ws in streams:
            try:
                ws.recv(timeout=0.2)
            except TimeoutError:
                continue
            except ConnectionClosed as err:
                codes.append(err.rcvd.code if err.rcvd else None)
        assert codes and set(codes) == {1013}, codes
        assert solved(streams[-1])
