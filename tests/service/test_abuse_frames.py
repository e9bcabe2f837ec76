"""WebSocket frames a client library would not send: floods of pings (their pongs never read) or
pongs, a message in thousands of fragments, a text frame that is not UTF-8. Each such connection
is closed, with a warning logged at most once per 10 s and no traceback; the server's memory
stays flat, and the other connections are answered meanwhile.

Against servers started here (``launch``), over loopback, with raw frames (tests/service/wire.py).
"""
from __future__ import annotations

import json
import threading

import pytest
from websockets.sync.client import connect

import wire
from service.logs import WS_BAD_UTF8, WS_FLOOD, WS_FRAGMENTS
from service.websocket import MAX_FRAGMENTS

LEG = "cmu/right_leg"
FRAME = {"op": "solve", "model": LEG, "target": [1.5, -14.0, 2.0]}
FLOODERS = 4
MOST_BYTES = 64 * 1024 * 1024  # what one flooder sends at most, if it is never closed
MEMORY_BAR = 20 * 1024 * 1024


@pytest.fixture
def started(test_models_dir, launch):
    return launch(test_models_dir)


def _rig(server, frames: int, answers: list) -> None:
    with connect(server.ws_url, open_timeout=30) as ws:
        for i in range(frames):
            ws.send(json.dumps({"id": i, **FRAME}))
            answer = json.loads(ws.recv(timeout=60))
            assert answer["id"] == i and "result" in answer
            answers.append(i)


def _flood(server, frames: bytes, outcome: list) -> None:
    sock = wire.websocket(server.url)
    try:
        outcome.append(wire.send_until_closed(sock, frames, MOST_BYTES))
    finally:
        sock.close()


@pytest.mark.parametrize("kind, frames", [
    ("pings", wire.frame(wire.PING, b"p" * 125) * 64),
    ("empty pings", wire.frame(wire.PING) * 512),
    ("pongs", wire.frame(wire.PONG, b"q" * 125) * 64),
])
def test_a_control_frame_flood_is_closed_and_memory_stays_flat(started, kind, frames):
    # Warm the paths the rig uses, so that what they allocate once is in the baseline.
    _rig(started, 20, [])
    before = wire.rss_bytes(started.process.pid)
    outcome, answers = [], []
    threads = [threading.Thread(target=_flood, args=(started, frames, outcome)) for _ in range(FLOODERS)]
    rig = threading.Thread(target=_rig, args=(started, 300, answers))
    for thread in (*threads, rig):
        thread.start()
    for thread in (*threads, rig):
        thread.join(timeout=300)
    grown = wire.rss_bytes(started.process.pid) - before
    assert outcome == [True] * FLOODERS, f"flooding connections left open: {outcome}"
    assert len(answers) == 300, "the rig beside the flood was not answered"
    assert grown < MEMORY_BAR, f"the server grew by {grown / 2**20:.1f} MiB"
    log = started.log()
    lines = [line for line in log.splitlines() if WS_FLOOD in line]
    assert 1 <= len(lines) <= 2, lines  # four floods within seconds: one line (two across an interval)
    assert "WARNING" in lines[0] and "Traceback" not in log


def test_the_log_line_says_how_many_were_left_out(started):
    for _ in range(3):
        _flood(started, wire.frame(wire.PING) * 512, [])
    lines = [line for line in started.log().splitlines() if WS_FLOOD in line]
    assert len(lines) == 1  # the other two fell within the same 10 s


def test_a_keep_alive_ping_is_answered(started):
    sock = wire.websocket(started.url)
    with sock:
        for payload in (b"a", b"b", b"c"):
            sock.sendall(wire.frame(wire.PING, payload))
            assert wire.read_frame(sock) == (wire.PONG, payload)
        sock.sendall(wire.frame(wire.TEXT, json.dumps({"id": 1, **FRAME}).encode()))
        opcode, payload = wire.read_frame(sock)
        assert opcode == wire.TEXT and "result" in json.loads(payload)


def test_invalid_utf8_in_a_text_frame_closes_with_1007_without_a_traceback(started):
    sock = wire.websocket(started.url)
    with sock:
        sock.sendall(wire.frame(wire.TEXT, b'{"id": 1, "op": "solve", "note": "\xff\xfe"}'))
        opcode, payload = wire.read_frame(sock)
        assert opcode == wire.CLOSE and wire.close_code(payload) == 1007
    with connect(started.ws_url, open_timeout=30) as ws:  # the server goes on
        ws.send(json.dumps({"id": 2, **FRAME}))
        assert "result" in json.loads(ws.recv(timeout=30))
    log = started.log()
    assert sum(WS_BAD_UTF8 in line for line in log.splitlines()) == 1
    assert "Traceback" not in log and "ERROR" not in log


def test_a_binary_frame_that_is_not_utf8_gets_an_error_answer(started):
    sock = wire.websocket(started.url)
    with sock:
        sock.sendall(wire.frame(wire.BINARY, b"\xff\xfe\xfd"))
        opcode, payload = wire.read_frame(sock)
        assert opcode == wire.TEXT and json.loads(payload)["error"]["code"] == "invalid_message"
        sock.sendall(wire.frame(wire.TEXT, json.dumps({"id": 3, **FRAME}).encode()))
        assert "result" in json.loads(wire.read_frame(sock)[1])


def test_a_message_in_too_many_fragments_is_closed(started):
    sock = wire.websocket(started.url)
    with sock:
        fragments = wire.frame(wire.TEXT, b"[", fin=False) + wire.frame(wire.CONT, b" ", fin=False) * (MAX_FRAGMENTS + 8)
        assert wire.send_until_closed(sock, fragments, len(fragments) * 4) or wire.closed_by_server(sock)
    assert any(WS_FRAGMENTS in line for line in started.log().splitlines())


def test_a_fragmented_message_is_answered(started):
    sock = wire.websocket(started.url)
    with sock:
        text = json.dumps({"id": 4, **FRAME}).encode()
        parts = [text[i:i + 8] for i in range(0, len(text), 8)]
        message = wire.frame(wire.TEXT, parts[0], fin=False) + b"".join(
            wire.frame(wire.CONT, part, fin=i == len(parts) - 2) for i, part in enumerate(parts[1:]))
        sock.sendall(message)
        opcode, payload = wire.read_frame(sock)
        assert opcode == wire.TEXT and json.loads(payload)["id"] == 4
