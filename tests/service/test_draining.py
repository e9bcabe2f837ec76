"""Draining: SIGTERM to a real ``iik serve`` while a WebSocket stream and an HTTP request are in
flight. The listener refuses new connections at once; every message the stream had sent is
answered, then the stream is closed with 1012 ("service restart"); the HTTP request is answered
with ``Connection: close``; the process exits 0, with no traceback in its log.

And when the shutdown grace (``IIK_SHUTDOWN_TIMEOUT``) ends before the work does, whatever the
request deadline: the HTTP request gets a JSON 503 (``shutting_down``, or ``deadline_exceeded``
when the deadline came first), the stream's message gets ``shutting_down`` error answers with
its ids and then 1012, never a plain-text 500 or a traceback.
"""
from __future__ import annotations

import json
import random
import signal
import threading
import time

import httpx
import pytest
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

LEG = "cmu/right_leg"
BOUND = 300.0  # the longest any wait here may take
HEAVY_SETTINGS = {"IIK_WORK_BUDGET": "100000000000", "IIK_BATCH_LIMIT": "200000",
                  "IIK_WS_MAX_MESSAGE_BYTES": str(64 * 1024 * 1024), "IIK_MAX_BODY_BYTES": str(64 * 1024 * 1024)}


def hinted(count: int, seed: int) -> tuple[list, list]:
    """Targets and hints anywhere in the leg's reach: refined with tolerance 0, ~0.2 ms each."""
    rng = random.Random(seed)
    point = lambda: [rng.uniform(-16.0, 16.0) for _ in range(3)]  # noqa: E731
    return [point() for _ in range(count)], [point() for _ in range(count)]


def heavy_batch(count: int) -> dict:
    targets, hints = hinted(count, 1)
    return {"targets": targets, "hints": hints, "refine": True, "tolerance": 0, "max_iterations": 10_000}


def heavy_message(count: int) -> list[dict]:
    targets, hints = hinted(count, 2)
    return [{"id": f"h{i}", "op": "solve", "model": LEG, "target": t, "hint": h, "refine": True, "tolerance": 0,
             "max_iterations": 10_000} for i, (t, h) in enumerate(zip(targets, hints))]


def plain(request_id) -> str:
    return json.dumps({"id": request_id, "op": "solve", "model": LEG, "target": [1.5, -14.0, 2.0]})


def metric(url: str, name: str) -> float:
    """A sample of /metrics (``name`` with its labels as written there), 0 when absent."""
    for line in httpx.get(f"{url}/metrics", timeout=30).text.splitlines():
        if line.startswith(name + " "):
            return float(line.split()[1])
    return 0.0


STREAM_REQUESTS = 'iik_websocket_requests_total{model="cmu/right_leg",op="solve"}'


def computing(url: str, requests: int) -> None:
    """Until the stream's heavy message has been read and parsed (its requests are counted then):
    it is in flight."""
    wait_for(lambda: metric(url, STREAM_REQUESTS) >= requests, "the stream's message was not read")
    time.sleep(0.5)  # the HTTP batch, sent at the same time and smaller, is in too


def wait_for(condition, what: str, timeout: float = BOUND) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if condition():
            return
        time.sleep(0.05)
    pytest.fail(f"{what} within {timeout:.0f} s")


def refuses_connections(url: str) -> bool:
    try:
        httpx.get(f"{url}/healthz", timeout=5)
    except httpx.ConnectError:
        return True
    except httpx.TransportError:
        return False
    return False


class Stream(threading.Thread):
    """A WebSocket client that sends ``messages`` back to back, then reads until the close."""

    def __init__(self, url: str, messages: list[str]) -> None:
        super().__init__()
        self.url, self.messages = url, messages
        self.answers: list = []
        self.close_code: int | None = None
        self.sent = threading.Event()

    def run(self) -> None:
        with connect(self.url, max_size=None, open_timeout=30, close_timeout=30) as ws:
            for message in self.messages:
                ws.send(message)
            self.sent.set()
            try:
                while True:
                    self.answers.append(json.loads(ws.recv(timeout=BOUND)))
            except ConnectionClosed as closed:
                self.close_code = closed.rcvd.code if closed.rcvd else None


class Post(threading.Thread):
    def __init__(self, url: str, body: dict) -> None:
        super().__init__()
        self.url, self.body = url, body
        self.response: httpx.Response | None = None

    def run(self) -> None:
        with httpx.Client(timeout=BOUND) as client:
            self.response = client.post(f"{self.url}/v1/models/{LEG}/solve/batch", json=self.body)


def test_sigterm_mid_stream_answers_what_is_in_flight_then_closes(test_models_dir, launch):
    started = launch(test_models_dir, env={**HEAVY_SETTINGS, "IIK_SHUTDOWN_TIMEOUT": "600", "IIK_REQUEST_TIMEOUT": "600"})
    # Seconds of work each: the stream's first message, and an HTTP batch.
    stream = Stream(started.ws_url, [json.dumps(heavy_message(6000))] + [plain(i) for i in range(5)])
    post = Post(started.url, heavy_batch(6000))
    working = metric(started.url, "iik_websocket_messages_total")
    stream.start()
    post.start()
    computing(started.url, 6000)
    assert metric(started.url, "iik_websocket_messages_total") == working  # not answered yet
    started.process.send_signal(signal.SIGTERM)
    wait_for(lambda: refuses_connections(started.url), "the listener did not refuse new connections")
    assert started.process.poll() is None and post.response is None, "the work ended before the check"

    stream.join(BOUND)
    post.join(BOUND)
    assert started.process.wait(timeout=BOUND) == 0
    # Every answer the stream got is a result, in order, the heavy message's first; then 1012.
    assert stream.answers, "the message in flight was not answered"
    first = stream.answers[0]
    assert [a["id"] for a in first] == [f"h{i}" for i in range(6000)] and all("result" in a for a in first)
    rest = stream.answers[1:]
    assert [a["id"] for a in rest] == list(range(len(rest))) and all("result" in a for a in rest)
    assert stream.close_code == 1012
    assert post.response.status_code == 200 and len(post.response.json()["solutions"]) == 6000
    assert post.response.headers.get("connection") == "close"
    log = started.log()
    assert "Traceback" not in log and "Exception in ASGI application" not in log


def test_an_idle_stream_and_keep_alive_connection_are_closed_at_once(test_models_dir, launch):
    started = launch(test_models_dir)
    with httpx.Client(timeout=30) as client, connect(started.ws_url, open_timeout=30) as ws:
        assert client.get(f"{started.url}/readyz").status_code == 200
        ws.send(plain(1))
        assert "result" in json.loads(ws.recv(timeout=30))
        started.process.send_signal(signal.SIGTERM)
        with pytest.raises(ConnectionClosed) as closed:
            ws.recv(timeout=60)
        assert closed.value.rcvd.code == 1012 and closed.value.rcvd.reason == "service restart"
        assert started.process.wait(timeout=60) == 0
        with pytest.raises(httpx.TransportError):  # the kept-alive connection was closed, the port too
            client.get(f"{started.url}/readyz")


@pytest.mark.parametrize("grace, deadline, code", [("1", "600", "shutting_down"), ("600", "1", "deadline_exceeded")])
def test_a_grace_shorter_than_the_work_gets_a_json_503(test_models_dir, launch, grace, deadline, code):
    started = launch(test_models_dir, env={**HEAVY_SETTINGS, "IIK_SHUTDOWN_TIMEOUT": grace,
                                           "IIK_REQUEST_TIMEOUT": deadline})
    # Far more work than either setting allows (seconds).
    stream = Stream(started.ws_url, [json.dumps(heavy_message(30_000))])
    post = Post(started.url, heavy_batch(30_000))
    stream.start()
    post.start()
    computing(started.url, 30_000)
    started.process.send_signal(signal.SIGTERM)
    stream.join(BOUND)
    post.join(BOUND)
    assert started.process.wait(timeout=BOUND) == 0

    response = post.response
    assert response.status_code == 503 and response.headers["content-type"].startswith("application/json")
    assert response.json()["error"]["code"] == code
    if code == "shutting_down":
        assert response.headers.get("retry-after") and response.headers.get("connection") == "close"
    answers = stream.answers[0]
    assert [a["id"] for a in answers] == [f"h{i}" for i in range(30_000)]
    # Past the deadline the requests not yet computed are refused with it (those before have
    # their results); cut off by the shutdown, the message's requests all get shutting_down.
    assert {a["error"]["code"] for a in answers if "error" in a} == {code}
    if code == "shutting_down":
        assert all("error" in a for a in answers)
    assert stream.close_code == 1012
    log = started.log()
    assert "Traceback" not in log and "Exception in ASGI application" not in log
    assert "Internal Server Error" not in response.text
