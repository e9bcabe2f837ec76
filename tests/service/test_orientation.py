"""6-DOF targets and pole hints against the running server, HTTP and WebSocket.

The 6-DOF targets are real poses: a neuron's end effector and end-effector frame, and frames of
the 131_03 capture (the hop) put through ``iik_core``'s forward kinematics. An answer's
orientation error is checked against the angle between the asked quaternion and the answer's
``end_effector_orientation_wxyz``, computed here.
"""
from __future__ import annotations

import json

import numpy as np
import pytest
from websockets.sync.client import connect

from iik_core.bvh import read_bvh
from iik_core.rotations import matrix_to_quaternion_wxyz
from iik_core.serialize import batch_to_dicts, solution_to_dict

LEG, ARM, DM = "cmu/right_leg", "cmu/left_arm", "deepmimic/right_leg"
MODELS = (LEG, ARM, DM)
CLIPS = {LEG: ("cmu", "131_03.bvh"), ARM: ("cmu", "131_03.bvh"), DM: ("deepmimic", "walk.bvh")}
TARGET = [1.5, -14.0, 2.0]
ROUTES = ("solve", "candidates", "refine")


@pytest.fixture(scope="module")
def poses(solvers, mocap_file) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Per model, (end effectors (n, 3), end-effector quaternions (n, 4)) of a dozen captured frames."""
    out = {}
    for model_id, (skeleton, clip) in CLIPS.items():
        limb = solvers[model_id].limb
        dofs = limb.continuous_dofs(read_bvh(mocap_file(skeleton, clip)))
        dofs = dofs[np.linspace(0, len(dofs) - 1, 12).astype(int)]
        out[model_id] = limb.forward(dofs)[:, -1], matrix_to_quaternion_wxyz(limb.end_frames(dofs))
    return out


@pytest.fixture
def ws(server):
    with connect(server.ws_url, max_size=64 * 2**20, compression=None, open_timeout=30) as socket:
        yield socket


def exchange(socket, message):
    socket.send(json.dumps(message))
    return json.loads(socket.recv(timeout=60))


def angle_deg(q1, q2) -> float:
    """The rotation angle between two unit quaternions (q and -q are one rotation)."""
    dot = min(1.0, abs(float(np.dot(q1, q2)) / (np.linalg.norm(q1) * np.linalg.norm(q2))))
    return float(np.degrees(2.0 * np.arccos(dot)))


def solve(http, model_id, **body) -> dict:
    response = http.post(f"/v1/models/{model_id}/solve", json=body)
    assert response.status_code == 200, response.text
    return response.json()


# --- meeting a 6-DOF target ----------------------------------------------------------------------

@pytest.mark.parametrize("model_id", MODELS)
def test_a_captured_6dof_target_is_met(http, solvers, poses, model_id):
    tolerance = solvers[model_id].model.default_tolerance
    for target, orientation in zip(*poses[model_id]):
        answer = solve(http, model_id, target=target.tolist(), orientation=orientation.tolist(), refine=True)
        assert answer["error"] <= tolerance and answer["reachable"] is True
        got = answer["end_effector_orientation_wxyz"]
        assert abs(np.linalg.norm(got) - 1.0) < 1e-9 and got[0] >= 0.0
        assert answer["orientation_error_deg"] <= 0.5
        assert answer["orientation_error_deg"] == pytest.approx(angle_deg(got, orientation), abs=1e-6)


@pytest.mark.parametrize("model_id", MODELS)
def test_a_neuron_pose_is_answered_as_the_core_answers_it(http, solvers, assert_same, model_id):
    """A neuron's own end effector and orientation: the answer is the core's expected posture for
    them, nearer the asked orientation than the plain answer, and refined it meets both."""
    solver = solvers[model_id]
    table = solver.model.fk_table
    for neuron in (0, 17, len(table.end_effectors) - 1):
        target, wanted = table.end_effectors[neuron].tolist(), table.orientations[neuron].tolist()
        answer = solve(http, model_id, target=target, orientation=wanted)
        assert_same(answer, solution_to_dict(solver.limb, solver.solve(target, orientation=wanted)))
        plain = solve(http, model_id, target=target)
        assert answer["orientation_error_deg"] <= angle_deg(plain["end_effector_orientation_wxyz"], wanted) + 1e-9
        refined = solve(http, model_id, target=target, orientation=wanted, refine=True)
        assert refined["reachable"] and refined["orientation_error_deg"] <= 1.0


def test_answers_without_an_orientation_report_theirs_and_no_error(http, solvers):
    for refine in (False, True):
        answer = solve(http, LEG, target=TARGET, refine=refine)
        assert answer["orientation_error_deg"] is None and answer["tracked"] is False
        assert len(answer["end_effector_orientation_wxyz"]) == 4
        # the orientation reported is the answer's own end-effector frame
        limb = solvers[LEG].model.limb
        own = matrix_to_quaternion_wxyz(limb.end_frames(np.array(answer["dofs"])[None]))[0]
        assert angle_deg(answer["end_effector_orientation_wxyz"], own) < 1e-6


def test_orientation_answers_match_the_core(http, solvers, poses, assert_same):
    solver = solvers[LEG]
    target, orientation = poses[LEG][0][3].tolist(), poses[LEG][1][3].tolist()
    hint = [0.0, -7.0, 6.0]
    options = {"orientation": orientation, "orientation_weight": 0.5, "hint": hint, "hint_weight": 0.7}
    for refine in (False, True):
        answer = solve(http, LEG, target=target, refine=refine, **options)
        assert_same(answer, solution_to_dict(solver.limb, solver.solve(target, refine, **options)))
    response = http.post(f"/v1/models/{LEG}/candidates", json={"target": target, "max_candidates": 3, **options})
    expected = [solution_to_dict(solver.limb, s) for s in solver.candidates(target, 3, **options)]
    assert_same(response.json(), {"candidates": expected})
    dofs = [0.0] * solver.limb.dof
    response = http.post(f"/v1/models/{LEG}/refine", json={"target": target, "dofs": dofs, **options})
    assert_same(response.json(), solution_to_dict(solver.limb, solver.refine(target, dofs, **options)))


def test_batch_orientations_and_hints_per_target(http, solvers, poses, assert_same):
    solver = solvers[LEG]
    targets, orientations = poses[LEG]
    per_target = [q.tolist() if i % 2 else None for i, q in enumerate(orientations)]
    hints = [None if i % 3 else [0.0, -7.0, 6.0] for i in range(len(targets))]
    body = {"targets": targets.tolist(), "orientations": per_target, "hints": hints, "refine": True}
    response = http.post(f"/v1/models/{LEG}/solve/batch", json=body)
    assert response.status_code == 200, response.text
    solutions = response.json()["solutions"]
    expected = solver.solve_batch(targets, True, orientations=per_target, hints=hints)
    assert_same(solutions, batch_to_dicts(solver.limb, expected))
    for asked, hint, answer in zip(per_target, hints, solutions):
        assert (answer["orientation_error_deg"] is None) == (asked is None)
        if asked is not None and hint is None:  # a hint of our choosing may pull against the captured pose
            assert answer["orientation_error_deg"] <= 0.5


def test_stream_6dof_solve(ws, solvers, poses, assert_same):
    solver = solvers[ARM]
    target, orientation = poses[ARM][0][5].tolist(), poses[ARM][1][5].tolist()
    answer = exchange(ws, {"id": 1, "op": "solve", "model": ARM, "target": target, "orientation": orientation,
                           "refine": True})
    assert_same(answer["result"], solution_to_dict(solver.limb, solver.solve(target, True, orientation=orientation)))
    assert answer["result"]["orientation_error_deg"] <= 0.5


def test_a_tracked_6dof_path_keeps_the_orientation(ws, solvers, mocap_file):
    solver = solvers[LEG]
    dofs = solver.limb.continuous_dofs(read_bvh(mocap_file("cmu", "131_03.bvh")))[200:320:4]
    targets = solver.limb.forward(dofs)[:, -1]
    orientations = matrix_to_quaternion_wxyz(solver.limb.end_frames(dofs))
    for i, (t, q) in enumerate(zip(targets, orientations)):
        answer = exchange(ws, {"id": i, "op": "solve", "model": LEG, "target": t.tolist(), "orientation": q.tolist(),
                               "track": "foot"})["result"]
        assert answer["error"] <= solver.model.default_tolerance and answer["tracked"] is (i > 0)
        assert answer["orientation_error_deg"] <= 1.0, f"frame {i}"


# --- hints -----------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def bent_targets(solvers, mocap_file) -> dict[str, np.ndarray]:
    """Per model, captured end effectors of frames with the knee or elbow clearly bent (off the
    first joint → end effector line by a tenth of the limb): a straight limb has no side for a
    pole target to choose."""
    out = {}
    for model_id, (skeleton, clip) in CLIPS.items():
        limb = solvers[model_id].limb
        dofs = limb.continuous_dofs(read_bvh(mocap_file(skeleton, clip)))
        positions = limb.forward(dofs[np.linspace(0, len(dofs) - 1, 60).astype(int)])
        ends, knees = positions[:, -1], positions[:, 1]
        axes = ends / np.linalg.norm(ends, axis=1, keepdims=True)
        off_axis = np.linalg.norm(knees - np.sum(knees * axes, axis=1, keepdims=True) * axes, axis=1)
        out[model_id] = ends[off_axis > 0.1 * limb.limb_length][:6]
        assert len(out[model_id]) >= 3, model_id
    return out


@pytest.mark.parametrize("model_id, margin", [(LEG, 0.02), (ARM, 0.02), (DM, 0.0)])
def test_a_hint_moves_the_inner_joint_toward_it(http, solvers, bent_targets, model_id, margin):
    solver = solvers[model_id]
    length = solver.limb.limb_length
    for target in bent_targets[model_id]:
        axis = target / np.linalg.norm(target)
        plain = solve(http, model_id, target=target.tolist(), refine=True)
        knee = np.array(plain["positions"][1])
        side = np.cross(axis, knee - knee.dot(axis) * axis)  # across the plane the limb bends in
        side /= np.linalg.norm(side)
        along = {}
        for sign in (1, -1):
            hint = (knee + sign * 0.5 * length * side).tolist()
            answer = solve(http, model_id, target=target.tolist(), refine=True, hint=hint)
            assert answer["error"] <= solver.model.default_tolerance  # position still wins
            along[sign] = float(np.dot(answer["positions"][1], side))
        assert along[1] > along[-1] + margin * length, along


# --- refused -----------------------------------------------------------------------------------

@pytest.mark.parametrize("route", ROUTES)
@pytest.mark.parametrize("fields, field, words", [
    ({"orientation": [1.0, 1.0, 1.0, 0.0]}, "orientation", "must be a unit quaternion (norm 1.732)"),
    ({"orientation": [0.0, 0.0, 0.0, 0.0]}, "orientation", "unit quaternion (norm 0)"),
    ({"orientation": [1.0, 0.0, 0.0]}, "orientation", "exactly 4 numbers"),
    ({"orientation": [1.0, 0.0, 0.0, 0.0, 0.0]}, "orientation", "exactly 4 numbers"),
    ({"orientation": [1.0, 0.0, "0", 0.0]}, "orientation[2]", "number"),
    ({"orientation": 1.0}, "orientation", "array"),
    ({"orientation": [1.0, 0.0, 0.0, 0.0], "orientation_weight": 1.5}, "orientation_weight", "at most 1"),
    ({"orientation_weight": -0.1}, "orientation_weight", "at least 0"),
    ({"hint": [1.0, 2.0]}, "hint", "exactly 3 numbers"),
    ({"hint": [1.0, 2.0, 3.0], "hint_weight": 2}, "hint_weight", "at most 1"),
    ({"hint": [1.0, 2.0, True]}, "hint[2]", "number"),
])
def test_bad_orientation_and_hint_are_422_naming_the_field(http, route, fields, field, words):
    body = {"target": TARGET, **({"dofs": [0.0] * 9} if route == "refine" else {}), **fields}
    response = http.post(f"/v1/models/{LEG}/{route}", json=body)
    assert response.status_code == 422, response.text
    error = response.json()["error"]
    assert error["fields"][0]["field"] == field and words in error["message"], error
    assert error["message"].startswith(f"{field}: ")


def test_a_nan_orientation_is_422_naming_the_field(http):
    content = b'{"target": [1.5, -14.0, 2.0], "orientation": [NaN, 0, 0, 0]}'
    response = http.post(f"/v1/models/{LEG}/solve", content=content, headers={"content-type": "application/json"})
    assert response.status_code == 422
    error = response.json()["error"]
    assert error["code"] == "invalid_json" and "orientation" in error["message"] and "NaN" in error["message"]
    assert error["fields"][0]["field"] == "orientation"


@pytest.mark.parametrize("fields, field", [
    ({"orientation": [2.0, 0.0, 0.0, 0.0]}, "orientation"),
    ({"orientation": [1.0, 0.0]}, "orientation"),
    ({"hint": [0.0, 1.0]}, "hint"),
    ({"orientation_weight": 3}, "orientation_weight"),
])
def test_bad_orientation_over_the_stream_is_an_error_answer(ws, fields, field):
    answer = exchange(ws, {"id": "q", "op": "solve", "model": LEG, "target": TARGET, **fields})
    assert answer["id"] == "q" and answer["error"]["code"] == "invalid_request"
    assert answer["error"]["fields"][0]["field"] == field
    answer = exchange(ws, {"id": "q", "op": "solve", "model": LEG, "target": TARGET, "track": "t", **fields})
    assert answer["error"]["fields"][0]["field"] == field
    nan = '{"id": 1, "op": "solve", "model": "cmu/right_leg", "target": [1, 2, 3], "orientation": [NaN, 0, 0, 0]}'
    ws.send(nan)
    answer = json.loads(ws.recv(timeout=60))
    assert answer["error"]["code"] == "invalid_json" and "orientation" in answer["error"]["message"]


@pytest.mark.parametrize("fields, field, words", [
    ({"orientations": [[1.0, 0.0, 0.0, 0.0]]}, "orientations", "one entry per target (2), got 1"),
    ({"orientations": [None, None, None]}, "orientations", "one entry per target (2), got 3"),
    ({"hints": [[0.0, 1.0, 2.0]]}, "hints", "one entry per target (2), got 1"),
    ({"orientations": [None, [0.0, 2.0, 0.0, 0.0]]}, "orientations[1]", "unit quaternion (norm 2)"),
    ({"hints": [None, [0.0, 1.0]]}, "hints[1]", "exactly 3 numbers"),
    ({"orientations": [1.0, 0.0, 0.0, 0.0]}, "orientations[0]", "array"),
])
def test_bad_batch_orientations_and_hints(http, fields, field, words):
    body = {"targets": [TARGET, [0.0, -15.0, 3.0]], **fields}
    response = http.post(f"/v1/models/{LEG}/solve/batch", json=body)
    assert response.status_code == 422, response.text
    error = response.json()["error"]
    assert error["fields"][0]["field"] == field and words in error["message"], error


def test_openapi_has_examples_for_the_new_fields(http):
    spec = http.get("/openapi.json").json()

    def properties(path):
        body = spec["paths"][f"/v1/models/{{skeleton}}/{{limb}}/{path}"]["post"]["requestBody"]
        return body["content"]["application/json"]["schema"]["properties"]

    for path in ("solve", "solve/batch", "candidates", "refine"):
        fields = properties(path)
        names = ["orientation_weight", "hint_weight", "limb_length"] + (
            ["orientations", "hints", "sequence", "previous"] if path == "solve/batch" else ["orientation", "hint"])
        for name in names:
            assert name in fields, (path, name)
            assert fields[name].get("examples") or name == "sequence", (path, name)
    assert properties("solve")["previous"]["examples"]


def test_the_client_passes_orientation_and_hint(server, solvers, poses, assert_same):
    import asyncio

    from service.client import AsyncClient, Client

    solver = solvers[LEG]
    target, orientation = poses[LEG][0][4], poses[LEG][1][4]  # numpy arrays are accepted
    options = {"orientation": orientation, "orientation_weight": 0.8, "hint": np.array([0.6, -6.8, 6.0])}
    core = {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in options.items()}
    dofs = np.zeros(solver.limb.dof)
    expected = {
        "solve": solution_to_dict(solver.limb, solver.solve(target, True, **core)),
        "candidates": [solution_to_dict(solver.limb, s) for s in solver.candidates(target, 3, **core)],
        "refine": solution_to_dict(solver.limb, solver.refine(target, dofs, **core)),
        "batch": batch_to_dicts(solver.limb, solver.solve_batch(
            [target, target], True, orientations=[core["orientation"], None], hints=[None, core["hint"]])),
    }
    with Client(server.url) as client:
        assert_same(client.solve(LEG, target, refine=True, **options), expected["solve"])
        assert_same(client.candidates(LEG, target, max_candidates=3, **options), expected["candidates"])
        assert_same(client.refine(LEG, target, dofs, **options), expected["refine"])
        assert_same(client.solve_batch(LEG, [target, target], refine=True, orientations=[orientation, None],
                                       hints=[None, options["hint"]]), expected["batch"])
        with pytest.raises(ValueError, match="one entry per target"):
            client.solve_batch(LEG, [target, target], orientations=[orientation])
        with client.stream() as stream:
            assert_same(stream.solve(LEG, target, refine=True, **options), expected["solve"])
            assert_same(stream.candidates(LEG, target, max_candidates=3, **options), expected["candidates"])
            assert_same(stream.refine(LEG, target, dofs, **options), expected["refine"])

    async def scenario():
        async with AsyncClient(server.url) as client:
            assert_same(await client.solve(LEG, target, refine=True, **options), expected["solve"])
            assert_same(await client.candidates(LEG, target, max_candidates=3, **options), expected["candidates"])
            assert_same(await client.refine(LEG, target, dofs, **options), expected["refine"])
            async with client.stream() as stream:
                assert_same(await stream.refine(LEG, target, dofs, **options), expected["refine"])

    asyncio.run(scenario())
