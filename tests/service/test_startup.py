"""Start-up: the background warm-up and the lean parent of ``--workers``, on real ``iik serve`` processes.

- With an empty numba cache (``NUMBA_CACHE_DIR`` a fresh directory) the server answers plain
  solves as soon as it serves, while refinement, 6-DOF, tracking and candidates compile in the
  background; ``/readyz`` is 200 and lists what is still warming. Requests that need those
  kernels, sent right after start, wait (their deadline allowing) and get exactly the answers
  the warm server gives, a body of over 200 KB included.
- With ``--workers 2``, both workers answer (each connection's owner is read from /proc), the
  parent has imported neither numpy nor numba (its memory maps hold none of their shared
  objects) and is far smaller than a worker, and killing it stops the workers.
"""
from __future__ import annotations

import json
import os
import signal
import socket
import threading
import time
from pathlib import Path

import httpx
import numpy as np
import pytest
from websockets.sync.client import connect

from iik_core.bvh import read_bvh

LEG = "cmu/right_leg"
from service.heavy import STEP as HEAVY_STEP
from service.warmup import BACKGROUND

STEPS = list(BACKGROUND)  # the entry points compiled in the background, in their order
BOUND = 300.0  # seconds any wait here may take at most (a cold compile on a busy machine)


# --- helpers ---------------------------------------------------------------------------------

def leg_path(solvers, mocap_file) -> np.ndarray:
    """Real targets: the right toe's limb-space path over 131_03 (the hop), every 8th frame."""
    limb = solvers[LEG].limb
    dofs = limb.continuous_dofs(read_bvh(mocap_file("cmu", "131_03.bvh")))[200:296:8]
    return limb.forward(dofs)[:, -1]


def requests_needing_the_warm_up(path: np.ndarray) -> list[tuple[str, dict]]:
    """One of each kind the background warm-up compiles for, as (operation path, body)."""
    target, nxt = path[0].tolist(), path[1].tolist()
    quarter_turn = [0.9238795325112867, 0.0, 0.3826834323650898, 0.0]
    return [
        ("solve", {"target": target, "refine": True}),
        ("solve", {"target": target, "orientation": quarter_turn, "hint": [0.0, -5.0, 8.0], "refine": True}),
        ("refine", {"target": nxt, "dofs": [0.0] * 9}),
        ("candidates", {"target": target, "max_candidates": 4}),
        ("solve/batch", {"targets": path.tolist(), "sequence": True}),
        # Over 200 KB: read whole before it waits (a body left unread would meet the body timeout).
        ("solve/batch", {"targets": np.tile(path, (400, 1)).tolist(), "refine": True}),
    ]


def tracked_messages(path: np.ndarray) -> list[str]:
    return [json.dumps({"id": i, "op": "solve", "model": LEG, "target": t, "track": "hop"})
            for i, t in enumerate(path.tolist())]


def post_all(url: str, requests: list[tuple[str, dict]]) -> list[dict]:
    answers = []
    for operation, body in requests:
        answer = httpx.post(f"{url}/v1/models/{LEG}/{operation}", json=body, timeout=BOUND)
        assert answer.status_code == 200, (operation, answer.text)
        answers.append(answer.json())
    return answers


def stream_all(server, messages: list[str]) -> list[dict]:
    with connect(server.ws_url, open_timeout=30) as ws:
        out = []
        for message in messages:
            ws.send(message)
            out.append(json.loads(ws.recv(timeout=BOUND)))
    return out


def readyz(server) -> httpx.Response:
    return httpx.get(server.url + "/readyz", timeout=30)


def rss_kib(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    raise AssertionError(f"no VmRSS for {pid}")


def cmdline(pid: int) -> str:
    return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")


def alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def socket_inodes(pid: int) -> set[int]:
    inodes = set()
    for fd in Path(f"/proc/{pid}/fd").iterdir():
        try:
            target = os.readlink(fd)
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(int(target[len("socket:["):-1]))
    return inodes


def server_side_inode(server_port: int, client_port: int) -> int | None:
    """The inode of the accepted socket of the connection from ``client_port``, from /proc/net/tcp."""
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        for line in Path(table).read_text().splitlines()[1:]:
            fields = line.split()
            local, remote = fields[1].rsplit(":", 1)[1], fields[2].rsplit(":", 1)[1]
            if int(local, 16) == server_port and int(remote, 16) == client_port:
                return int(fields[9])
    return None


def solve_on_new_connection(port: int) -> tuple[bytes, socket.socket]:
    """A plain solve over a fresh keep-alive connection: the answer's status line and the still-open socket."""
    body = json.dumps({"target": [0.0, -7.0, 0.5]}).encode()
    sock = socket.create_connection(("127.0.0.1", port), timeout=30)
    sock.sendall(b"POST /v1/models/cmu/left_arm/solve HTTP/1.1\r\nHost: test\r\nContent-Type: application/json\r\n"
                 b"Content-Length: %d\r\n\r\n%s" % (len(body), body))
    received = b""
    while b"\r\n\r\n" not in received:
        chunk = sock.recv(65536)
        assert chunk, "the server closed the connection without answering"
        received += chunk
    return received.split(b"\r\n", 1)[0], sock


# --- the background warm-up ------------------------------------------------------------------

def test_requests_sent_during_the_warm_up_wait_and_get_the_warm_answers(test_models_dir, launch, tmp_path,
                                                                        solvers, mocap_file):
    # An empty cache: the kernels beyond the plain lookup compile for seconds (about 30 s on 2 cores).
    # A deadline longer than that, so the requests wait rather than get 503 warming
    # (test_warm_up_bodies.py), and a body timeout shorter.
    server = launch(test_models_dir, env={"NUMBA_CACHE_DIR": str(tmp_path / "numba-cache"), "IIK_REQUEST_TIMEOUT": "600",
                                          "IIK_BODY_TIMEOUT": "2"}, warm=False)
    path = leg_path(solvers, mocap_file)
    during = readyz(server)
    assert during.status_code == 200 and during.json()["status"] == "ready"
    warming = during.json()["warming"]
    # The entry points in their order, then the heavy-work processes starting.
    assert warming and warming == [step for step in [*STEPS, HEAVY_STEP] if step in warming], during.json()

    # A refined solve waits only for refine's kernels: it is answered while the other entry
    # points still compile, and /readyz no longer lists refine.
    first = httpx.post(f"{server.url}/v1/models/{LEG}/solve", json={"target": path[0].tolist(), "refine": True},
                       timeout=BOUND)
    log_then, after_first = server.log(), readyz(server).json()
    assert first.status_code == 200 and first.json()["refined"], first.text
    assert "warm-up: refine ready in" in log_then and "warm-up done" not in log_then, log_then
    assert "refine" not in after_first.get("warming", []) and after_first.get("warming"), after_first

    heavy, early = {}, {}

    def send_heavy() -> None:
        heavy["answers"] = post_all(server.url, requests_needing_the_warm_up(path))
        heavy["stream"] = stream_all(server, tracked_messages(path))

    thread = threading.Thread(target=send_heavy)
    thread.start()
    # A plain solve is answered while the refined one waits for the compiler.
    plain = httpx.post(f"{server.url}/v1/models/{LEG}/solve", json={"target": path[0].tolist()}, timeout=30)
    early["waiting"] = thread.is_alive()
    thread.join(timeout=BOUND)
    assert not thread.is_alive(), "the requests sent during the warm-up were not answered"
    assert plain.status_code == 200 and early["waiting"]

    ready = readyz(server)
    assert ready.status_code == 200 and ready.json() == {"status": "ready"}
    assert post_all(server.url, requests_needing_the_warm_up(path)) == heavy["answers"]
    assert stream_all(server, tracked_messages(path)) == heavy["stream"]
    assert all("result" in answer for answer in heavy["stream"]) and heavy["stream"][-1]["result"]["tracked"]
    log = server.log()
    assert f"plain solves warm, warming {', '.join(STEPS)}" in log
    assert "warm-up done: every entry point of 3 model(s) ready in" in log
    assert "Traceback" not in log


def test_a_server_with_a_warm_cache_is_ready_with_nothing_warming(test_models_dir, launch):
    server = launch(test_models_dir)  # returns once /readyz lists nothing warming
    assert readyz(server).json() == {"status": "ready"}
    log = server.log()
    assert log.index("model(s) ready from") < log.index("listening on") < log.index("warm-up done")


# --- lean workers ----------------------------------------------------------------------------

def test_two_workers_answer_and_the_parent_loads_nothing(test_models_dir, launch, child_pids):
    server = launch(test_models_dir, "--workers", "2")
    parent = server.process.pid
    port = int(server.url.rsplit(":", 1)[1])
    deadline = time.monotonic() + BOUND
    workers: list[int] = []
    while time.monotonic() < deadline and (len(workers) < 2 or server.log().count("model(s) ready from") < 2):
        workers = [pid for pid in child_pids(parent) if "spawn_main" in cmdline(pid)]
        time.sleep(0.2)
    assert len(workers) == 2, [cmdline(pid) for pid in child_pids(parent)]

    # Both answer: each connection's accepted socket belongs to the worker that answered it.
    answered_by, held = set(), []
    for _ in range(200):
        status, sock = solve_on_new_connection(port)
        held.append(sock)
        assert status == b"HTTP/1.1 200 OK", status
        inode = server_side_inode(port, sock.getsockname()[1])
        answered_by |= {pid for pid in workers if inode in socket_inodes(pid)}
        if answered_by == set(workers):
            break
    for sock in held:
        sock.close()
    assert answered_by == set(workers)

    # The parent: the same process, now the lean supervisor, without numpy, numba or a model.
    assert "-m service.cli" in cmdline(parent)
    maps = Path(f"/proc/{parent}/maps").read_text()
    assert "numba" not in maps and "numpy" not in maps
    for worker in workers:
        worker_maps = Path(f"/proc/{worker}/maps").read_text()
        assert "numba" in worker_maps and "numpy" in worker_maps  # what the check above would see
        assert rss_kib(parent) * 4 < rss_kib(worker)
    log = server.log()
    assert "5 model file(s) under" in log and log.count("loaded model cmu/right_leg:") == 2

    # Killed outright, the parent takes its workers with it (their parent-death signal).
    server.process.send_signal(signal.SIGKILL)
    server.process.wait(timeout=30)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and any(alive(pid) for pid in workers):
        time.sleep(0.2)
    assert not any(alive(pid) for pid in workers), "workers outlived their parent"


def test_workers_report_the_files_they_skip(test_models_dir, launch):
    server = launch(test_models_dir, "--workers", "2")
    deadline = time.monotonic() + BOUND
    while server.log().count("model(s) ready from") < 2 and time.monotonic() < deadline:
        time.sleep(0.2)
    broken = test_models_dir / "cmu" / "broken.iikm"
    assert server.log().count(f"skipped model file {broken}: checksum mismatch") == 2  # once per worker


def test_workers_with_no_model_files_name_the_directory(tmp_path, launch):
    empty = tmp_path / "no-models"
    empty.mkdir()
    server = launch(empty, "--workers", "2")
    assert readyz(server).status_code == 503
    line = next(line for line in server.log().splitlines() if "no model file" in line)
    assert str(empty) in line and "--models-dir" in line


@pytest.mark.parametrize("workers", ["1", "2"])
def test_a_stop_during_the_warm_up_is_clean(test_models_dir, launch, tmp_path, workers):
    server = launch(test_models_dir, "--workers", workers, env={"NUMBA_CACHE_DIR": str(tmp_path / "numba-cache")},
                    warm=False)
    deadline = time.monotonic() + BOUND
    while server.log().count("model(s) ready from") < int(workers) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert "warming" in readyz(server).json()  # an empty cache: the compiler is still at work
    server.process.send_signal(signal.SIGTERM)
    assert server.process.wait(timeout=60) == 0
    log = server.log()
    assert "Finished server process" in log and "warm-up done" not in log
