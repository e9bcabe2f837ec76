"""The lane (service/lane.py) answers a bare ``{"target": [x, y, z]}`` with the same bytes,
headers and metrics as the route, and hands everything else to the route untouched.

A body the lane answers is compared with the same request sent in two chunks with no
Content-Length, which only the route reads, and with ``"refine": false`` (the default, so the
same answer), which the lane takes through its check of the options rather than as a bare target.
"""
from __future__ import annotations

import json
import re
import socket
from urllib.parse import urlsplit

import httpx
import pytest

import wire

LEG = "cmu/right_leg"
TARGETS = ([1.5, -14.0, 2.0], [0.0, -8.0, 3.0], [40.0, 0.0, 0.0], [0, 0, 0])


def _raw_post(url: str, path: str, body: bytes, chunks: int = 1) -> tuple[int, dict, bytes]:
    """POST over a plain socket, as one piece with Content-Length or in chunks without it."""
    parts = urlsplit(url)
    if chunks == 1:
        head = b"Content-Length: %d\r\n" % len(body)
        payload = body
    else:
        head = b"Transfer-Encoding: chunked\r\n"
        size = -(-len(body) // chunks)
        pieces = [body[i:i + size] for i in range(0, len(body), size)]
        payload = b"".join(b"%x\r\n%s\r\n" % (len(p), p) for p in pieces) + b"0\r\n\r\n"
    request = (b"POST %s HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\nConnection: close\r\n%s\r\n"
               % (path.encode(), head)) + payload
    with socket.create_connection((parts.hostname, parts.port), timeout=30) as sock:
        sock.sendall(request)
        data = b""
        while chunk := sock.recv(65536):
            data += chunk
    head_bytes, _, rest = data.partition(b"\r\n\r\n")
    lines = head_bytes.decode("latin-1").split("\r\n")
    status = int(lines[0].split()[1])
    headers = {k.strip().lower(): v.strip() for k, v in (line.split(":", 1) for line in lines[1:])}
    if headers.get("transfer-encoding") == "chunked":
        body_out, rest = b"", rest
        while True:
            size_line, _, rest = rest.partition(b"\r\n")
            size = int(size_line, 16)
            if size == 0:
                break
            body_out, rest = body_out + rest[:size], rest[size + 2:]
        return status, headers, body_out
    return status, headers, rest


@pytest.mark.parametrize("target", TARGETS, ids=repr)
def test_the_lane_answers_as_the_route(server, target):
    path = f"/v1/models/{LEG}/solve"
    lane = _raw_post(server.url, path, json.dumps({"target": target}).encode())
    route = _raw_post(server.url, path, json.dumps({"target": target, "refine": False}).encode())
    chunked = _raw_post(server.url, path, json.dumps({"target": target}).encode(), chunks=3)
    for got in (lane, route, chunked):
        assert got[0] == 200
    assert lane[2] == route[2] == chunked[2]  # byte for byte
    answer = json.loads(lane[2])
    assert len(answer["dofs"]) == 9 and answer["refined"] is False and answer["neuron"] >= 0
    for name in ("content-type", "content-length"):
        assert lane[1][name] == route[1][name]
    assert re.fullmatch(r"solve;dur=\d+\.\d{3}", lane[1]["server-timing"])
    assert set(lane[1]) == set(route[1])  # no header more or less than the route's


@pytest.mark.parametrize("body, status, code", [
    (b'{"target": [1, 2, NaN]}', 422, "invalid_json"),
    (b'{"target": [1, 2]}', 422, "invalid_request"),
    (b'{"target": [1, 2, 3], "bogus": 1}', 422, "invalid_request"),
    (b'{"target": [1, 2, "3"]}', 422, "invalid_request"),
    (b'[1, 2, 3]', 422, "invalid_request"),
    (b'{"target": [1, 2, 3', 422, "invalid_json"),
    (b"", 422, "invalid_json"),
])
def test_what_is_not_a_plain_solve_gets_the_routes_answer(server, body, status, code):
    got = _raw_post(server.url, f"/v1/models/{LEG}/solve", body)
    assert got[0] == status
    assert json.loads(got[2])["error"]["code"] == code


def test_an_unknown_model_and_other_routes_pass_through(http):
    assert http.post("/v1/models/cmu/no_such_limb/solve", json={"target": [1, 2, 3]}).json()["error"]["code"] \
        == "unknown_model"
    assert http.get(f"/v1/models/{LEG}/solve").status_code == 405
    batch = http.post(f"/v1/models/{LEG}/solve/batch", json={"targets": [[1.5, -14.0, 2.0]]})
    assert batch.status_code == 200 and len(batch.json()["solutions"]) == 1
    refined = http.post(f"/v1/models/{LEG}/solve", json={"target": [1.5, -14.0, 2.0], "refine": True}).json()
    assert refined["refined"] is True


def test_a_far_target_is_warned_on_the_lane_too(server):
    got = _raw_post(server.url, f"/v1/models/{LEG}/solve", b'{"target": [400.0, 0.0, 0.0]}')
    assert got[0] == 200
    assert "far outside the limb's reach" in json.loads(got[2])["warnings"][0]


def test_lane_answers_are_counted_in_the_metrics(server):
    def answered() -> float:
        text = httpx.get(f"{server.url}/metrics", timeout=30).text
        found = re.search(r'^iik_http_requests_total\{model="cmu/right_leg",route="solve",status="200"\} (\S+)$',
                          text, re.M)
        return float(found[1]) if found else 0.0

    before = answered()
    for _ in range(5):
        assert _raw_post(server.url, f"/v1/models/{LEG}/solve", b'{"target": [1.5, -14.0, 2.0]}')[0] == 200
    assert answered() == before + 5


# --- the lane itself, around an application that records what reaches it ----------------------

def _call(lane, body: bytes, path: str = f"/v1/models/{LEG}/solve", method: str = "POST",
          length: bool = True, parts: int = 1) -> list[dict]:
    import asyncio

    size = -(-len(body) // parts) if body else 0
    pieces = [body[i:i + size] for i in range(0, len(body), size)] if body else [b""]
    incoming = [{"type": "http.request", "body": p, "more_body": i < len(pieces) - 1} for i, p in enumerate(pieces)]
    headers = [(b"content-type", b"application/json")]
    if length:
        headers.append((b"content-length", str(len(body)).encode()))
    scope = {"type": "http", "method": method, "path": path, "headers": headers}
    sent: list[dict] = []

    async def receive():
        return incoming.pop(0)

    async def send(message):
        sent.append(message)

    asyncio.run(lane(scope, receive, send))
    return sent


def _lane(app, registry):
    """The lane around ``app`` with the default settings' body limit and work budget."""
    from service.lane import ComputeLane
    from service.settings import Settings

    settings = Settings()
    return ComputeLane(app, registry, settings.max_body_bytes, settings.work_budget)


@pytest.fixture(scope="module")
def registry():
    from service.registry import ModelRegistry
    from service.settings import default_models_dir

    return ModelRegistry.load(default_models_dir(), announce=False)


def test_the_lane_answers_a_plain_solve_itself(registry):
    inner = wire.Recorder()
    sent = _call(_lane(inner, registry), b'{"target": [1.5, -14.0, 2.0]}')
    assert inner.bodies == []  # the application never saw it
    assert sent[0]["status"] == 200
    answer = json.loads(sent[1]["body"])
    expected = registry.get(LEG).solver.solve([1.5, -14.0, 2.0])
    assert answer["neuron"] == expected.neuron and answer["dofs"] == expected.dofs.tolist()


@pytest.mark.parametrize("body, kwargs", [
    (b'{"target": [1.5, -14.0, 2.0], "refine": true}', {}),  # this registry has not warmed up: only a bare target is taken (test_compute_lane.py)
    (b'{"target": [1.5, -14.0, NaN]}', {}),
    (b'{"target": [1.5, -14.0]}', {}),
    (b'not json', {}),
    (b'{"target": [1.5, -14.0, 2.0]}', {"length": False}),  # chunked: no declared length
    (b'{"target": [1.5, -14.0, 2.0]}', {"parts": 2}),  # sent in two parts
    (b'{"target": [1.5, -14.0, 2.0]}', {"path": "/v1/models/cmu/no_such_limb/solve"}),
    (b'{"target": [1.5, -14.0, 2.0]}', {"path": f"/v1/models/{LEG}/solve/batch"}),
    (b'{"target": [1.5, -14.0, 2.0]}', {"method": "PUT"}),
    (b'{"target": [1.5, -14.0, 2.0]' + b" " * 4096 + b"}", {}),  # larger than the lane reads
])
def test_everything_else_reaches_the_application_whole(registry, body, kwargs):
    inner = wire.Recorder()
    sent = _call(_lane(inner, registry), body, **kwargs)
    assert inner.bodies == [body]  # the body the lane read is replayed, none of it lost
    assert sent[0]["status"] == 204
