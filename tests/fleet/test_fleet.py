"""deploy/fleet.sh and deploy/haproxy.cfg, run for real: HAProxy in front of `iik serve` replicas.

The fleet comes up with every replica in HAProxy's rotation; HAProxy balances new
connections by leastconn and answers exactly what a replica answers directly (HTTP and
WebSocket); ``status`` tells ready, draining and down apart; rigs streaming through HAProxy
survive one replica killed and another restarted, every frame answered exactly once; ``up``
fails clearly and leaves nothing behind; ``down`` stops everything.
"""
from __future__ import annotations

import asyncio
import json
import os
import signal
import socket
import sys
from collections import Counter
from contextlib import ExitStack
from pathlib import Path

import httpx
import pytest
from websockets.sync.client import connect

sys.path.insert(0, str(Path(__file__).parent))
from conftest import PROJECT, REPLICAS, Fleet, alive, cmdline, new_fleet, port_is_free  # noqa: E402
from rig import REPLICA_HEADER, Rig  # noqa: E402

MODEL = "cmu/right_leg"


# --- up ---------------------------------------------------------------------------------------------

def test_up_starts_every_replica_behind_haproxy(fleet):
    lines = fleet.status()
    assert [line.index for line in lines] == list(range(1, REPLICAS + 1))
    for line in lines:
        assert line.state == "ready", lines
        assert line.port == fleet.replica_port(line.index)
        assert line.pid and alive(line.pid)
        assert f" serve --host 127.0.0.1 --port {line.port} " in cmdline(line.pid)
        assert httpx.get(fleet.replica_url(line.index) + "/readyz").json() == {"status": "ready"}
    assert fleet.haproxy_states() == {f"iik{i}": "UP" for i in range(1, REPLICAS + 1)}
    assert httpx.get(fleet.url + "/readyz").status_code == 200

    # HAProxy runs deploy/haproxy.cfg itself: only the server lines are the fleet's own.
    rendered = (fleet.dir / "haproxy.cfg").read_text().splitlines()
    template = (PROJECT / "deploy" / "haproxy.cfg").read_text().splitlines()
    servers = [line.split() for line in rendered if line.strip().startswith("server ")]
    assert servers == [["server", f"iik{i}", f"127.0.0.1:{fleet.replica_port(i)}"] for i in range(1, REPLICAS + 1)]
    assert [line for line in rendered if not line.strip().startswith("server ")] == \
           [line for line in template if not line.strip().startswith("server ")]


def test_new_connections_go_to_the_replica_with_fewest(fleet):
    # One WebSocket on each replica; close one of them, and the next connection goes to the
    # replica that now has none (round robin would pick iik1, the next in turn).
    with ExitStack() as stack:
        sockets = [stack.enter_context(connect(fleet.ws_url)) for _ in range(REPLICAS)]
        where = [ws.response.headers[REPLICA_HEADER] for ws in sockets]
        assert sorted(where) == [f"iik{i}" for i in range(1, REPLICAS + 1)]
        for freed in ("iik3", "iik2"):
            k = where.index(freed)
            sockets[k].close()
            sockets[k] = stack.enter_context(connect(fleet.ws_url))
            where[k] = sockets[k].response.headers[REPLICA_HEADER]
            assert where[k] == freed


# --- answers through HAProxy are the replicas' answers ---------------------------------------------

HTTP_CASES = [
    ("solve", f"/v1/models/{MODEL}/solve", {"target": [-3.0, -14.0, 1.0]}),
    ("refined", f"/v1/models/{MODEL}/solve", {"target": [-3.0, -14.0, 1.0], "refine": True}),
    ("previous", f"/v1/models/{MODEL}/solve",
     {"target": [-3.0, -14.0, 1.2], "previous": [5.4, 5.4, -14.9, -4.9, -11.9, 37.4, 1.2, 17.6, -2.9]}),
    ("batch", f"/v1/models/{MODEL}/solve/batch",
     {"targets": [[-3.0, -14.0, 1.0 + 0.05 * i] for i in range(40)], "sequence": True}),
    ("batch-dofs", f"/v1/models/{MODEL}/solve/batch",
     {"targets": [[0.0, -15.0, 3.0], [-3.0, -14.0, 1.0]], "refine": True, "fields": ["dofs", "error"]}),
    ("candidates", f"/v1/models/{MODEL}/candidates", {"target": [-3.0, -14.0, 1.0], "max_candidates": 4}),
    ("refine", f"/v1/models/{MODEL}/refine", {"target": [-3.0, -14.0, 1.0], "dofs": [0.0] * 9}),
    ("bad-target", f"/v1/models/{MODEL}/solve", {"target": [1.0, 2.0]}),
    ("unknown-model", "/v1/models/cmu/no_such_limb/solve", {"target": [1.0, 2.0, 3.0]}),
]


@pytest.mark.parametrize("name, path, body", HTTP_CASES, ids=[c[0] for c in HTTP_CASES])
def test_http_answers_through_haproxy_equal_direct_ones(fleet, name, path, body):
    raw = json.dumps(body)
    headers = {"content-type": "application/json"}
    with httpx.Client(timeout=60) as client:
        direct = [client.post(fleet.replica_url(i) + path, content=raw, headers=headers) for i in range(1, REPLICAS + 1)]
        # Several through HAProxy, so that more than one replica answers.
        through = [client.post(fleet.url + path, content=raw, headers=headers) for _ in range(REPLICAS)]
    expected = direct[0]
    assert expected.status_code in (200, 404, 422)
    for answer in direct[1:] + through:
        assert answer.status_code == expected.status_code
        assert answer.headers["content-type"] == expected.headers["content-type"]
        assert answer.json() == expected.json()
        assert ("server-timing" in answer.headers) == ("server-timing" in expected.headers)
    assert all(REPLICA_HEADER.lower() in a.headers for a in through)
    assert REPLICA_HEADER.lower() not in expected.headers


def _stream(url: str) -> list:
    """A rig's session: 30 frames of two tracked limbs in one array message each, a reset, a
    candidates request and a bad message; the answers in order."""
    answers = []
    with connect(url, compression=None) as ws:
        for frame in range(30):
            message = [{"id": [frame, limb], "op": "solve", "model": model, "track": f"t{limb}",
                        "target": [x, -14.0 + 0.02 * frame, 1.0 + 0.03 * frame]}
                       for limb, (model, x) in enumerate((("cmu/right_leg", -3.0), ("cmu/left_leg", 3.0)))]
            if frame == 20:
                message[0]["reset"] = True
            ws.send(json.dumps(message))
            answers.append(json.loads(ws.recv(timeout=60)))
        ws.send(json.dumps({"id": "c", "op": "candidates", "model": MODEL, "target": [-3.0, -14.0, 1.0]}))
        answers.append(json.loads(ws.recv(timeout=60)))
        ws.send("{not json")
        answers.append(json.loads(ws.recv(timeout=60)))
    return answers


def test_websocket_stream_through_haproxy_equals_direct(fleet):
    direct = _stream(fleet.replica_url(1).replace("http", "ws") + "/v1/stream")
    tracked = [[limb["result"]["tracked"] for limb in frame] for frame in direct[:30]]
    assert tracked[0] == [False, False] and tracked[1] == [True, True]  # a track starts, then tracks
    assert tracked[20] == [False, True]  # the reset limb starts afresh
    assert "error" in direct[-1] and direct[-1]["id"] is None
    for _ in range(2):  # two connections through HAProxy: two replicas
        assert _stream(fleet.ws_url) == direct


# --- status -----------------------------------------------------------------------------------------

def test_status_tells_ready_draining_and_down(ready_fleet):
    fleet = ready_fleet
    # HAProxy's drain state (no new connections) is draining.
    assert fleet.admin("set server iik/iik2 state drain").strip() == ""
    assert fleet.states() == {1: "ready", 2: "draining", 3: "ready"}
    assert fleet.admin("set server iik/iik2 state ready").strip() == ""
    fleet.wait_until("replica 2 ready again", lambda: fleet.states()[2] == "ready")

    # Killed: down, no pid, and HAProxy takes it out of rotation.
    old = fleet.pids()[3]
    done = fleet.run("kill", "3")
    assert "killed" in done.stdout
    assert not alive(old)
    line = fleet.status()[2]
    assert (line.index, line.port, line.pid, line.state) == (3, fleet.replica_port(3), None, "down")
    fleet.wait_until("HAProxy marks iik3 down", lambda: fleet.haproxy_states()["iik3"].startswith("DOWN"))
    again = fleet.run("kill", "3")
    assert again.returncode == 0 and "already down" in again.stdout
    fleet.run("restart", "3")
    assert fleet.states()[3] == "ready" and fleet.haproxy_states()["iik3"] == "UP"
    assert fleet.pids()[3] not in (None, old)

    # A replica being restarted is draining until it has exited. It is held stopped
    # (SIGSTOP) so that the moment lasts: the SIGTERM waits until it is let go.
    old = fleet.pids()[1]
    os.kill(old, signal.SIGSTOP)
    try:
        restart = fleet.start("restart", "1")
        fleet.wait_until("replica 1 draining", lambda: fleet.states()[1] == "draining")
    finally:
        os.kill(old, signal.SIGCONT)
    assert restart.wait(timeout=600) == 0, (fleet.dir / "fleet-restart-1.out").read_text()
    assert not alive(old)
    assert fleet.states() == {1: "ready", 2: "ready", 3: "ready"}
    assert fleet.pids()[1] not in (None, old)


def test_commands_refuse_what_they_cannot_do(fleet):
    for args, words in [
        (("kill", "0"), "no replica '0'"), (("kill", str(REPLICAS + 1)), f"replicas 1 to {REPLICAS}"),
        (("restart", "one"), "no replica 'one'"), (("up", "0"), "from 1 to 64"),
        (("up", "2"), "already running"), (("frobnicate",), "unknown command"),
    ]:
        done = fleet.run(*args, check=False)
        assert done.returncode != 0, args
        assert words in done.stderr, (args, done.stderr)
    assert fleet.states() == {i: "ready" for i in range(1, REPLICAS + 1)}


# --- chaos ------------------------------------------------------------------------------------------

async def _chaos(fleet: Fleet, rigs: list[Rig], killed: int, restarted: int) -> dict:
    stop = asyncio.Event()
    tasks = [asyncio.create_task(rig.run(stop)) for rig in rigs]
    for rig in rigs:
        await asyncio.wait_for(rig.connected.wait(), timeout=60)
        assert rig.replica, "HAProxy named no replica on the upgrade"
    await asyncio.sleep(2)
    before = {rig.name: rig.replica for rig in rigs}
    await asyncio.to_thread(fleet.run, "kill", str(killed))
    await asyncio.sleep(2)
    middle = {rig.name: rig.replica for rig in rigs}
    await asyncio.to_thread(fleet.run, "restart", str(restarted))
    await asyncio.sleep(2)
    stop.set()
    await asyncio.gather(*tasks)
    return {"before": before, "middle": middle}


def test_rigs_come_back_through_other_replicas_every_frame_answered_once(ready_fleet):
    fleet = ready_fleet
    killed, restarted = 1, 2
    rigs = [Rig(fleet.ws_url, f"rig{i}") for i in range(6)]
    seen = asyncio.run(_chaos(fleet, rigs, killed, restarted))
    assert Counter(seen["before"].values()) == {f"iik{i}": 2 for i in range(1, REPLICAS + 1)}  # leastconn

    for rig in rigs:
        frames = len(rig.first_sent)
        assert frames > 100, f"{rig.name} sent only {frames} frames"
        assert rig.lost() == [], f"{rig.name}: frames never answered"
        assert rig.duplicated() == [], f"{rig.name}: frames answered more than once"
        assert rig.unknown() == []
        assert [a for a in rig.answers if a.error] == []
        first, second = seen["before"][rig.name], seen["middle"][rig.name]
        expected = int(first == f"iik{killed}") + int(second == f"iik{restarted}")
        assert len(rig.reconnects) == expected, (rig.name, first, second, rig.reconnects)
        for reconnect in rig.reconnects:
            assert reconnect.connected_at is not None
            assert reconnect.replica_after not in (reconnect.replica_before, f"iik{killed}")
        for connection in range(1, len(rig.reconnects) + 1):
            answers = [a for a in rig.answers if a.connection == connection]
            # The first frame on a new connection resets both tracks (answered afresh, not
            # tracked); every frame after it is tracked again.
            assert answers[0].reset and answers[0].tracked == (False, False), (rig.name, answers[:3])
            assert all(a.tracked == (True, True) for a in answers[1:]), (rig.name, answers[:5])
            assert not any(a.reset for a in answers[1:])
    assert sum(len(rig.reconnects) for rig in rigs) >= 4  # the killed replica's 2 rigs and the restarted one's

    assert fleet.states() == {killed: "down", restarted: "ready", 3: "ready"}


# --- up's errors, and down ----------------------------------------------------------------------------

def test_up_names_a_missing_haproxy(tmp_path):
    fleet = new_fleet(tmp_path / "run", IIK_FLEET_HAPROXY=str(tmp_path / "no-haproxy"))
    done = fleet.run("up", "1", check=False)
    assert done.returncode == 1
    assert "haproxy not found" in done.stderr and "apt-get install -y haproxy" in done.stderr


def test_up_names_a_port_taken(tmp_path):
    fleet = new_fleet(tmp_path / "run")
    for port, words in [(fleet.port, f"port {fleet.port} on 127.0.0.1 (HAProxy's, IIK_FLEET_PORT) is taken"),
                        (fleet.replica_port(2), f"port {fleet.replica_port(2)} on 127.0.0.1 (replica 2;")]:
        with socket.socket() as holder:
            holder.bind(("127.0.0.1", port))
            holder.listen()
            done = fleet.run("up", "3", check=False)
        assert done.returncode == 1
        assert words in done.stderr, done.stderr
        assert fleet.processes() == []


def test_up_names_a_replica_that_exits_and_stops_the_rest(tmp_path):
    fleet = new_fleet(tmp_path / "run", IIK_MODELS_DIR=str(tmp_path / "no-models"))
    done = fleet.run("up", "2", check=False)
    assert done.returncode == 1
    log = fleet.dir / "replica-1.log"
    assert f"replica 1 (port {fleet.replica_port(1)}) exited before it was ready" in done.stderr
    assert str(log) in done.stderr
    assert "no-models does not exist" in done.stderr  # the replica's own error, from its log
    assert fleet.processes() == []
    assert port_is_free(fleet.port)


def test_up_names_a_replica_that_never_gets_ready(tmp_path):
    empty = tmp_path / "empty-models"
    empty.mkdir()
    # Long enough for the replica to be serving (its /readyz answers 503: no model) however
    # busy the machine is.
    fleet = new_fleet(tmp_path / "run", IIK_MODELS_DIR=str(empty), IIK_FLEET_READY_TIMEOUT="40")
    done = fleet.run("up", "1", check=False)
    assert done.returncode == 1
    assert f"replica 1 (port {fleet.replica_port(1)}, pid" in done.stderr
    assert "was not ready after 40 s (its /readyz: unready" in done.stderr, done.stderr
    assert str(fleet.dir / "replica-1.log") in done.stderr
    assert fleet.processes() == []


def test_down_stops_everything_and_says_so_twice(tmp_path):
    fleet = new_fleet(tmp_path / "run")
    fleet.run("up", "1")
    running = fleet.processes()
    assert len(running) == 2  # HAProxy and the replica
    done = fleet.run("down")
    assert "stopped 2 process(es)" in done.stdout
    assert fleet.processes() == []
    assert all(not alive(pid) for pid, _ in running)
    assert port_is_free(fleet.port) and port_is_free(fleet.replica_port(1))
    assert (fleet.dir / "replica-1.log").exists() and (fleet.dir / "haproxy.log").exists()
    again = fleet.run("down")
    assert again.returncode == 0 and "nothing running" in again.stdout
    assert fleet.states() == {1: "down"}
    status = fleet.run("status")
    assert "HAProxy is not running" in status.stderr


def test_down_without_any_fleet_is_fine(tmp_path):
    fleet = Fleet(tmp_path / "never", 1, 2)
    done = fleet.run("down")
    assert done.returncode == 0 and "nothing running" in done.stdout
    done = fleet.run("status", check=False)
    assert done.returncode == 1 and "no fleet in" in done.stderr
