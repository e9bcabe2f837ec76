"""Drives the Python client (service/client.py, service/client_space.py) against a running server
as the plan file says, and prints one JSON line per answer, as the C# and Godot check programs
do: tests/clients/test_python.py compares them with the server's own answers (checks.py).

Run in a process of its own (``python client_check.py PLAN.json``) so that it uses the client
as a user's program does, with nothing of the test's process shared.
"""
from __future__ import annotations

import asyncio
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[3]))  # the project, as an installed user has it

from service.client import AsyncClient, Client, ServiceError  # noqa: E402
from service.client_space import (GODOT, UNITY, UNREAL, Axes, LimbSpace, aim_bone, quat_multiply,  # noqa: E402
                                  quat_to_matrix)

ENGINES = {"unity": UNITY, "godot": GODOT, "unreal": UNREAL}


def emit(kind: str, **fields) -> None:
    print(json.dumps({"kind": kind, **fields}), flush=True)


def http_part(plan: dict) -> None:
    model, targets = plan["model"], plan["targets"]
    with Client(plan["url"]) as client:
        for i, target in enumerate(targets):
            emit("http_solve", i=i, answer=client.solve(model, target))
            emit("http_refine", i=i, answer=client.solve(model, target, refine=True))
        emit("http_batch", answers=client.solve_batch(model, targets))
        case = plan["orientation_case"]
        emit("http_batch_6dof", answers=client.solve_batch(
            model, targets, refine=True, orientations=[case["orientation"], None, None], hints=[None, [0, -7, 5], None]))
        emit("http_candidates", answers=client.candidates(model, targets[0], max_candidates=4))
        emit("http_detail", answer=client.model(model))
        space = client.space(model)
        axes = Axes.from_space(model, space)
        emit("space", answer=space, forward=axes.forward.tolist(), up=axes.up.tolist(), right=axes.right.tolist())
        try:
            client.solve("cmu/no_such_limb", targets[0])
        except ServiceError as err:
            emit("error", what="unknown_model", status=err.status, code=err.code)
        try:
            client.solve(model, targets[0], orientation=[1, 1, 1, 1])
        except ServiceError as err:
            emit("error", what="non_unit_orientation", status=err.status, code=err.code, message=err.message)
        emit("http_orientation", answer=client.solve(model, case["target"], refine=True, orientation=case["orientation"]))
    try:
        Client("localhost:8000")
    except ValueError as err:
        emit("error", what="bad_url", message=str(err))


def stream_part(plan: dict) -> None:
    model, targets = plan["model"], plan["targets"]
    with Client(plan["url"]) as client, client.stream() as stream:
        for i, target in enumerate(targets):
            emit("ws_solve", i=i, answer=stream.solve(model, target))
        emit("ws_many", answers=stream.many([{"op": "solve", "model": model, "target": t, "refine": True}
                                             for t in targets]))
        try:
            stream.solve("cmu/no_such_limb", targets[0])
        except ServiceError as err:
            emit("error", what="ws_unknown_model", code=err.code)
        # One frame of three limbs whose middle one is refused: the others' answers stay.
        mixed = stream.many([{"op": "solve", "model": model, "target": targets[0]},
                             {"id": "bad", "op": "solve", "model": "cmu/no_such_limb", "target": targets[0]},
                             {"op": "solve", "model": model, "target": targets[1]}])
        emit("ws_many_mixed", answers=[a if isinstance(a, dict) else
                                       {"item": a.item, "model": a.model, "request_id": a.request_id, "code": a.code,
                                        "text": str(a)} for a in mixed])
        path = plan["track_path"]
        track = stream.track(model, "check-track")
        for i, target in enumerate(path):
            emit("ws_track", i=i, answer=track.solve(target))
        track.reset()
        emit("ws_track_reset", answer=track.solve(path[0]))
        # The same path as frames of array messages, through Track.request.
        framed = stream.track(model, "check-frames")
        answers = [stream.many([framed.request(target)])[0] for target in path]
        framed.reset()
        answers.append(stream.many([framed.request(path[0])])[0])
        emit("ws_track_requests", answers=answers)


def limits_part(plan: dict) -> None:
    """The limits option on every call that takes it, for a target only "soft" meets."""
    case = plan["limits_case"]
    model, target = case["model"], case["target"]
    with Client(plan["url"]) as client:
        for limits in ("strict", "soft"):
            emit("http_limits", limits=limits, answer=client.solve(model, target, refine=True, limits=limits))
            start = client.solve(model, target)["dofs"]
            emit("http_limits_calls", limits=limits, start=start,
                 batch=client.solve_batch(model, [target], refine=True, limits=limits),
                 candidates=client.candidates(model, target, max_candidates=2, limits=limits),
                 refine=client.refine(model, target, start, limits=limits))
        emit("http_limits_default", answer=client.solve(model, target, refine=True))
        try:
            client.solve(model, target, refine=True, limits="hard")
        except ValueError as err:
            emit("error", what="bad_limits", message=str(err))
        with client.stream() as stream:
            for limits in ("strict", "soft"):
                track = stream.track(model, f"limits-{limits}")
                emit("ws_limits_track", limits=limits, answer=track.solve(target, limits=limits))
                [framed] = stream.many([stream.track(model, f"framed-{limits}").request(target, limits=limits)])
                emit("ws_limits_track_request", limits=limits, answer=framed)
            try:
                stream.track(model, "limits-bad").solve(target, limits="Soft")
            except ValueError as err:
                emit("error", what="ws_bad_limits", message=str(err))
    emit("async_limits", answer=asyncio.run(_async_strict(plan["url"], model, target)))


async def _async_strict(url: str, model: str, target) -> dict:
    async with AsyncClient(url) as client:
        return await client.solve(model, target, refine=True, limits="strict")


def pose_part(plan: dict) -> None:
    """The engine guide's recipe in Unity's axes, as the C# check: a turned and leaning
    character, its answer posed by aiming bones in arbitrary poses, then their forward kinematics."""
    model = plan["model"]
    with Client(plan["url"]) as client:
        pelvis = quat_multiply(_axis_angle([0, 1, 0], 30), _axis_angle([1, 0, 0], 10))
        hip = [0.4, 9.0, -2.0]
        space = LimbSpace(pelvis, hip, UNITY, Axes.from_space(model, client.space(model)))
        world_target = space.to_world(plan["targets"][1])
        answer = client.solve(model, space.to_limb(world_target), refine=True)
    wanted = space.to_world(answer["positions"])
    rotations = [_axis_angle([1, 2, 3], 50), _axis_angle([-1, 0, 2], 120), _axis_angle([0, 0, 1], -70)]
    position = np.array(hip)
    posed = [position.tolist()]
    for i, rotation in enumerate(rotations):
        length = float(np.linalg.norm(np.subtract(answer["positions"][i + 1], answer["positions"][i])))
        aimed = aim_bone(rotation, position, [0, 1, 0], wanted[i + 1])
        position = position + quat_to_matrix(aimed) @ np.array([0.0, 1.0, 0.0]) * length
        posed.append(position.tolist())
    emit("pose", posed=posed, wanted=wanted, target_world=world_target, error=answer["error"])


def conversions_part(plan: dict) -> None:
    for k, case in enumerate(plan["conversions"]):
        engine = ENGINES[case["engine"]]
        space = LimbSpace(case["parent_wxyz"], case["origin"], engine, Axes.for_skeleton(case["model_axes"]))
        to_limb = [space.to_limb(p) for p in case["points"]]
        rot_to_limb = [space.rotation_to_limb(r, case["rest_wxyz"]) for r in case["rotations"]]
        emit("conversion", case=k, to_limb=to_limb, round_trip=[space.to_world(p) for p in to_limb],
             rot_to_limb=rot_to_limb, rot_round_trip=[space.rotation_to_world(r, case["rest_wxyz"]) for r in rot_to_limb],
             all_at_once=space.to_limb(case["points"]))


def _axis_angle(axis, degrees) -> list[float]:
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    half = np.radians(degrees) / 2
    return [float(np.cos(half)), *(np.sin(half) * axis).tolist()]


def main() -> int:
    plan = json.loads(Path(sys.argv[1]).read_text())
    http_part(plan)
    stream_part(plan)
    limits_part(plan)
    pose_part(plan)
    conversions_part(plan)
    emit("done")
    return 0


if __name__ == "__main__":
    sys.exit(main())
