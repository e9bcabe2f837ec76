"""Streams that come back: each client (Python sync and async, Godot, C#) against a real
``iik serve`` killed (SIGKILL) or restarted (SIGTERM, then started again on the same port)
mid-stream, through a relay that records the wire (faults.py, rigs.py say what is checked).
"""
from __future__ import annotations

import asyncio
import json
import subprocess
import sys

import pytest

import rigs
from faults import Relay, Replica, http_503, unauthorized_401
from support import HERE, PROJECT, godot_project, heldout_frames, require_tool, run_godot
from service.client import AsyncClient, Backoff, Client, ServiceError

KINDS = ["kill", "restart"]


@pytest.fixture(scope="module")
def replica(tmp_path_factory, request):
    started = Replica(tmp_path_factory.mktemp("replica"))
    started.start()
    yield started
    started.stop()
    if request.session.testsfailed:
        sys.stderr.write(f"\n----- iik serve log ({started.log_path}) -----\n{started.log()[-20000:]}\n")


@pytest.fixture(scope="module")
def path():
    toes, _ = heldout_frames(step=3, count=rigs.FRAMES)
    return toes.tolist()


@pytest.fixture
def relay(replica):
    if not replica.running():  # a failed test may have left it down
        replica.start()
    with Relay(replica.port) as started:
        yield started
    started.wait_action()


def disrupt(replica, kind: str):
    """The relay's action: the replica goes away mid-stream, and comes back on the same port."""
    def action():
        if kind == "kill":
            replica.kill()
        else:
            replica.terminate()
            assert replica.exit_codes[-1] == 0, f"iik serve exited with {replica.exit_codes[-1]} on SIGTERM"
        replica.start()
    return action


# --- Python -------------------------------------------------------------------------------------

def _answer_line(answer: dict, tracks: dict) -> dict:
    if "error" in answer:
        return {"id": answer.get("id"), "error": answer["error"]}
    return {"id": answer["id"], "track": tracks[answer["id"]], "tracked": answer["result"].get("tracked", False)}


def _event_line(event) -> dict:
    return {"attempts": event.attempts, "code": event.code, "resent": list(event.resent)}


def sync_rig(url: str, path: list, reconnect) -> tuple[list, list, dict | None]:
    answers, events, tracks = [], [], {}
    with Client(url, api_key=rigs.KEY, reconnect=reconnect, on_reconnect=events.append) as client, \
            client.stream() as stream:
        try:
            next_id = 0
            for target in rigs.targets(path):
                for name in rigs.TRACKS:
                    next_id += 1
                    tracks[next_id] = name
                    stream.send({"id": next_id, "op": "solve", "model": rigs.MODEL, "target": target, "track": name})
                for _ in rigs.TRACKS:
                    answers.append(_answer_line(stream.receive(), tracks))
        except ServiceError as err:
            return answers, [_event_line(e) for e in events], {"code": err.code, "message": err.message}
    return answers, [_event_line(e) for e in events], None


def async_rig(url: str, path: list, reconnect) -> tuple[list, list, dict | None]:
    """One task sends, another reads with ``async for``, as the asyncio client's docs show."""
    answers, events, tracks = [], [], {}

    async def report(event):  # a coroutine callback is awaited
        events.append(event)

    async def run():
        async with AsyncClient(url, api_key=rigs.KEY, reconnect=reconnect, on_reconnect=report) as client, \
                client.stream() as stream:
            arrived = asyncio.Event()

            async def read():
                async for answer in stream:
                    answers.append(_answer_line(answer, tracks))
                    arrived.set()
                    if len(answers) == rigs.FRAMES * len(rigs.TRACKS):
                        return

            reader = asyncio.create_task(read())
            next_id = 0
            try:
                for frame, target in enumerate(rigs.targets(path)):
                    for name in rigs.TRACKS:
                        next_id += 1
                        tracks[next_id] = name
                        await stream.send({"id": next_id, "op": "solve", "model": rigs.MODEL, "target": target,
                                           "track": name})
                    while len(answers) < len(rigs.TRACKS) * (frame + 1) and not reader.done():
                        arrived.clear()
                        waiter = asyncio.ensure_future(arrived.wait())
                        await asyncio.wait([reader, waiter], return_when=asyncio.FIRST_COMPLETED)
                        waiter.cancel()
                    if reader.done():
                        break
                await reader
            except ServiceError as err:
                reader.cancel()
                return {"code": err.code, "message": err.message}
            return None

    failure = asyncio.run(run())
    return answers, [_event_line(e) for e in events], failure


PYTHON_RIGS = {"sync": sync_rig, "async": async_rig}


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("flavour", sorted(PYTHON_RIGS))
def test_python_stream_comes_back(flavour, kind, replica, relay, path):
    # The sync rig runs with the defaults (reconnect on, Backoff()); the other with a give-up
    # beyond any restart's length, so that a slow machine cannot fail it.
    reconnect = True if flavour == "sync" else Backoff(give_up_after=rigs.GIVE_UP_AFTER)
    relay.hold_at(rigs.HOLD_AT, disrupt(replica, kind))
    answers, reconnects, failure = PYTHON_RIGS[flavour](relay.url, path, reconnect)
    relay.wait_action()
    assert failure is None, failure
    rigs.check_came_back(relay, answers, reconnects, close_code=1012 if kind == "restart" else None)


@pytest.mark.parametrize("flavour", sorted(PYTHON_RIGS))
def test_python_stream_with_reconnect_off_reports_the_loss(flavour, replica, relay, path):
    relay.hold_at(rigs.HOLD_AT, disrupt(replica, "kill"))
    answers, reconnects, failure = PYTHON_RIGS[flavour](relay.url, path, False)
    relay.wait_action()
    rigs.check_failed(relay, answers, reconnects, failure)
    assert "reconnect is off" in failure["message"]


def test_python_stream_retries_a_503_upgrade_but_not_a_401(replica, relay, path):
    """A reconnect refused with a 5xx (a load balancer with no replica ready) is tried again; one
    refused with a 4xx (a key no longer valid) is final, and said at once."""
    def action():
        relay.answer_next(http_503(), unauthorized_401(), upgrades=True)
        disrupt(replica, "restart")()

    relay.hold_at(rigs.HOLD_AT, action)
    answers, reconnects, failure = sync_rig(relay.url, path, Backoff(give_up_after=rigs.GIVE_UP_AFTER))
    relay.wait_action()
    assert failure == {"code": "unauthorized", "message": failure["message"]} and "API key" in failure["message"]
    upgrades = [r for c in relay.connections for r in c.requests]
    assert [r["relay_answered"] for r in upgrades[-2:]] == ["HTTP/1.1 503 Service Unavailable", "HTTP/1.1 401 Unauthorized"]
    assert not reconnects


# --- Godot and C#: the rig programs print what they saw ----------------------------------------

def _program_report(stdout: str) -> tuple[list, list, dict | None]:
    lines = [json.loads(line) for line in stdout.splitlines() if line.startswith("{")]
    answers = [{k: v for k, v in d.items() if k != "kind"} for d in lines if d["kind"] == "answer"]
    reconnects = [d for d in lines if d["kind"] == "reconnected"]
    failures = [d for d in lines if d["kind"] == "failed"]
    assert any(d["kind"] == "done" for d in lines), "the rig did not run to its end:\n" + stdout[-3000:]
    return answers, reconnects, failures[0] if failures else None


@pytest.fixture(scope="module")
def godot_rig(tmp_path_factory):
    project = godot_project(tmp_path_factory.mktemp("godot-rig"), HERE / "godot" / "reconnect_check.gd")

    def run(plan: dict) -> tuple[list, list, dict | None]:
        plan_file = project / "plan.json"
        plan_file.write_text(json.dumps(plan))
        return _program_report(run_godot(project, "res://reconnect_check.gd", {"IIK_PLAN": str(plan_file)}).stdout)

    return run


@pytest.mark.parametrize("kind", KINDS)
def test_godot_stream_comes_back(kind, godot_rig, replica, relay, path):
    relay.hold_at(rigs.HOLD_AT, disrupt(replica, kind))
    answers, reconnects, failure = godot_rig(rigs.plan(relay.url, path, reconnect=True))
    relay.wait_action()
    assert failure is None, failure
    # Godot 3's WebSocketClient gives no close code when the close frame and the end of the
    # connection arrive together, as the server sends them on SIGTERM.
    rigs.check_came_back(relay, answers, reconnects, close_code=None)


def test_godot_stream_comes_back_from_a_connection_gone_silent(godot_rig, relay, path):
    """A connection that stays open but answers nothing more (a close handshake Godot 3 does not
    report, a cut cable): after ``answer_timeout`` the stream reconnects and sends it all again."""
    relay.hold_at(rigs.HOLD_AT, lambda: None)  # the relay holds the frames and keeps the connection open
    answers, reconnects, failure = godot_rig(rigs.plan(relay.url, path, reconnect=True, answer_timeout=1.0))
    assert failure is None, failure
    rigs.check_came_back(relay, answers, reconnects, close_code=None)


def test_godot_stream_with_reconnect_off_reports_the_loss(godot_rig, replica, relay, path):
    relay.hold_at(rigs.HOLD_AT, disrupt(replica, "kill"))
    answers, reconnects, failure = godot_rig(rigs.plan(relay.url, path, reconnect=False))
    relay.wait_action()
    rigs.check_failed(relay, answers, reconnects, failure)
    assert "reconnect is off" in failure["message"]


@pytest.fixture(scope="module")
def csharp_rig(tmp_path_factory):
    mcs, mono = require_tool("mcs"), require_tool("mono")
    exe = tmp_path_factory.mktemp("csharp-rig") / "ReconnectCheck.exe"
    sources = sorted((PROJECT / "clients" / "csharp").glob("*.cs"))
    build = subprocess.run([mcs, "-warnaserror+", "-out:" + str(exe), "-r:System.Net.Http.dll", *map(str, sources),
                            str(HERE / "csharp" / "ReconnectCheck.cs")], capture_output=True, text=True, timeout=300)
    assert build.returncode == 0, build.stdout + build.stderr

    def run(plan: dict, relay) -> tuple[list, list, dict | None]:
        plan_file = exe.with_name("plan.json")
        plan_file.write_text(json.dumps(plan))
        done = subprocess.run([mono, str(exe), str(plan_file)], capture_output=True, text=True, timeout=600)
        assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
        answers, reconnects, failure = _program_report(done.stdout)
        return rigs.with_ids(relay, answers), reconnects, failure

    return run


@pytest.mark.parametrize("kind", KINDS)
def test_csharp_stream_comes_back(kind, csharp_rig, replica, relay, path):
    relay.hold_at(rigs.HOLD_AT, disrupt(replica, kind))
    answers, reconnects, failure = csharp_rig(rigs.plan(relay.url, path, reconnect=True), relay)
    relay.wait_action()
    assert failure is None, failure
    # Mono's ClientWebSocket throws "closed without completing the close handshake" on the
    # server's close frame instead of returning it, so its close status is not known here.
    rigs.check_came_back(relay, answers, reconnects, close_code=None)


def test_csharp_stream_with_reconnect_off_reports_the_loss(csharp_rig, replica, relay, path):
    relay.hold_at(rigs.HOLD_AT, disrupt(replica, "kill"))
    answers, reconnects, failure = csharp_rig(rigs.plan(relay.url, path, reconnect=False), relay)
    relay.wait_action()
    rigs.check_failed(relay, answers, reconnects, failure)
    assert "reconnect is off" in failure["message"]
