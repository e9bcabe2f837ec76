"""Heavy requests are read, computed and encoded in heavy-work processes (service/heavy.py), on
real ``iik serve`` processes started here.

- A server with its heavy-work process and one without (``IIK_HEAVY_WORKERS=0``: the threads)
  answer every heavy request with the same status and the same bytes: large refined and
  sequence batches, ``.npy`` and ``fields``, a small body with heavy work, and the errors (bad
  JSON, a bad field, over the batch limit, over the work budget).
- The work is done outside the server's process: the worker's CPU time grows by the request's
  compute time, the server's by a small part of it (both read from /proc).
- A worker killed while idle, or while computing (that request gets a JSON 500), is replaced;
  one over its memory bound after a request is replaced, and the answers stay the same.
- The worker processes end with the server, even when it is killed outright.
- With ``--workers 2`` each server process has its own heavy-work process, and heavy requests
  get the same bytes.
"""
from __future__ import annotations

import json
import os
import random
import re
import signal
import threading
import time
from pathlib import Path

import httpx
import pytest

import wire

LEG = "cmu/right_leg"
BATCH = f"/v1/models/{LEG}/solve/batch"
WAIT = 120.0


def targets(count: int, seed: int = 3) -> list[list[float]]:
    rng = random.Random(seed)
    return [[rng.uniform(-16, 16), rng.uniform(-16, 16), rng.uniform(-16, 16)] for _ in range(count)]


# Heavy requests: bodies over 64 KB, or heavy work in a small body; (route, body, headers).
HEAVY = [
    ("solve/batch", {"targets": targets(3000), "refine": True}, {}),
    ("solve/batch", {"targets": targets(2000, 4), "sequence": True}, {}),
    ("solve/batch", {"targets": targets(2500, 5), "refine": True, "fields": ["dofs", "error"]}, {}),
    ("solve/batch", {"targets": targets(2500, 6), "refine": True}, {"Accept": "application/x-npy"}),
    ("solve/batch", {"targets": targets(3000, 7)}, {}),  # plain, but a large body
    ("solve/batch", {"targets": targets(20, 8), "refine": True, "max_iterations": 5000, "tolerance": 0}, {}),
    ("refine", {"target": [1.5, -14.0, 2.0], "dofs": [0.0] * 9, "max_iterations": 9000, "tolerance": 0}, {}),
    ("candidates", {"target": [1.5, -14.0, 2.0], "max_candidates": 64}, {}),
]
REFUSED = [
    ("solve/batch", b'{"targets": [' + b"[1.5, -14.0, 2.0], " * 5000 + b"]", 422),  # cut off: not JSON
    ("solve/batch", json.dumps({"targets": targets(4000), "refine": "yes"}).encode(), 422),
    ("solve/batch", json.dumps({"targets": [[1, 2, 3]] * 10_001}).encode(), 413),  # over the batch limit
    ("solve/batch", json.dumps({"targets": targets(3000), "refine": True, "max_iterations": 1000}).encode(), 413),
]


def worker_pids(server, child_pids) -> list[int]:
    """The server's heavy-work processes: the children of its one child (the zygote)."""
    return [pid for zygote in child_pids(server.process.pid) for pid in child_pids(zygote)]


def cpu_seconds(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def wait_for_workers(server, child_pids, count: int = 1, exclude=()) -> list[int]:
    deadline = time.monotonic() + WAIT
    while time.monotonic() < deadline:
        pids = [pid for pid in worker_pids(server, child_pids) if pid not in exclude]
        if len(pids) >= count:
            return pids
        time.sleep(0.1)
    pytest.fail(f"no heavy-work process came up:\n{server.log()}")


def post(server, route: str, content: bytes, headers: dict | None = None) -> httpx.Response:
    return httpx.post(f"{server.url}/v1/models/{LEG}/{route}", content=content, timeout=WAIT,
                      headers={"Content-Type": "application/json", **(headers or {})})


@pytest.fixture(scope="module")
def pair(tmp_path_factory):
    """A server with its heavy-work process and one doing heavy work on threads."""
    helpers = wire.service_helpers()
    root = tmp_path_factory.mktemp("heavy")
    models = helpers.make_models_dir(root)
    with_processes = helpers.start_server(models, root / "processes.log")
    on_threads = helpers.start_server(models, root / "threads.log", env={"IIK_HEAVY_WORKERS": "0"})
    try:
        yield with_processes, on_threads
    finally:
        helpers.stop_server(with_processes)
        helpers.stop_server(on_threads)


@pytest.mark.parametrize("route, body, headers", HEAVY)
def test_a_heavy_request_gets_the_bytes_the_threads_give(pair, route, body, headers):
    with_processes, on_threads = pair
    content = json.dumps(body).encode()
    got, expected = post(with_processes, route, content, headers), post(on_threads, route, content, headers)
    assert got.status_code == expected.status_code == 200, got.text[:300]
    assert got.headers["content-type"] == expected.headers["content-type"]
    assert got.content == expected.content
    assert got.headers["server-timing"].startswith("solve;dur=")


@pytest.mark.parametrize("route, content, status", REFUSED)
def test_a_refused_heavy_request_gets_the_error_the_threads_give(pair, route, content, status):
    with_processes, on_threads = pair
    got, expected = post(with_processes, route, content), post(on_threads, route, content)
    assert got.status_code == expected.status_code == status
    assert got.json() == expected.json()


def test_only_the_server_with_processes_has_them(pair, child_pids):
    with_processes, on_threads = pair
    assert len(worker_pids(with_processes, child_pids)) == 1
    assert child_pids(on_threads.process.pid) == []
    assert "heavy work: 1 worker process(es) ready" in with_processes.log()
    assert "heavy work" not in on_threads.log()


def test_the_work_is_done_outside_the_servers_process(pair, child_pids):
    server, _ = pair
    [worker] = wait_for_workers(server, child_pids)
    content = json.dumps({"targets": targets(4000, 9), "refine": True}).encode()
    before = cpu_seconds(server.process.pid), cpu_seconds(worker)
    response = post(server, "solve/batch", content)
    after = cpu_seconds(server.process.pid), cpu_seconds(worker)
    assert response.status_code == 200
    computed = float(response.headers["server-timing"].split("dur=")[1]) / 1000
    server_cpu, worker_cpu = after[0] - before[0], after[1] - before[1]
    assert worker_cpu >= 0.5 * computed, (worker_cpu, computed)
    assert server_cpu <= 0.25 * worker_cpu, (server_cpu, worker_cpu)


def test_the_workers_end_with_the_server(test_models_dir, launch, child_pids):
    server = launch(test_models_dir)
    zygote = child_pids(server.process.pid)
    workers = wait_for_workers(server, child_pids)
    server.process.kill()
    server.process.wait(timeout=30)
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline and any(_alive(pid) for pid in zygote + workers):
        time.sleep(0.1)
    assert not any(_alive(pid) for pid in zygote + workers)


def test_each_of_several_server_processes_has_its_heavy_work_process(pair, launch, child_pids):
    _, on_threads = pair
    server = launch(on_threads.models_dir, "--workers", "2")
    deadline = time.monotonic() + WAIT
    while time.monotonic() < deadline:
        # The supervisor's children: the two server processes (each with a zygote and its one
        # worker), and the interpreter's own helper process, which has none.
        heavy = {pid: [w for z in child_pids(pid) for w in child_pids(z)] for pid in child_pids(server.process.pid)}
        if sorted(len(workers) for workers in heavy.values() if workers) == [1, 1]:
            break
        time.sleep(0.2)
    assert sorted(len(workers) for workers in heavy.values() if workers) == [1, 1], heavy
    content = json.dumps({"targets": targets(3000, 12), "refine": True}).encode()
    expected = post(on_threads, "solve/batch", content).content
    # Several connections: the port spreads them over both server processes.
    answers = [post(server, "solve/batch", content) for _ in range(4)]
    assert all(answer.status_code == 200 and answer.content == expected for answer in answers)


def test_a_killed_worker_is_replaced(test_models_dir, launch, child_pids):
    server = launch(test_models_dir)
    content = json.dumps({"targets": targets(3000, 10), "refine": True}).encode()
    first = post(server, "solve/batch", content)
    [worker] = wait_for_workers(server, child_pids)
    os.kill(worker, signal.SIGKILL)  # idle: the next request finds its connection closed
    assert post(server, "solve/batch", content).content == first.content
    [replacement] = wait_for_workers(server, child_pids, exclude=(worker,))

    # Killed while it computes: that request is a JSON 500, the next is answered.
    outcome = {}
    thread = threading.Thread(target=lambda: outcome.update(response=post(server, "solve/batch", content)))
    thread.start()
    time.sleep(0.5)  # read, sent to the worker, computing
    os.kill(replacement, signal.SIGKILL)
    thread.join(timeout=WAIT)
    failed = outcome["response"]
    assert failed.status_code == 500 and failed.json()["error"]["code"] == "internal_error", failed.text[:300]
    wait_for_workers(server, child_pids, exclude=(worker, replacement))
    assert post(server, "solve/batch", content).content == first.content
    log = server.log()
    assert re.search(rf"worker \d+ \(pid {replacement}\) stopped while computing a request", log), log
    assert "Traceback" not in log


def test_a_worker_over_its_memory_bound_is_replaced(test_models_dir, launch, child_pids):
    server = launch(test_models_dir, env={"IIK_HEAVY_WORKER_MAX_MIB": "16"})
    content = json.dumps({"targets": targets(10_000, 11), "fields": ["dofs"]}).encode()
    [worker] = wait_for_workers(server, child_pids)
    first = post(server, "solve/batch", content)
    assert first.status_code == 200
    [replacement] = wait_for_workers(server, child_pids, exclude=(worker,))
    assert post(server, "solve/batch", content).content == first.content
    assert re.search(rf"worker \d+ \(pid {worker}\) retired after a request: \d+ MiB of its own memory, over the "
                     r"16 MiB bound", server.log())
    assert replacement != worker


def _alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False
