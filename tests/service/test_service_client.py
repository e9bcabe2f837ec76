"""service.client (sync and async) against the running server."""
from __future__ import annotations

import asyncio

import numpy as np
import pytest

from iik_core.serialize import batch_to_dicts, solution_to_dict
from service.client import AsyncClient, Backoff, Client, ServiceError

LEG, ARM = "cmu/right_leg", "cmu/left_arm"
TARGET = [1.5, -14.0, 2.0]


@pytest.fixture
def client(server):
    with Client(server.url) as c:
        yield c


def test_sync_http_calls_match_core(client, solvers, assert_same):
    solver = solvers[LEG]
    assert client.health() == {"status": "ok"}
    assert LEG in [m["id"] for m in client.models()]
    assert client.model(LEG)["dof"] == solver.limb.dof
    assert_same(client.solve(LEG, TARGET, refine=True), solution_to_dict(solver.limb, solver.solve(TARGET, refine=True)))
    targets = np.array([TARGET, [0.0, -15.0, 3.0], [9.0, 9.0, 9.0]])
    assert_same(client.solve_batch(LEG, targets), batch_to_dicts(solver.limb, solver.solve_batch(targets)))
    assert_same(client.candidates(LEG, TARGET, max_candidates=3),
                [solution_to_dict(solver.limb, s) for s in solver.candidates(TARGET, 3)])
    dofs = np.zeros(solver.limb.dof)
    assert_same(client.refine(LEG, TARGET, dofs, max_iterations=20),
                solution_to_dict(solver.limb, solver.refine(TARGET, dofs, max_iterations=20)))


def test_sync_errors_carry_status_code_and_message(client):
    with pytest.raises(ServiceError) as raised:
        client.solve("cmu/nothing", TARGET)
    assert raised.value.status == 404 and raised.value.code == "unknown_model" and "cmu/nothing" in raised.value.message
    with pytest.raises(ServiceError) as raised:
        client.refine(LEG, TARGET, [0.0, 0.0])
    assert raised.value.status == 422 and raised.value.fields[0]["field"] == "dofs"


def test_client_refuses_non_finite_values_before_sending(client):
    with pytest.raises(ValueError, match="finite"):
        client.solve(LEG, [float("nan"), 0, 0])
    with pytest.raises(ValueError, match="finite"):
        client.solve_batch(LEG, [[0, 0, float("inf")]])


def test_unreachable_server_is_a_connection_error():
    with Client("http://127.0.0.1:9", timeout=2) as dead:
        with pytest.raises(ServiceError) as raised:
            dead.health()
    assert raised.value.code == "connection_error" and raised.value.status is None


def test_sync_stream(client, solvers, assert_same):
    leg, arm = solvers[LEG], solvers[ARM]
    arm_target = arm.model.fk_table.end_effectors[7].tolist()
    with client.stream() as stream:
        assert_same(stream.solve(LEG, TARGET), solution_to_dict(leg.limb, leg.solve(TARGET)))
        frame = stream.many([
            {"op": "solve", "model": LEG, "target": TARGET, "refine": True},
            {"op": "solve", "model": ARM, "target": arm_target},
        ])
        assert_same(frame, [solution_to_dict(leg.limb, leg.solve(TARGET, refine=True)),
                            solution_to_dict(arm.limb, arm.solve(arm_target))])
        assert len(stream.candidates(LEG, TARGET, max_candidates=2)) <= 2
        assert stream.refine(ARM, arm_target, [0.0] * arm.limb.dof)["refined"] is True
        with pytest.raises(ServiceError) as raised:
            stream.solve("cmu/nothing", TARGET)
        assert raised.value.code == "unknown_model" and raised.value.status is None
        # Pipelining: send several, then read the answers in order.
        for i in range(5):
            stream.send({"id": f"p{i}", "op": "solve", "model": LEG, "target": TARGET})
        assert [stream.receive()["id"] for _ in range(5)] == [f"p{i}" for i in range(5)]


def test_async_client_and_stream(server, solvers, assert_same):
    solver = solvers[LEG]
    expected = solution_to_dict(solver.limb, solver.solve(TARGET))

    async def scenario():
        async with AsyncClient(server.url) as client:
            assert (await client.health()) == {"status": "ok"}
            assert LEG in [m["id"] for m in await client.models()]
            assert (await client.model(LEG))["id"] == LEG
            assert_same(await client.solve(LEG, TARGET), expected)
            assert len(await client.solve_batch(LEG, [TARGET] * 3)) == 3
            assert len(await client.candidates(LEG, TARGET)) >= 1
            assert (await client.refine(LEG, TARGET, [0.0] * solver.limb.dof))["refined"] is True
            with pytest.raises(ServiceError) as raised:
                await client.solve(LEG, [1.0, 2.0])
            assert raised.value.status == 422
            async with client.stream() as stream:
                assert_same(await stream.solve(LEG, TARGET), expected)
                assert len(await stream.many([{"op": "solve", "model": LEG, "target": TARGET}] * 4)) == 4
                for i in range(3):
                    await stream.send({"id": i, "op": "solve", "model": LEG, "target": TARGET})
                seen = []
                async for answer in stream:
                    seen.append(answer["id"])
                    if len(seen) == 3:
                        break
                assert seen == [0, 1, 2]

    asyncio.run(scenario())


def test_stream_answers_hold_only_the_fields_asked_for(client, solvers, assert_same):
    solver = solvers[LEG]
    whole = solution_to_dict(solver.limb, solver.solve(TARGET, refine=True))
    with client.stream() as stream:
        compact = stream.solve(LEG, TARGET, refine=True, fields=["dofs", "error", "reachable"])
        assert set(compact) == {"dofs", "error", "reachable"}
        assert_same(compact, {key: whole[key] for key in ("dofs", "error", "reachable")})
        track = stream.track(LEG, "right-leg", fields=["dofs"])
        frames = [track.solve(TARGET), track.solve([1.4, -14.1, 2.1])]
        assert all(set(frame) == {"dofs"} and len(frame["dofs"]) == solver.limb.dof for frame in frames)
        with pytest.raises(ServiceError) as raised:
            stream.solve(LEG, TARGET, fields=["dofs", "no_such_key"])
        assert "no_such_key" in raised.value.message
    with pytest.raises(TypeError, match="fields"):
        with client.stream() as stream:
            stream.solve(LEG, TARGET, fields="dofs")

    async def scenario():
        async with AsyncClient(client.base_url) as async_client, async_client.stream() as stream:
            track = stream.track(LEG, "right-leg", fields=["dofs", "error"])
            frame = await track.solve(TARGET)
            assert set(frame) == {"dofs", "error"}
            assert set(await stream.solve(LEG, TARGET, fields=["reachable"])) == {"reachable"}

    asyncio.run(scenario())


# --- staying connected: the policy's own rules (the reconnects themselves: tests/clients/test_reconnect.py) ---

def test_backoff_grows_to_its_cap_with_jitter():
    policy = Backoff(first_delay=0.05, max_delay=2.0)
    for attempt in range(12):
        ceiling = min(2.0, 0.05 * 2 ** attempt)
        delays = [policy.delay(attempt) for _ in range(200)]
        assert all(ceiling / 2 <= d <= ceiling for d in delays), (attempt, min(delays), max(delays))
        assert len(set(delays)) > 1  # jittered: rigs dropped together do not come back in step
    assert policy.delay(10_000) <= 2.0


@pytest.mark.parametrize("fields", [{"first_delay": 0}, {"first_delay": 3.0, "max_delay": 2.0}, {"give_up_after": 0}])
def test_backoff_refuses_settings_that_cannot_work(fields):
    with pytest.raises(ValueError, match="Backoff"):
        Backoff(**fields)


def test_staying_connected_is_on_by_default(server):
    with Client(server.url) as client, client.stream() as stream:
        assert client.retry is True and stream.backoff == Backoff()
    with Client(server.url, retry=False, reconnect=False) as client, client.stream() as stream:
        assert client.retry is False and stream.backoff is None
        assert stream.closed is False
    assert stream.closed is True
    with pytest.raises(ValueError, match="reconnect must be"):
        Client(server.url, reconnect="yes")


def test_a_closed_stream_says_so(client):
    stream = client.stream()
    stream.close()
    with pytest.raises(ServiceError) as raised:
        stream.solve(LEG, TARGET)
    assert raised.value.code == "closed"
    assert list(stream) == []  # iterating a closed stream ends at once
