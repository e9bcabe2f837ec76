"""Tracking against the running server: WebSocket tracks, ``previous`` over HTTP, ``sequence`` batches.

The moving targets are real: the end effectors of consecutive frames of a capture clip, from
the BVH through ``iik_core``'s forward kinematics (131_03, the hop, for the CMU limbs; the walk
for the DeepMimic leg), every fourth frame of the 120 Hz CMU capture (30 Hz).
"""
from __future__ import annotations

import json

import numpy as np
import pytest
from websockets.sync.client import connect

from iik_core.bvh import read_bvh
from iik_core.serialize import solution_to_dict
from service.client import Client, ServiceError

LEG, ARM, DM = "cmu/right_leg", "cmu/left_arm", "deepmimic/right_leg"
CLIPS = {LEG: ("cmu", "131_03.bvh", slice(200, 440, 4)), ARM: ("cmu", "131_03.bvh", slice(200, 440, 4)),
         DM: ("deepmimic", "walk.bvh", slice(0, None))}
MAX_TRACKS = 64
# Mean distance of the inner joints (knee and ankle, elbow) from the captured ones, % of the limb
# length: the project's figure for refined answers on held-out motion (tests/test_naturalness.py).
NATURAL_INNER_MAX = 7.0


# --- helpers ---------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def captured(solvers, mocap_file) -> dict[str, np.ndarray]:
    """Per model, its clip's frames as the limb's dofs."""
    return {model_id: solvers[model_id].limb.continuous_dofs(read_bvh(mocap_file(skeleton, clip)))[frames]
            for model_id, (skeleton, clip, frames) in CLIPS.items()}


@pytest.fixture(scope="module")
def paths(solvers, captured) -> dict[str, np.ndarray]:
    """Per model, the end-effector path of its clip's frames (limb space, model units)."""
    return {model_id: solvers[model_id].limb.forward(dofs)[:, -1] for model_id, dofs in captured.items()}


def open_ws(server):
    return connect(server.ws_url, max_size=64 * 2**20, compression=None, open_timeout=30)


@pytest.fixture
def ws(server):
    with open_ws(server) as socket:
        yield socket


def exchange(socket, message):
    socket.send(json.dumps(message))
    return json.loads(socket.recv(timeout=60))


def frame(model, target, track=None, request_id=None, **fields) -> dict:
    request = {"id": request_id, "op": "solve", "model": model, "target": [float(v) for v in target], **fields}
    if track is not None:
        request["track"] = track
    return request


def result(answer: dict) -> dict:
    assert "result" in answer, answer
    return answer["result"]


def follow(socket, model, track, path, **fields) -> list[dict]:
    """Feed ``path`` to one track, one message per frame; the results in order."""
    return [result(exchange(socket, frame(model, t, track, i, **fields))) for i, t in enumerate(path)]


def stateless(socket, model, path) -> list[dict]:
    return [result(exchange(socket, frame(model, t, None, i, refine=True))) for i, t in enumerate(path)]


def alone(server, model, path) -> list[dict]:
    """What a fresh connection answers for ``path`` as its only track."""
    with open_ws(server) as socket:
        return follow(socket, model, "alone", path)


def steps(answers: list[dict], space) -> np.ndarray:
    """Per consecutive pair of answers, the largest rotation of any joint (degrees, whatever the
    channels' encoding)."""
    return space.rotation_changes(np.array([a["dofs"] for a in answers])).max(axis=1)


def without_tracked(answer: dict) -> dict:
    return {k: v for k, v in answer.items() if k != "tracked"}


# --- what a track answers --------------------------------------------------------------------

@pytest.mark.parametrize("model_id", [LEG, ARM, DM])
def test_tracked_answers_stay_in_the_joint_limits_and_reach_the_targets(server, http, ws, solvers, paths, model_id):
    model = solvers[model_id].model
    tolerance = model.default_tolerance
    answers = follow(ws, model_id, "limb", paths[model_id])
    for i, answer in enumerate(answers):
        dofs = np.array(answer["dofs"])
        inside = model.limits.contains(model.space, model.space.from_channels(dofs))
        assert inside.all(), f"frame {i} leaves the joint limits"
        assert answer["refined"] is True
        assert answer["error"] <= tolerance and answer["reachable"] is True, (
            f"frame {i} of {model_id}: error {answer['error']:.4g} > tolerance {tolerance:.4g}")
        if i > 0:
            assert answer["tracked"] is True, f"frame {i}"


@pytest.mark.parametrize("clip, frames", [("131_01.bvh", slice(100, 340, 2)), ("131_02.bvh", slice(200, 440, 1))])
def test_a_walk_tracked_at_60_and_120_hz_reaches_every_frame(ws, solvers, mocap_file, clip, frames):
    solver = solvers[LEG]
    path = solver.limb.forward(solver.limb.continuous_dofs(read_bvh(mocap_file("cmu", clip)))[frames])[:, -1]
    answers = follow(ws, LEG, "foot", path)
    errors = np.array([a["error"] for a in answers])
    assert errors.max() <= solver.model.default_tolerance, f"frame {errors.argmax()}: error {errors.max():.4g}"
    assert all(a["tracked"] for a in answers[1:])


@pytest.mark.parametrize("model_id", [LEG, ARM, DM])
def test_tracked_answers_move_much_less_than_stateless_ones(ws, solvers, paths, captured, model_id):
    path, space = paths[model_id], solvers[model_id].space
    tracked, fresh = steps(follow(ws, model_id, "limb", path), space), steps(stateless(ws, model_id, path), space)
    motion = space.rotation_changes(captured[model_id]).max(axis=1)
    # A stateless answer is each target's expected posture, which moves with the target but
    # knows nothing of the last frame; the track moves on from its last answer, by less in all
    # and no faster than the captured motion.
    assert tracked.sum() <= 0.9 * fresh.sum(), (tracked.sum(), fresh.sum())
    assert tracked.max() < fresh.max() and tracked.max() <= 1.1 * motion.max(), (
        tracked.max(), fresh.max(), motion.max())


@pytest.mark.parametrize("model_id", [LEG, ARM, DM])
def test_tracked_answers_stay_natural(ws, solvers, captured, paths, model_id):
    limb = solvers[model_id].limb
    truth = limb.forward(captured[model_id])[:, 1:-1]  # the captured inner joints
    answers = follow(ws, model_id, "limb", paths[model_id])
    inner = np.array([a["positions"][1:-1] for a in answers])
    mean = 100.0 * np.linalg.norm(inner - truth, axis=-1).mean() / limb.limb_length
    assert mean <= NATURAL_INNER_MAX, f"inner joints {mean:.2f} % of the limb length from the captured ones"


def test_first_frame_is_the_stateless_refined_answer_then_tracked_from_it(ws, solvers, paths, assert_same):
    solver, path = solvers[LEG], paths[LEG]
    first, second = follow(ws, LEG, "foot", path[:2])
    assert_same(first, solution_to_dict(solver.limb, solver.solve(path[0], refine=True)))
    assert_same(second, solution_to_dict(solver.limb, solver.solve(path[1], previous=first["dofs"])))
    assert second["tracked"] is True and second["refined"] is True


def test_reset_gives_the_stateless_answer_and_the_track_goes_on_from_it(ws, solvers, paths, assert_same):
    solver, path = solvers[LEG], paths[LEG]
    follow(ws, LEG, "foot", path[:10])
    reset = result(exchange(ws, frame(LEG, path[10], "foot", reset=True)))
    assert_same(reset, result(exchange(ws, frame(LEG, path[10], refine=True))))
    assert_same(reset, solution_to_dict(solver.limb, solver.solve(path[10], refine=True)))
    after = result(exchange(ws, frame(LEG, path[11], "foot")))
    assert_same(after, solution_to_dict(solver.limb, solver.solve(path[11], previous=reset["dofs"])))
    assert after["tracked"] is True


def test_a_teleport_gives_the_answer_of_a_fresh_track(server, ws, solvers, paths, assert_same):
    solver, path = solvers[LEG], paths[LEG]
    answers = follow(ws, LEG, "foot", path[:10])
    ends = solver.model.fk_table.end_effectors
    last = np.array(answers[-1]["end_effector"])
    far = ends[np.argmax(np.linalg.norm(ends - last, axis=1))]
    assert np.linalg.norm(far - last) > 0.6 * solver.limb.limb_length  # a jump, not a motion
    jumped = result(exchange(ws, frame(LEG, far, "foot")))
    fresh = alone(server, LEG, [far])[0]
    assert_same(without_tracked(jumped), without_tracked(fresh))
    assert jumped["error"] <= solver.model.default_tolerance


# --- state: per name, per model, per connection ----------------------------------------------

def test_tracks_of_one_connection_are_independent(server, ws, paths, assert_same):
    a, b = paths[LEG][:30], paths[LEG][30:60][::-1]
    answers = [exchange(ws, [frame(LEG, ta, "a", f"a{i}"), frame(LEG, tb, "b", f"b{i}")])
               for i, (ta, tb) in enumerate(zip(a, b))]
    assert_same([result(pair[0]) for pair in answers], alone(server, LEG, a))
    assert_same([result(pair[1]) for pair in answers], alone(server, LEG, b))


def test_tracks_of_different_connections_are_independent(server, paths, assert_same):
    a, b = paths[LEG][:30], paths[LEG][30:60][::-1]
    with open_ws(server) as one, open_ws(server) as two:
        got_a, got_b = [], []
        for i, (ta, tb) in enumerate(zip(a, b)):  # interleaved, the same track name on both
            one.send(json.dumps(frame(LEG, ta, "foot", i)))
            two.send(json.dumps(frame(LEG, tb, "foot", i)))
            got_a.append(result(json.loads(one.recv(timeout=60))))
            got_b.append(result(json.loads(two.recv(timeout=60))))
    assert_same(got_a, alone(server, LEG, a))
    assert_same(got_b, alone(server, LEG, b))


def test_a_track_ends_with_its_connection(server, paths, assert_same):
    path = paths[LEG]
    with open_ws(server) as socket:
        follow(socket, LEG, "foot", path[:10])
    with open_ws(server) as socket:
        again = result(exchange(socket, frame(LEG, path[10], "foot")))
    assert_same(again, alone(server, LEG, [path[10]])[0])


def test_four_limbs_of_one_vr_frame_each_their_own_track(server, ws, paths, assert_same):
    limbs = [(LEG, "right_foot", paths[LEG][:20]), (LEG, "left_foot", paths[LEG][20:40]),
             (ARM, "left_hand", paths[ARM][:20]), (DM, "right_foot", paths[DM][:20])]
    messages = [[frame(m, p[i], name, f"{name}@{m}:{i}") for m, name, p in limbs] for i in range(20)]
    answers = [exchange(ws, message) for message in messages]
    for k, (model_id, _, path) in enumerate(limbs):
        assert [a[k]["id"] for a in answers] == [m[k]["id"] for m in messages]
        assert_same([result(a[k]) for a in answers], alone(server, model_id, path))


def test_frames_of_one_track_in_one_array_follow_each_other(server, ws, paths, assert_same):
    path = paths[LEG][:12]
    answers = exchange(ws, [frame(LEG, t, "foot", i) for i, t in enumerate(path)])
    assert_same([result(a) for a in answers], alone(server, LEG, path))


def test_an_error_answer_leaves_the_track_unchanged(server, ws, paths, assert_same):
    path = paths[LEG]
    follow(ws, LEG, "foot", path[:2])
    # Refused only when answered (scaled past the coordinate limit), after the track was read.
    refused = exchange(ws, frame(LEG, path[2], "foot", limb_length=1e-300))
    assert refused["error"]["code"] == "invalid_request" and "limb_length" in refused["error"]["message"]
    malformed = exchange(ws, frame(LEG, [1.0, 2.0], "foot"))
    assert malformed["error"]["fields"][0]["field"] == "target"
    went_on = result(exchange(ws, frame(LEG, path[3], "foot")))
    with open_ws(server) as socket:
        expected = follow(socket, LEG, "foot", [path[0], path[1], path[3]])[-1]
    assert_same(went_on, expected)


def test_the_65th_track_is_refused_and_the_connection_goes_on(ws, paths):
    path = paths[LEG]
    opened = exchange(ws, [frame(LEG, path[0], f"t{i}", i) for i in range(MAX_TRACKS)])
    assert all("result" in a for a in opened)
    for attempt in range(2):  # a refused track takes no room: refused again
        refused = exchange(ws, frame(LEG, path[1], "one-too-many", "x"))
        assert refused["id"] == "x" and refused["error"]["code"] == "too_many_tracks", refused
        assert str(MAX_TRACKS) in refused["error"]["message"]
    other_model = exchange(ws, frame(ARM, paths[ARM][0], "t0"))  # a new (model, track) pair
    assert other_model["error"]["code"] == "too_many_tracks"
    # The connection and its tracks keep working.
    assert result(exchange(ws, frame(LEG, path[1], "t0")))["tracked"] is True
    assert "result" in exchange(ws, frame(LEG, path[2], "t63", reset=True))
    assert "result" in exchange(ws, frame(LEG, path[2]))


# --- HTTP: previous and sequence ---------------------------------------------------------------

def test_http_previous_gives_the_tracked_answer(http, ws, solvers, paths, assert_same):
    solver, path = solvers[LEG], paths[LEG]
    first, second = follow(ws, LEG, "foot", path[:2])
    response = http.post(f"/v1/models/{LEG}/solve", json={"target": path[1].tolist(), "previous": first["dofs"]})
    assert response.status_code == 200, response.text
    answer = response.json()
    assert answer["tracked"] is True and answer["refined"] is True
    assert_same(answer, second)
    assert_same(answer, solution_to_dict(solver.limb, solver.solve(path[1], previous=first["dofs"])))


@pytest.mark.parametrize("body", [
    {"target": [1.5, -14.0, 2.0], "previous": [0.0] * 8},
    {"target": [1.5, -14.0, 2.0], "previous": [0.0] * 10},
    {"target": [1.5, -14.0, 2.0], "previous": []},
])
def test_http_previous_of_the_wrong_length(http, body):
    response = http.post(f"/v1/models/{LEG}/solve", json=body)
    assert response.status_code == 422
    error = response.json()["error"]
    assert error["fields"][0]["field"] == "previous" and "9 DOF" in error["message"]


def test_stream_previous_of_the_wrong_length(ws):
    answer = exchange(ws, frame(LEG, [1.5, -14.0, 2.0], "foot", previous=[0.0] * 3))
    assert answer["error"]["code"] == "invalid_request" and "previous" in answer["error"]["message"]


@pytest.mark.parametrize("model_id", [LEG, DM])
def test_sequence_batch_equals_the_frames_tracked_one_by_one(http, ws, paths, assert_same, model_id):
    path = paths[model_id][:40]
    response = http.post(f"/v1/models/{model_id}/solve/batch", json={"targets": path.tolist(), "sequence": True})
    assert response.status_code == 200, response.text
    batch = response.json()["solutions"]
    assert_same(batch, follow(ws, model_id, "clip", path))
    assert [s["tracked"] for s in batch] == [False] + [True] * (len(path) - 1)


def test_sequence_from_previous_continues_a_track(http, ws, paths, assert_same):
    path = paths[LEG][:20]
    tracked = follow(ws, LEG, "foot", path)
    body = {"targets": path[10:].tolist(), "sequence": True, "previous": tracked[9]["dofs"]}
    batch = http.post(f"/v1/models/{LEG}/solve/batch", json=body).json()["solutions"]
    assert_same(batch, tracked[10:])
    assert all(s["tracked"] for s in batch)


@pytest.mark.parametrize("body, field", [
    ({"targets": [[1.5, -14.0, 2.0]], "sequence": True, "previous": [0.0] * 4}, "previous"),
    ({"targets": [[1.5, -14.0, 2.0]], "previous": [0.0] * 9}, "previous"),
    ({"targets": [[1.5, -14.0, 2.0]], "sequence": 1}, "sequence"),
])
def test_bad_sequence_requests(http, body, field):
    response = http.post(f"/v1/models/{LEG}/solve/batch", json=body)
    assert response.status_code == 422, response.text
    assert response.json()["error"]["fields"][0]["field"] == field


# --- bad track requests ------------------------------------------------------------------------

@pytest.mark.parametrize("fields, field", [
    ({"track": ""}, "track"),
    ({"track": "left foot"}, "track"),
    ({"track": "x" * 65}, "track"),
    ({"track": 7}, "track"),
    ({"track": ["a"]}, "track"),
    ({"track": "foot", "reset": "yes"}, "reset"),
    ({"reset": True}, "reset"),
])
def test_bad_track_fields_are_error_answers_naming_the_field(ws, fields, field):
    answer = exchange(ws, {"id": "t", "op": "solve", "model": LEG, "target": [1.5, -14.0, 2.0], **fields})
    assert answer["id"] == "t" and answer["error"]["code"] == "invalid_request", answer
    assert answer["error"]["fields"][0]["field"] == field and answer["error"]["message"].startswith(field)
    assert len(answer["error"]["message"]) < 300


def test_only_solve_takes_a_track(ws):
    answer = exchange(ws, {"id": 1, "op": "candidates", "model": LEG, "target": [1.5, -14.0, 2.0], "track": "a"})
    assert answer["error"]["fields"][0]["field"] == "track" and "solve" in answer["error"]["message"]


def test_track_names_use_the_whole_alphabet(ws, paths):
    for name in ("A-z_0.9:x", "x" * 64, "-"):
        assert "result" in exchange(ws, frame(LEG, paths[LEG][0], name))


@pytest.mark.parametrize("op", [["solve"], {"op": "solve"}, 7, True])
def test_an_op_that_is_not_a_string_is_an_unknown_op(ws, op):
    answer = exchange(ws, {"id": 3, "op": op, "model": LEG, "target": [1.5, -14.0, 2.0]})
    assert answer["id"] == 3 and answer["error"]["code"] == "unknown_op"
    assert "result" in exchange(ws, frame(LEG, [1.5, -14.0, 2.0]))  # still open


def test_huge_unknown_field_names_are_not_echoed(ws, http):
    name = "n" * 20_000
    answer = exchange(ws, {"id": 1, "op": "solve", "model": LEG, "target": [1.5, -14.0, 2.0], name: 1})
    assert answer["error"]["code"] == "invalid_request"
    assert name[:101] not in json.dumps(answer) and len(json.dumps(answer)) < 1_000
    response = http.post(f"/v1/models/{LEG}/solve", json={"target": [1.5, -14.0, 2.0], name: 1})
    assert response.status_code == 422 and name[:101] not in response.text and len(response.content) < 1_000


# --- the Python client -------------------------------------------------------------------------

def test_client_tracks(server, paths, solvers, assert_same):
    solver, path = solvers[LEG], paths[LEG]
    with Client(server.url) as client, client.stream() as stream:
        leg = stream.track(LEG, "right_foot")
        answers = [leg.solve(t) for t in path[:5]]
        assert [a["tracked"] for a in answers] == [False] + [True] * 4
        assert_same(answers, alone(server, LEG, path[:5]))
        leg.reset()
        assert_same(leg.solve(path[5]), solution_to_dict(solver.limb, solver.solve(path[5], refine=True)))
        assert leg.solve(path[6])["tracked"] is True
        with pytest.raises(ValueError, match="track name"):
            stream.track(LEG, "no spaces")
        with pytest.raises(ServiceError) as raised:
            stream.solve(LEG, path[0], track="x", previous=[0.0])
        assert raised.value.code == "invalid_request" and "previous" in raised.value.message
        batch = client.solve_batch(LEG, path[:5], sequence=True)
        assert_same(batch, answers)
        assert_same(client.solve(LEG, path[1], previous=answers[0]["dofs"]), answers[1])


def test_async_client_tracks(server, paths, assert_same):
    import asyncio

    from service.client import AsyncClient

    path = paths[LEG][:4]

    async def scenario():
        async with AsyncClient(server.url) as client, client.stream() as stream:
            leg = stream.track(LEG, "right_foot")
            got = [await leg.solve(t) for t in path]
            leg.reset()
            again = await leg.solve(path[0])
            return got, again, await client.solve_batch(LEG, path, sequence=True)

    got, again, batch = asyncio.run(scenario())
    expected = alone(server, LEG, path)
    assert_same(got, expected)
    assert_same(again, expected[0])
    assert_same(batch, expected)


@pytest.mark.parametrize("url", ["localhost:8000", "127.0.0.1:8000", "ftp://localhost:8000", "http://", ""])
def test_client_refuses_a_url_it_cannot_use(url):
    with pytest.raises(ValueError, match="http://"):
        Client(url)


@pytest.mark.parametrize("targets", [[1.0, 2.0, 3.0, 4.0], [[1.0, 2.0], [3.0, 4.0]], [[1.0, 2.0, 3.0], [1.0, 2.0]],
                                     [[[1.0, 2.0, 3.0]]], "targets"])
def test_client_names_a_wrong_batch_shape(server, targets):
    with Client(server.url) as client:
        with pytest.raises(ValueError, match=r"targets must be an \(n, 3\)"):
            client.solve_batch(LEG, targets)


# --- robustness: no value of a v1.1 field gives a 5xx or an internal error ----------------------

FUZZ_VALUES = [None, True, 0, -1, 0.5, 2, 1e9, -1e9, 1e-300, "", "a" * 300, [], {}, [1, 0, 0, 0], [0.5] * 4,
               [1, 2, 3], [[1, 2, 3]], [None], [[1, 0, 0, 0], None], [0.0] * 9, [1e9] * 9]
FUZZ_KEYS = ["previous", "orientation", "orientation_weight", "hint", "hint_weight", "limb_length", "sequence",
             "orientations", "hints", "track", "reset"]


@pytest.mark.parametrize("route", ["solve", "solve/batch", "candidates", "refine"])
def test_no_v1_1_field_value_gives_a_5xx(http, route):
    for key in FUZZ_KEYS:
        for value in FUZZ_VALUES:
            for extra in ({}, {"refine": True}, {"limb_length": 1e-6}):
                if route == "solve/batch":
                    body = {"targets": [[1.5, -14.0, 2.0], [1e9, 1e9, 1e9]], "sequence": True, **extra}
                else:
                    body = {"target": [1.5, -14.0, 2.0], **({"dofs": [0.0] * 9} if route == "refine" else {}), **extra}
                body[key] = value
                response = http.post(f"/v1/models/{LEG}/{route}", json=body)
                assert response.status_code in (200, 422), (body, response.text[:300])


def test_no_v1_1_field_value_gives_an_internal_error_over_the_stream(ws):
    for key in FUZZ_KEYS:
        for value in FUZZ_VALUES:
            for extra in ({}, {"track": "a"}, {"track": "b", "refine": True}):
                request = {"id": 1, "op": "solve", "model": LEG, "target": [1.5, -14.0, 2.0], **extra, key: value}
                answer = exchange(ws, request)
                assert "result" in answer or answer["error"]["code"] != "internal_error", (request, answer)
