"""HTTP requests that are tried again, and the API key on the wire, for every client (Python
sync and async, Godot, C#), through a relay in front of the tests' server (doors.py says what
each case does and what is checked)."""
from __future__ import annotations

import asyncio
import json
import subprocess

import pytest

import checks
import doors
from faults import Relay
from support import HERE, MODEL, PROJECT, godot_project, require_tool, run_godot
from service.client import AsyncClient, Client, ServiceError


@pytest.fixture
def relay(server):
    with Relay(int(server.url.rsplit(":", 1)[1])) as started:
        doors.arm(started)
        yield started


@pytest.fixture(scope="module")
def target(plan) -> list:
    return plan["targets"][0]


@pytest.fixture(scope="module")
def expected(http, target) -> dict:
    return checks.post(http, f"/v1/models/{MODEL}/solve", {"target": target})


def _outcome(name: str, call) -> dict:
    try:
        return {"kind": "http", "case": name, "ok": True, "answer": call()}
    except ServiceError as err:
        return {"kind": "http", "case": name, "ok": False, "status": err.status, "code": err.code}


def test_python_sync(relay, target, expected):
    lines = []
    with Client(relay.url, api_key=doors.KEY) as client:
        for case in doors.plan(relay.url, MODEL, target)["cases"]:
            client.retry = case["retry"]
            lines.append(_outcome(case["name"], lambda: client.solve(MODEL, target)))
        with client.stream() as stream:
            lines.append({"kind": "stream", "answer": stream.solve(MODEL, target)})
    doors.check(relay, lines, expected, checks.same)


def test_python_async(relay, target, expected):
    async def run():
        lines = []
        async with AsyncClient(relay.url, api_key=doors.KEY) as client:
            for case in doors.plan(relay.url, MODEL, target)["cases"]:
                client.retry = case["retry"]
                try:
                    lines.append({"kind": "http", "case": case["name"], "ok": True,
                                  "answer": await client.solve(MODEL, target)})
                except ServiceError as err:
                    lines.append({"kind": "http", "case": case["name"], "ok": False, "status": err.status,
                                  "code": err.code})
            async with client.stream() as stream:
                lines.append({"kind": "stream", "answer": await stream.solve(MODEL, target)})
        return lines

    doors.check(relay, asyncio.run(run()), expected, checks.same)


def _lines(stdout: str) -> list[dict]:
    return [json.loads(line) for line in stdout.splitlines() if line.startswith("{")]


def test_godot(relay, target, expected, tmp_path):
    project = godot_project(tmp_path / "godot", HERE / "godot" / "retry_check.gd")
    plan_file = tmp_path / "plan.json"
    plan_file.write_text(json.dumps(doors.plan(relay.url, MODEL, target)))
    run = run_godot(project, "res://retry_check.gd", {"IIK_PLAN": str(plan_file)})
    doors.check(relay, _lines(run.stdout), expected, checks.same)


def test_csharp(relay, target, expected, tmp_path):
    mcs, mono = require_tool("mcs"), require_tool("mono")
    exe = tmp_path / "RetryCheck.exe"
    sources = sorted((PROJECT / "clients" / "csharp").glob("*.cs"))
    build = subprocess.run([mcs, "-warnaserror+", "-out:" + str(exe), "-r:System.Net.Http.dll", *map(str, sources),
                            str(HERE / "csharp" / "RetryCheck.cs")], capture_output=True, text=True, timeout=300)
    assert build.returncode == 0, build.stdout + build.stderr
    plan_file = tmp_path / "plan.json"
    plan_file.write_text(json.dumps(doors.plan(relay.url, MODEL, target)))
    run = subprocess.run([mono, str(exe), str(plan_file)], capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    doors.check(relay, _lines(run.stdout), expected, checks.same)


@pytest.mark.parametrize("key", ["", " padded", "line\nbreak", "caf\u00e9"])
def test_python_refuses_a_key_it_cannot_send_without_echoing_it(key):
    with pytest.raises(ValueError, match="api_key must be") as raised:
        Client("http://127.0.0.1:8000", api_key=key)
    assert key.strip() == "" or key.strip() not in str(raised.value)
