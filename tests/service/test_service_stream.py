"""The WebSocket /v1/stream against the running server: answers, ids, order, errors, limits, many clients."""
from __future__ import annotations

import asyncio
import base64
import json
import os
import socket
import struct
from urllib.parse import urlsplit

import numpy as np
import pytest
from websockets.asyncio.client import connect as connect_async
from websockets.sync.client import connect

from iik_core.serialize import solution_to_dict
from service.settings import Settings

LEG, ARM, DM = "cmu/right_leg", "cmu/left_arm", "deepmimic/right_leg"
DEFAULTS = Settings(models_dir=".")
TARGET = [1.5, -14.0, 2.0]


@pytest.fixture
def ws(server):
    with connect(server.ws_url, max_size=64 * 2**20, compression=None, open_timeout=30) as socket:
        yield socket
        # Whatever the test sent, the connection still answers.
        socket.send(json.dumps({"id": "last", "op": "solve", "model": LEG, "target": TARGET}))
        assert "result" in json.loads(socket.recv(timeout=30))


def exchange(socket, message) -> dict | list:
    socket.send(message if isinstance(message, (str, bytes)) else json.dumps(message))
    return json.loads(socket.recv(timeout=30))


def solve_request(request_id, model, target, **fields) -> dict:
    return {"id": request_id, "op": "solve", "model": model, "target": list(map(float, target)), **fields}


def test_solve_matches_core(ws, solvers, assert_same):
    solver = solvers[LEG]
    for refine in (False, True):
        answer = exchange(ws, solve_request(1, LEG, TARGET, refine=refine))
        assert answer["id"] == 1
        assert_same(answer["result"], solution_to_dict(solver.limb, solver.solve(TARGET, refine=refine)))


def test_candidates_and_refine_match_core(ws, solvers, assert_same):
    solver = solvers[ARM]
    target = solver.model.fk_table.end_effectors[10].tolist()
    answer = exchange(ws, {"id": "c", "op": "candidates", "model": ARM, "target": target, "max_candidates": 3})
    expected = [solution_to_dict(solver.limb, s) for s in solver.candidates(target, 3)]
    assert answer["id"] == "c"
    assert_same(answer["result"], {"candidates": expected})
    dofs = [5.0] * solver.limb.dof
    answer = exchange(ws, {"id": "r", "op": "refine", "model": ARM, "target": target, "dofs": dofs})
    assert_same(answer["result"], solution_to_dict(solver.limb, solver.refine(target, dofs)))


@pytest.mark.parametrize("request_id", [0, 7, -3, 2.5, "frame-1", "", {"frame": 3, "limb": "leg"}, [1, 2], None, True])
def test_ids_are_echoed(ws, request_id):
    answer = exchange(ws, solve_request(request_id, LEG, TARGET))
    assert answer["id"] == request_id and "result" in answer


def test_missing_id_is_null(ws):
    answer = exchange(ws, {"op": "solve", "model": LEG, "target": TARGET})
    assert answer["id"] is None and "result" in answer


def test_array_of_one_frame_answers_in_order(ws, solvers, assert_same):
    requests = [
        solve_request("right_leg", LEG, TARGET),
        solve_request("left_arm", ARM, solvers[ARM].model.fk_table.end_effectors[3]),
        solve_request("dm", DM, solvers[DM].model.fk_table.end_effectors[5], refine=True),
        {"id": "cands", "op": "candidates", "model": LEG, "target": TARGET},
    ]
    answers = exchange(ws, requests)
    assert [a["id"] for a in answers] == ["right_leg", "left_arm", "dm", "cands"]
    for request, answer in zip(requests[:3], answers):
        solver = solvers[request["model"]]
        expected = solver.solve(request["target"], refine=request.get("refine", False))
        assert_same(answer["result"], solution_to_dict(solver.limb, expected))


def test_empty_array(ws):
    assert exchange(ws, []) == []


def test_bad_items_in_an_array_keep_their_place(ws):
    answers = exchange(ws, [
        solve_request(1, LEG, TARGET),
        "not a request",
        {"id": 3, "op": "fly", "model": LEG},
        {"id": 4, "op": "solve", "model": "cmu/none", "target": TARGET},
        {"id": 5, "op": "solve", "model": LEG, "target": [1, 2]},
        {"id": 6, "op": "refine", "model": LEG, "target": TARGET, "dofs": [0, 0]},
        solve_request(7, LEG, TARGET),
    ])
    assert [a["id"] for a in answers] == [1, None, 3, 4, 5, 6, 7]
    assert "result" in answers[0] and "result" in answers[-1]
    codes = [a["error"]["code"] for a in answers[1:-1]]
    assert codes == ["invalid_request", "unknown_op", "unknown_model", "invalid_request", "invalid_request"]
    assert answers[4]["error"]["fields"][0]["field"] == "target"
    assert "9 DOF" in answers[5]["error"]["message"]


@pytest.mark.parametrize("message", ["hello", "{", '{"id": 1, "op": "solve"', "", "   ", "\x00\x01"])
def test_non_json_text_gets_an_error_with_null_id(ws, message):
    answer = exchange(ws, message)
    assert answer["id"] is None and answer["error"]["code"] == "invalid_json"


@pytest.mark.parametrize("message", ["42", '"solve"', "null", "true"])
def test_json_that_is_not_a_request(ws, message):
    answer = exchange(ws, message)
    assert answer["id"] is None and answer["error"]["code"] == "invalid_request"


def test_non_finite_literal_makes_the_message_unreadable(ws):
    answer = exchange(ws, '{"id": 9, "op": "solve", "model": "cmu/right_leg", "target": [NaN, 1, 2]}')
    assert answer["id"] is None and "NaN or Infinity" in answer["error"]["message"]


@pytest.mark.parametrize("fields, code, words", [
    ({"op": "solve", "target": TARGET}, "invalid_request", "model"),
    ({"op": "solve", "model": 5, "target": TARGET}, "invalid_request", "model"),
    ({"op": "solve_batch", "model": LEG, "targets": [TARGET]}, "unknown_op", "solve, candidates, refine"),
    ({"model": LEG, "target": TARGET}, "unknown_op", "got null"),
    ({"op": "solve", "model": "nobody/nothing", "target": TARGET}, "unknown_model", "nobody/nothing"),
    ({"op": "solve", "model": LEG, "target": [1, 2, 1e10]}, "invalid_request", "target[2]"),
    ({"op": "solve", "model": LEG, "target": TARGET, "refin": True}, "invalid_request", "refin"),
    ({"op": "candidates", "model": LEG, "target": TARGET, "max_candidates": 0}, "invalid_request", "max_candidates"),
])
def test_bad_requests_are_answered_with_their_id(ws, fields, code, words):
    answer = exchange(ws, {"id": "x", **fields})
    assert answer["id"] == "x" and answer["error"]["code"] == code and words in answer["error"]["message"]


def test_binary_frames(ws):
    answer = exchange(ws, json.dumps(solve_request(1, LEG, TARGET)).encode())
    assert answer["id"] == 1 and "result" in answer
    answer = exchange(ws, b"\xff\xfe\x00garbage")
    assert answer["id"] is None and answer["error"]["code"] == "invalid_message"


def test_oversize_message_is_answered_and_the_connection_stays_open(ws):
    answer = exchange(ws, " " * (DEFAULTS.ws_max_message_bytes + 1))
    assert answer["id"] is None and answer["error"]["code"] == "message_too_large"
    assert str(DEFAULTS.ws_max_message_bytes) in answer["error"]["message"]


def test_array_over_the_batch_limit(ws):
    answer = exchange(ws, [{}] * (DEFAULTS.batch_limit + 1))
    assert answer["id"] is None and answer["error"]["code"] == "batch_too_large"
    assert "IIK_BATCH_LIMIT" in answer["error"]["message"] and "split them into 2 messages" in answer["error"]["message"]


def test_frame_over_the_hard_limit_closes_with_1009(server):
    # Only the frame header is sent, declaring a payload above the hard limit: the server must
    # close from the declared length alone, with 1009 (message too big).
    parts = urlsplit(server.url)
    with socket.create_connection((parts.hostname, parts.port), timeout=30) as sock:
        key = base64.b64encode(os.urandom(16)).decode()
        sock.sendall((f"GET /v1/stream HTTP/1.1\r\nHost: {parts.netloc}\r\nUpgrade: websocket\r\n"
                      f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n\r\n").encode())
        handshake = b""
        while b"\r\n\r\n" not in handshake:
            handshake += sock.recv(4096)
        assert b" 101 " in handshake.split(b"\r\n", 1)[0]
        leftover = handshake.split(b"\r\n\r\n", 1)[1]
        header = struct.pack("!BBQ", 0x81, 0x80 | 127, DEFAULTS.ws_hard_limit_bytes + 1) + os.urandom(4)
        sock.sendall(header)
        frame = leftover
        while len(frame) < 4:
            chunk = sock.recv(4096)
            if not chunk:
                break
            frame += chunk
    assert frame[0] == 0x88, frame[:20]  # a close frame
    assert struct.unpack("!H", frame[2:4])[0] == 1009


def test_large_array_is_answered(ws, solvers, assert_same):
    solver = solvers[LEG]
    targets = np.resize(solver.model.fk_table.end_effectors, (2000, 3)) + 0.05
    answers = exchange(ws, [solve_request(i, LEG, t) for i, t in enumerate(targets)])
    assert [a["id"] for a in answers] == list(range(2000))
    assert_same(answers[1234]["result"], solution_to_dict(solver.limb, solver.solve(targets[1234])))


# --- many clients -----------------------------------------------------------------------------

CLIENTS, PER_CLIENT = 32, 40


async def one_client(url: str, index: int, targets: np.ndarray, results: dict) -> None:
    async with connect_async(url, max_size=None, compression=None, open_timeout=30) as socket:
        # Pipelined: every request is sent before the first answer is read.
        for seq, target in enumerate(targets):
            request = solve_request({"client": index, "seq": seq}, LEG, target, refine=bool(seq % 2))
            await socket.send(json.dumps(request))
        results[index] = [json.loads(await socket.recv()) for _ in targets]


async def slow_reader(url: str, stop: asyncio.Event) -> None:
    """Sends far more than it reads: its answers pile up until the server cannot write to it."""
    async with connect_async(url, max_size=None, compression=None) as socket:
        batch = [solve_request(i, LEG, TARGET) for i in range(100)]
        for _ in range(60):
            await socket.send(json.dumps(batch))
        await stop.wait()


async def crowd(url: str, all_targets: list[np.ndarray]) -> dict:
    results: dict[int, list] = {}
    stop = asyncio.Event()
    slow = asyncio.create_task(slow_reader(url, stop))
    await asyncio.sleep(0.2)
    try:
        # A generous guard, not a speed requirement: it fails instead of hanging if one client stalls the rest.
        await asyncio.wait_for(
            asyncio.gather(*(one_client(url, i, t, results) for i, t in enumerate(all_targets))), timeout=120)
    finally:
        stop.set()
        await slow
    return results


def test_32_clients_in_parallel_each_get_their_own_answers_in_order(server, solvers, assert_same):
    solver = solvers[LEG]
    rng = np.random.default_rng(11)
    ends = solver.model.fk_table.end_effectors
    all_targets = [ends[rng.integers(0, len(ends), PER_CLIENT)] + rng.normal(scale=0.2, size=(PER_CLIENT, 3))
                   for _ in range(CLIENTS)]
    results = asyncio.run(crowd(server.ws_url, all_targets))
    assert sorted(results) == list(range(CLIENTS))
    for index, answers in results.items():
        assert [a["id"] for a in answers] == [{"client": index, "seq": s} for s in range(PER_CLIENT)]
        for seq, answer in enumerate(answers):
            expected = solver.solve(all_targets[index][seq], refine=bool(seq % 2))
            assert_same(answer["result"], solution_to_dict(solver.limb, expected))
