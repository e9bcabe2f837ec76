"""Requests of every size during the start-up's background warm-up (an empty numba cache): each
gets its answer, never a reset. A plain batch of 200 KB and a bad body of 1 MB are answered
while the warm-up still runs; a refined batch of 200 KB whose deadline is shorter than the
warm-up gets 503 ``warming`` with ``Retry-After``; a tracked WebSocket frame gets a ``warming``
error answer and the connection stays open. (That such a request waits for the warm-up and gets
the warm answer when its deadline allows, a large body included, is in test_startup.py.)

The server here has a request deadline of 1 s and a body timeout of 2 s: a body left unread
while its request waited would be cut off by the body timeout.
"""
from __future__ import annotations

import json
import random
import re

import httpx
import pytest
from websockets.sync.client import connect

import wire

LEG = "cmu/right_leg"
SETTINGS = {"IIK_REQUEST_TIMEOUT": "1", "IIK_BODY_TIMEOUT": "2"}


def targets(count: int) -> list[list[float]]:
    rng = random.Random(3)
    return [[rng.uniform(-10, 10), rng.uniform(-15, -5), rng.uniform(-5, 5)] for _ in range(count)]


@pytest.fixture(scope="module")
def cold(tmp_path_factory):
    """One server with an empty numba cache, for the whole module (its warm-up takes tens of seconds)."""
    helpers = wire.service_helpers()
    root = tmp_path_factory.mktemp("cold")
    server = helpers.start_server(helpers.make_models_dir(root), root / "server.log",
                                   env={**SETTINGS, "NUMBA_CACHE_DIR": str(root / "numba-cache")}, warm=False)
    try:
        yield server
    finally:
        helpers.stop_server(server)


def still_warming(server) -> bool:
    return "warming" in httpx.get(f"{server.url}/readyz", timeout=30).json()


def warming_now(server) -> list[str]:
    return httpx.get(f"{server.url}/readyz", timeout=30).json().get("warming", [])


def post(server, route: str, content: bytes) -> httpx.Response:
    return httpx.post(f"{server.url}/v1/models/{LEG}/{route}", content=content,
                      headers={"Content-Type": "application/json"}, timeout=120)


def test_the_server_is_still_warming_when_the_tests_begin(cold):
    assert still_warming(cold), "the warm-up ended before the tests could send anything: nothing is tested"


def test_a_large_plain_batch_is_answered_during_the_warm_up(cold):
    body = json.dumps({"targets": targets(5000)}).encode()
    assert len(body) > 200_000
    response = post(cold, "solve/batch", body)
    assert response.status_code == 200 and len(response.json()["solutions"]) == 5000
    assert still_warming(cold)


@pytest.mark.parametrize("content, code", [
    (b'{"targets": [' + b"[1, 2, 3], " * 100_000 + b"]", "invalid_json"),  # cut off: not JSON
    (json.dumps({"targets": [[1, 2]] * 120_000}).encode(), "batch_too_large"),
    (json.dumps({"targets": [[1.25, 2.5]] * 9_900, "refine": True}).encode(), "invalid_request"),
])
def test_a_large_bad_body_is_answered_during_the_warm_up(cold, content, code):
    assert len(content) > 100_000
    response = post(cold, "solve/batch", content)
    assert response.status_code in (413, 422) and response.json()["error"]["code"] == code
    assert still_warming(cold)


@pytest.mark.parametrize("route, body, waits_for", [
    ("solve/batch", {"targets": targets(5000), "refine": True}, "refine"),
    ("solve", {"target": [1.5, -14.0, 2.0], "refine": True}, "refine"),
    ("solve", {"target": [1.5, -14.0, 2.0], "previous": [0.0] * 9}, "refine, tracking"),
    ("solve", {"target": [1.5, -14.0, 2.0], "hint": [0.0, -5.0, 8.0]}, "hints"),
    ("candidates", {"target": [1.5, -14.0, 2.0]}, "candidates"),
])
def test_a_request_needing_the_warm_up_past_its_deadline_gets_503_warming(cold, route, body, waits_for):
    response = post(cold, route, json.dumps(body).encode())
    if response.status_code == 200:  # the entry points it needs were ready within the deadline
        assert not set(waits_for.split(", ")) & set(warming_now(cold))
        return
    assert response.status_code == 503, response.text
    error = response.json()["error"]
    if error["code"] == "deadline_exceeded":  # it waited for its entry points, then ran out of time computing
        assert not set(waits_for.split(", ")) & set(warming_now(cold)), error["message"]
        return
    assert error["code"] == "warming" and "/readyz" in error["message"]
    assert int(response.headers["retry-after"]) >= 1
    assert f"about {response.headers['retry-after']} s" in error["message"]
    # Only what this request waits for is named (what of it was still compiling then).
    named = re.search(r"needs \(([^)]*)\)", error["message"])[1].split(", ")
    assert named and set(named) <= set(waits_for.split(", ")), error["message"]


def test_a_tracked_frame_during_the_warm_up_gets_an_answer_and_the_stream_stays(cold):
    with connect(cold.ws_url, open_timeout=30) as ws:
        ws.send(json.dumps({"id": 1, "op": "solve", "model": LEG, "target": [1.5, -14.0, 2.0], "track": "foot"}))
        answer = json.loads(ws.recv(timeout=60))
        assert answer["id"] == 1
        assert "result" in answer or answer["error"]["code"] == "warming"
        ws.send(json.dumps({"id": 2, "op": "solve", "model": LEG, "target": [1.5, -14.0, 2.0]}))
        assert "result" in json.loads(ws.recv(timeout=60))


def test_the_log_has_no_traceback(cold):
    assert "Traceback" not in cold.log()
