"""Operations: ``/metrics`` in the Prometheus text format, JSON logs, and process hygiene (SIGTERM
exits 0, workers die with their master, a graceful shutdown bounded by its setting)."""
from __future__ import annotations

import json
import random
import signal
import socket
import threading
import time
from pathlib import Path

import httpx
from prometheus_client.parser import text_string_to_metric_families
from websockets.sync.client import connect

LEG = "cmu/right_leg"
TARGET = [1.5, -14.0, 2.0]


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def samples(url: str) -> dict[tuple[str, tuple], float]:
    response = httpx.get(f"{url}/metrics", timeout=30)
    assert response.status_code == 200
    assert response.headers["content-type"].startswith("text/plain")
    out = {}
    for family in text_string_to_metric_families(response.text):
        for sample in family.samples:
            out[(sample.name, tuple(sorted(sample.labels.items())))] = sample.value
    return out


def value(found: dict, name: str, **labels) -> float:
    return found.get((name, tuple(sorted(labels.items()))), 0.0)


def test_metrics_count_requests_per_route_and_model(server, http):
    before = samples(server.url)
    for _ in range(3):
        assert http.post(f"/v1/models/{LEG}/solve", json={"target": TARGET}).status_code == 200
    assert http.post(f"/v1/models/{LEG}/solve/batch", json={"targets": [TARGET] * 2}).status_code == 200
    assert http.post(f"/v1/models/{LEG}/solve", json={"target": [1, 2]}).status_code == 422
    after = samples(server.url)
    counted = lambda route, status: (value(after, "iik_http_requests_total", route=route, model=LEG, status=status)  # noqa: E731
                                     - value(before, "iik_http_requests_total", route=route, model=LEG, status=status))
    assert counted("solve", "200") == 3 and counted("solve/batch", "200") == 1 and counted("solve", "422") == 1
    latency = (value(after, "iik_http_request_seconds_count", route="solve", model=LEG)
               - value(before, "iik_http_request_seconds_count", route="solve", model=LEG))
    assert latency == 3


def test_metrics_count_the_stream(server):
    before = samples(server.url)
    with connect(server.ws_url, open_timeout=30) as ws:
        ws.send(json.dumps([{"id": 1, "op": "solve", "model": LEG, "target": TARGET, "track": "t"},
                            {"id": 2, "op": "refine", "model": LEG, "target": TARGET, "dofs": [0.0]}]))
        answers = json.loads(ws.recv(timeout=30))
        assert "result" in answers[0] and answers[1]["error"]["code"] == "invalid_request"
        during = samples(server.url)
        assert value(during, "iik_websocket_connections") >= 1
        assert value(during, "iik_websocket_tracks") >= 1
    grew = lambda name, **labels: value(during, name, **labels) - value(before, name, **labels)  # noqa: E731
    assert grew("iik_websocket_connections_opened_total") >= 1
    assert grew("iik_websocket_messages_total") >= 1
    assert grew("iik_websocket_requests_total", op="solve", model=LEG) >= 1
    assert grew("iik_websocket_errors_total", code="invalid_request") >= 1


def test_metrics_report_refused_work_and_failed_model_files(server, http):
    before = samples(server.url)
    heavy = {"targets": [TARGET] * 300, "refine": True, "max_iterations": 10_000}
    assert http.post(f"/v1/models/{LEG}/solve/batch", json=heavy).status_code == 413
    after = samples(server.url)
    assert value(after, "iik_refused_work_total", reason="too_much_work") - \
        value(before, "iik_refused_work_total", reason="too_much_work") == 1
    # The test models directory holds a truncated file and one with a bad name.
    assert value(after, "iik_model_load_failures_total") == 2
    assert value(after, "iik_models_loaded") == 3
    assert value(after, "process_resident_memory_bytes") > 0


def test_json_log_format(test_models_dir, launch):
    started = launch(test_models_dir, env={"IIK_LOG_FORMAT": "json", "IIK_ACCESS_LOG": "true"})
    httpx.get(f"{started.url}/healthz", timeout=10)
    lines = [line for line in started.log().splitlines() if line.strip()]
    records = [json.loads(line) for line in lines]  # every line is one JSON object
    assert {"time", "level", "logger", "message"} <= set(records[0])
    assert any("skipped model file" in r["message"] and r["level"] == "warning" for r in records)
    assert any("/healthz" in r["message"] for r in records)


def test_a_bad_log_format_is_refused(run_iik):
    done = run_iik("serve", "--port", "0", env={"IIK_LOG_FORMAT": "xml"})
    assert done.returncode != 0 and "IIK_LOG_FORMAT" in done.stderr and "Traceback" not in done.stderr


def test_sigterm_exits_0(test_models_dir, launch):
    started = launch(test_models_dir)
    started.process.send_signal(signal.SIGTERM)
    assert started.process.wait(timeout=60) == 0
    assert "Finished server process" in started.log()


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def test_workers_exit_when_their_master_is_killed(test_models_dir, launch, child_pids):
    started = launch(test_models_dir, "--workers", "2")
    master = started.process.pid
    deadline = time.monotonic() + 120
    workers = []
    while time.monotonic() < deadline and len(workers) < 2:
        workers = child_pids(master)
        time.sleep(0.2)
    assert len(workers) >= 2, "the master did not start its two workers"
    started.process.kill()
    started.process.wait(timeout=30)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and any(_alive(pid) for pid in workers):
        time.sleep(0.2)
    assert not any(_alive(pid) for pid in workers), "workers outlived their master"
    port = int(started.url.rsplit(":", 1)[1])
    with socket.socket() as sock:  # the port is free again: a restart would not fail
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind(("127.0.0.1", port))


def test_graceful_shutdown_is_bounded(test_models_dir, launch):
    started = launch(test_models_dir, env={"IIK_SHUTDOWN_TIMEOUT": "1", "IIK_WORK_BUDGET": "100000000000",
                                           "IIK_REQUEST_TIMEOUT": "3600", "IIK_BATCH_LIMIT": "100000",
                                           "IIK_MAX_BODY_BYTES": str(64 * 1024 * 1024)})
    # Tens of seconds of work: 100,000 hinted targets at up to 10,000 iterations each.
    rng = random.Random(1)
    point = lambda: [rng.uniform(-16.0, 16.0) for _ in range(3)]  # noqa: E731
    body = {"targets": [point() for _ in range(100_000)], "hints": [point() for _ in range(100_000)],
            "refine": True, "tolerance": 0, "max_iterations": 10_000}
    outcome = {}

    def heavy() -> None:
        try:
            outcome["status"] = httpx.post(f"{started.url}/v1/models/{LEG}/solve/batch", json=body,
                                           timeout=600).status_code
        except httpx.HTTPError as err:
            outcome["error"] = type(err).__name__

    thread = threading.Thread(target=heavy)
    thread.start()
    time.sleep(2.0)  # read, parsed, computing
    started.process.send_signal(signal.SIGTERM)
    assert started.process.wait(timeout=120) == 0
    thread.join(timeout=120)
    assert outcome.get("status") != 200, "the shutdown waited for the whole batch"
    assert "Cancel" in started.log() or "timeout" in started.log().lower()


def test_the_concurrency_and_timeout_settings_are_validated(run_iik):
    for name, bad in (("IIK_MAX_CONNECTIONS", "3"), ("IIK_HEADER_TIMEOUT", "0"), ("IIK_WORK_BUDGET", "-1"),
                      ("IIK_SHUTDOWN_TIMEOUT", "soon"), ("IIK_COMPUTE_THREADS", "0")):
        done = run_iik("serve", "--port", str(free_port()), env={name: bad})
        assert done.returncode != 0 and name in done.stderr, (name, done.stderr)
        assert "Traceback" not in done.stderr
