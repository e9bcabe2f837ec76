"""Heavy work is bounded: a budget refused before any work starts, a deadline, work stopped when
its client has gone, and other clients answered while it computes.

Against the server under test (default settings: budget 1,000,000 work units) and, for other
settings, servers started here with ``launch``.
"""
from __future__ import annotations

import json
import random
import re
import socket
import threading
import time
from urllib.parse import urlsplit

import httpx
import pytest
from websockets.sync.client import connect

from service.settings import Settings

LEG = "cmu/right_leg"
DEFAULTS = Settings(models_dir=".")
TARGET = [1.5, -14.0, 2.0]
# The issue's request: a 19 KB refined batch, 300 targets, 10,000 iterations, tolerance 0.
HEAVY = {"targets": [[1.5 + 0.01 * i, -14.0, 2.0] for i in range(300)], "refine": True,
         "max_iterations": 10_000, "tolerance": 0}


def _hinted_batch(count: int, **fields) -> dict:
    """Refined targets with hints, anywhere in the leg's reach, tolerance 0: the slowest kind of
    refinement (~250 iterations and ~0.2 ms a target on average)."""
    rng = random.Random(1)
    point = lambda: [rng.uniform(-16.0, 16.0) for _ in range(3)]  # noqa: E731
    return {"targets": [point() for _ in range(count)], "hints": [point() for _ in range(count)],
            "refine": True, "tolerance": 0, **fields}


def test_the_issues_heavy_batch_is_refused_before_any_work(http):
    response = http.post(f"/v1/models/{LEG}/solve/batch", json=HEAVY)
    assert response.status_code == 413
    error = response.json()["error"]
    assert error["code"] == "too_much_work"
    assert "3,000,000" in error["message"] and f"{DEFAULTS.work_budget:,}" in error["message"]
    assert response.headers.get("server-timing") is None  # nothing was computed


def test_the_heaviest_allowed_batch_is_answered(http):
    count = DEFAULTS.work_budget // 10_000
    response = http.post(f"/v1/models/{LEG}/solve/batch", json={**HEAVY, "targets": HEAVY["targets"][:count]})
    assert response.status_code == 200
    assert len(response.json()["solutions"]) == count


@pytest.mark.parametrize("body, work", [
    ({"targets": [TARGET] * 101, "refine": True, "max_iterations": 10_000}, 1_010_000),
    ({"targets": [TARGET] * 10_000, "sequence": True, "max_iterations": 101}, 1_010_000),
])
def test_refined_and_sequence_batches_count_iterations(http, body, work):
    response = http.post(f"/v1/models/{LEG}/solve/batch", json=body)
    assert response.status_code == 413 and response.json()["error"]["code"] == "too_much_work"
    assert f"{work:,}" in response.json()["error"]["message"]


def test_a_stream_message_over_the_budget_gets_error_answers_and_the_connection_stays(server):
    heavy = [{"id": i, "op": "refine", "model": LEG, "target": TARGET, "dofs": [0.0] * 9, "max_iterations": 10_000}
             for i in range(101)]
    with connect(server.ws_url, max_size=None, open_timeout=30) as ws:
        ws.send(json.dumps(heavy))
        answers = json.loads(ws.recv(timeout=60))
        assert [a["id"] for a in answers] == list(range(101))
        assert {a["error"]["code"] for a in answers} == {"too_much_work"}
        ws.send(json.dumps(heavy[:100]))  # 1,000,000: exactly the budget
        assert all("result" in a for a in json.loads(ws.recv(timeout=120)))
        ws.send(json.dumps({"id": "after", "op": "solve", "model": LEG, "target": TARGET}))
        assert json.loads(ws.recv(timeout=30))["id"] == "after"


def test_the_budget_is_a_setting(test_models_dir, launch):
    started = launch(test_models_dir, env={"IIK_WORK_BUDGET": "1000"})
    refined = {"target": TARGET, "refine": True, "max_iterations": 1001}
    response = httpx.post(f"{started.url}/v1/models/{LEG}/solve", json=refined, timeout=30)
    assert response.status_code == 413 and response.json()["error"]["code"] == "too_much_work"
    assert httpx.post(f"{started.url}/v1/models/{LEG}/solve", json={**refined, "max_iterations": 1000},
                      timeout=30).status_code == 200
    candidates = httpx.post(f"{started.url}/v1/models/{LEG}/candidates", json={"target": TARGET, "max_candidates": 51},
                            timeout=30)
    assert candidates.status_code == 413  # 20 units a candidate
    with connect(started.ws_url, open_timeout=30) as ws:
        ws.send(json.dumps({"id": 7, "op": "solve", "model": LEG, **refined}))
        answer = json.loads(ws.recv(timeout=30))
        assert answer["id"] == 7 and answer["error"]["code"] == "too_much_work"
        ws.send(json.dumps({"id": 8, "op": "solve", "model": LEG, "target": TARGET}))
        assert "result" in json.loads(ws.recv(timeout=30))


def test_a_request_past_its_deadline_is_stopped(test_models_dir, launch):
    # A 2,000-target hinted batch takes seconds; its first chunk alone takes longer than 10 ms.
    started = launch(test_models_dir, env={"IIK_REQUEST_TIMEOUT": "0.01"})
    response = httpx.post(f"{started.url}/v1/models/{LEG}/solve/batch", json=_hinted_batch(2000), timeout=120)
    assert response.status_code == 503
    assert response.json()["error"]["code"] == "deadline_exceeded"
    assert "0.01 s" in response.json()["error"]["message"]
    assert httpx.get(f"{started.url}/healthz", timeout=10).status_code == 200
    metrics = httpx.get(f"{started.url}/metrics", timeout=10).text
    assert re.search(r'^iik_refused_work_total\{reason="deadline_exceeded"\} 1\.0$', metrics, re.M), metrics


def test_work_stops_when_its_client_has_gone(test_models_dir, launch):
    # Seconds of work (40,000 hinted targets × up to 10,000 iterations) allowed by a large budget.
    started = launch(test_models_dir, env={"IIK_WORK_BUDGET": "100000000000", "IIK_REQUEST_TIMEOUT": "3600",
                                           "IIK_BATCH_LIMIT": "40000"})
    body = json.dumps(_hinted_batch(40_000, max_iterations=10_000)).encode()
    parts = urlsplit(started.url)
    with socket.create_connection((parts.hostname, parts.port), timeout=30) as sock:
        sock.sendall(b"POST /v1/models/cmu/right_leg/solve/batch HTTP/1.1\r\nHost: x\r\n"
                     b"Content-Type: application/json\r\nContent-Length: %d\r\n\r\n" % len(body) + body)
        time.sleep(1.0)  # read, parsed, computing
    # Counted by the computing thread itself when it sees the client has gone and stops.
    _wait_for_metric(started.url, r'^iik_refused_work_total\{reason="client_gone"\} 1\.0$')


def test_stream_work_stops_when_its_client_has_gone(test_models_dir, launch):
    started = launch(test_models_dir, env={"IIK_WORK_BUDGET": "100000000000", "IIK_REQUEST_TIMEOUT": "3600",
                                           "IIK_BATCH_LIMIT": "40000", "IIK_WS_MAX_MESSAGE_BYTES": str(32 * 1024 * 1024)})
    batch = _hinted_batch(40_000)  # seconds of work
    message = [{"id": i, "op": "solve", "model": LEG, "target": t, "hint": h, "refine": True, "tolerance": 0,
                "max_iterations": 10_000} for i, (t, h) in enumerate(zip(batch["targets"], batch["hints"]))]
    with connect(started.ws_url, max_size=None, open_timeout=30) as ws:
        ws.send(json.dumps(message))
        time.sleep(1.0)  # parsed, computing (seconds of work)
    _wait_for_metric(started.url, r'^iik_refused_work_total\{reason="client_gone"\} 1\.0$')


def test_other_clients_are_answered_while_heavy_work_computes(test_models_dir, launch):
    started = launch(test_models_dir, env={"IIK_WORK_BUDGET": "1000000000", "IIK_REQUEST_TIMEOUT": "3600"})
    done = threading.Event()
    outcome = {}

    def heavy() -> None:
        body = _hinted_batch(3000, max_iterations=10_000)
        outcome["status"] = httpx.post(f"{started.url}/v1/models/{LEG}/solve/batch", json=body, timeout=300).status_code
        done.set()

    thread = threading.Thread(target=heavy)
    thread.start()
    try:
        time.sleep(0.5)  # the batch is read and computing
        answered_during = 0
        with connect(started.ws_url, open_timeout=30) as ws:
            for i in range(20):
                ws.send(json.dumps({"id": i, "op": "solve", "model": LEG, "target": TARGET, "refine": True}))
                assert json.loads(ws.recv(timeout=60))["id"] == i
                answered_during += not done.is_set()
        assert httpx.get(f"{started.url}/healthz", timeout=60).status_code == 200
        assert answered_during == 20, "the stream waited for the heavy batch"
    finally:
        thread.join(timeout=300)
    assert outcome.get("status") == 200


def test_a_body_of_many_unknown_keys_gets_a_short_answer(http):
    body = "{" + ",".join(f'"k{i}":0' for i in range(200_000)) + ',"target":[1,2,3]}'
    response = http.post(f"/v1/models/{LEG}/solve", content=body, headers={"Content-Type": "application/json"})
    assert response.status_code == 422
    assert len(response.content) < 4096
    assert "is not a known field" in response.json()["error"]["message"]


def _wait_for_metric(url: str, pattern: str, timeout: float = 120) -> None:
    """Poll /metrics until a line matches ``pattern``."""
    deadline = time.monotonic() + timeout
    text = ""
    while time.monotonic() < deadline:
        text = httpx.get(f"{url}/metrics", timeout=30).text
        if re.search(pattern, text, re.M):
            return
        time.sleep(0.2)
    pytest.fail(f"no metric line matched {pattern!r} within {timeout:.0f} s:\n{text[-3000:]}")
