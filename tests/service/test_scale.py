"""``limb_length`` (a character of another size) and the far-target warning, against the running server.

With ``limb_length`` = 2 × the model's, a caller's target is twice the model's, and the answer
must be the model's answer for half of it with every length doubled (positions, end effector,
error), angles unchanged. Doubling and halving are exact in binary floating point, so the
comparison is to the last bit.
"""
from __future__ import annotations

import json

import numpy as np
import pytest
from websockets.sync.client import connect

from service.client import Client

LEG, ARM, DM = "cmu/right_leg", "cmu/left_arm", "deepmimic/right_leg"
MODELS = (LEG, ARM, DM)
LENGTHS = ("positions", "end_effector", "error")


def model_length(solvers, model_id) -> float:
    return solvers[model_id].limb.limb_length


def reachable_targets(solver, count: int = 5) -> np.ndarray:
    ends = solver.model.fk_table.end_effectors
    return ends[np.linspace(0, len(ends) - 1, count).astype(int)] + 0.01 * solver.limb.limb_length


def post(http, model_id, route, body) -> dict:
    response = http.post(f"/v1/models/{model_id}/{route}", json=body)
    assert response.status_code == 200, response.text
    return response.json()


def doubled(answer: dict) -> dict:
    """``answer`` with every length twice as long."""
    out = dict(answer)
    out["positions"] = [[2.0 * v for v in p] for p in answer["positions"]]
    out["end_effector"] = out["positions"][-1]
    out["error"] = 2.0 * answer["error"]
    return out


# --- twice the size ------------------------------------------------------------------------------

@pytest.mark.parametrize("model_id", MODELS)
@pytest.mark.parametrize("options", [{}, {"refine": True}, {"refine": True, "tolerance": 0.5, "max_iterations": 5}])
def test_solve_for_a_limb_twice_as_long(http, solvers, model_id, options):
    length = model_length(solvers, model_id)
    for target in reachable_targets(solvers[model_id]):
        plain = post(http, model_id, "solve", {"target": target.tolist(), **options})
        scaled_options = {**options, "tolerance": 2.0 * options["tolerance"]} if "tolerance" in options else options
        big = post(http, model_id, "solve", {"target": (2.0 * target).tolist(), "limb_length": 2.0 * length,
                                             **scaled_options})
        assert big == doubled(plain)


def test_scale_reaches_the_callers_target_in_the_callers_units(http, solvers):
    solver = solvers[LEG]
    caller_length = 1.0  # a leg of length 1 (a normalised rig)
    factor = caller_length / solver.limb.limb_length
    for target in reachable_targets(solver):
        caller_target = target * factor
        answer = post(http, LEG, "solve", {"target": caller_target.tolist(), "refine": True, "limb_length": 1.0})
        assert np.linalg.norm(np.array(answer["end_effector"]) - caller_target) == pytest.approx(answer["error"])
        assert answer["error"] <= 1e-4 * caller_length  # the default tolerance, in the caller's units
        assert answer["positions"][0] == [0.0, 0.0, 0.0]
        bones = np.linalg.norm(np.diff(np.array(answer["positions"]), axis=0), axis=1)
        assert bones.sum() == pytest.approx(caller_length, rel=1e-9)  # the whole chain in the caller's size


def test_the_models_own_limb_length_changes_nothing(http, solvers):
    length = model_length(solvers, LEG)
    for refine in (False, True):
        body = {"target": [1.5, -14.0, 2.0], "refine": refine}
        assert post(http, LEG, "solve", {**body, "limb_length": length}) == post(http, LEG, "solve", body)


def test_batch_candidates_and_refine_scale(http, solvers):
    solver = solvers[ARM]
    length = model_length(solvers, ARM)
    targets = reachable_targets(solver, 6)
    hint = [0.0, -3.0, 3.0]
    plain = post(http, ARM, "solve/batch", {"targets": targets.tolist(), "refine": True,
                                            "hints": [hint] + [None] * 5})
    big = post(http, ARM, "solve/batch", {"targets": (2 * targets).tolist(), "refine": True,
                                          "hints": [[2 * v for v in hint]] + [None] * 5, "limb_length": 2 * length})
    assert big["solutions"] == [doubled(s) for s in plain["solutions"]]
    sequence = post(http, ARM, "solve/batch", {"targets": targets.tolist(), "sequence": True})
    big = post(http, ARM, "solve/batch", {"targets": (2 * targets).tolist(), "sequence": True, "limb_length": 2 * length})
    assert big["solutions"] == [doubled(s) for s in sequence["solutions"]]

    target = targets[2].tolist()
    body = {"target": target, "max_candidates": 4, "max_distance": 0.2 * length}
    plain = post(http, ARM, "candidates", body)
    big = post(http, ARM, "candidates", {"target": [2 * v for v in target], "max_candidates": 4,
                                         "max_distance": 0.4 * length, "limb_length": 2 * length})
    assert len(plain["candidates"]) > 1  # the radius scaled too: the same neurons are found
    assert big == {"candidates": [doubled(c) for c in plain["candidates"]]}

    dofs = [10.0] * solver.limb.dof
    plain = post(http, ARM, "refine", {"target": target, "dofs": dofs, "hint": hint})
    big = post(http, ARM, "refine", {"target": [2 * v for v in target], "dofs": dofs, "hint": [2 * v for v in hint],
                                     "limb_length": 2 * length})
    assert big == doubled(plain)


def test_a_tracked_stream_scales(server, solvers):
    solver = solvers[DM]
    length = model_length(solvers, DM)
    targets = reachable_targets(solver, 8)
    with connect(server.ws_url, open_timeout=30) as socket:
        def follow(track, factor, **fields):
            out = []
            for i, t in enumerate(targets):
                socket.send(json.dumps({"id": i, "op": "solve", "model": DM, "target": (factor * t).tolist(),
                                        "track": track, **fields}))
                out.append(json.loads(socket.recv(timeout=60))["result"])
            return out

        plain, big = follow("plain", 1.0), follow("big", 2.0, limb_length=2 * length)
    assert big == [doubled(a) for a in plain]


def test_the_client_passes_limb_length(server, solvers):
    length = model_length(solvers, LEG)
    with Client(server.url) as client:
        plain = client.solve(LEG, [1.5, -14.0, 2.0], refine=True)
        assert client.solve(LEG, [3.0, -28.0, 4.0], refine=True, limb_length=2 * length) == doubled(plain)
        with client.stream() as stream:
            assert stream.solve(LEG, [3.0, -28.0, 4.0], refine=True, limb_length=2 * length) == doubled(plain)


@pytest.mark.parametrize("value, words", [(0, "at least 1e-06"), (-1.0, "at least 1e-06"), ("1", "number"),
                                          (True, "number"), (1e10, "at most"),
                                          (5e-324, "at least 1e-06")])  # would scale by infinity
def test_bad_limb_length_is_422(http, value, words):
    for route, extra in (("solve", {}), ("candidates", {}), ("refine", {"dofs": [0.0] * 9})):
        response = http.post(f"/v1/models/{LEG}/{route}", json={"target": [1.0, 2.0, 3.0], "limb_length": value, **extra})
        assert response.status_code == 422
        error = response.json()["error"]
        assert error["fields"][0]["field"] == "limb_length" and words in error["message"]
    response = http.post(f"/v1/models/{LEG}/solve/batch", json={"targets": [[1.0, 2.0, 3.0]], "limb_length": value})
    assert response.status_code == 422 and response.json()["error"]["fields"][0]["field"] == "limb_length"


def test_a_limb_length_that_scales_targets_past_the_limit_is_422(http):
    response = http.post(f"/v1/models/{LEG}/solve", json={"target": [1e8, 0.0, 0.0], "limb_length": 1e-6})
    assert response.status_code == 422
    error = response.json()["error"]
    assert error["fields"][0]["field"] == "limb_length" and "target" in error["message"]


# --- far targets -----------------------------------------------------------------------------------

@pytest.mark.parametrize("model_id", MODELS)
def test_a_far_target_gets_a_warning(http, solvers, model_id):
    length = model_length(solvers, model_id)
    far = [0.0, -1.6 * length, 0.0]
    near = [0.0, -1.4 * length, 0.0]  # out of reach too, but not so far that the space is in doubt
    for options in ({}, {"refine": True}, {"previous": [0.0] * solvers[model_id].limb.dof}):
        answer = post(http, model_id, "solve", {"target": far, **options})
        assert answer["reachable"] is False
        (warning,) = answer["warnings"]
        assert "far outside the limb's reach" in warning and "limb space" in warning and "units" in warning
        assert f"{length:.4g}" in warning
        assert "warnings" not in post(http, model_id, "solve", {"target": near, **options})
    assert "warnings" in post(http, model_id, "candidates", {"target": far})
    assert "warnings" not in post(http, model_id, "candidates", {"target": near})


@pytest.mark.parametrize("model_id", MODELS)
def test_a_target_nearer_than_the_limb_reaches_gets_a_warning(http, solvers, model_id):
    """A target in metres sent to a model in centimetre-like units lands inside the hollow of the
    limb's reach: warned about, with the nearest reach; a hundredth of a reachable target also
    names the ratio that brings it back."""
    solver = solvers[model_id]
    nearest = solver.model.workspace.nearest_reach
    reachable = solver.model.fk_table.end_effectors[0].tolist()
    assert "warnings" not in post(http, model_id, "solve", {"target": reachable})
    hollow = [0.0, -0.5 * nearest, 0.0]
    for options in ({}, {"refine": True, "limits": "strict"}):
        answer = post(http, model_id, "solve", {"target": hollow, **options})
        assert answer["reachable"] is False
        (warning,) = answer["warnings"]
        assert "nearer than any posture" in warning and f"{nearest:.4g}" in warning
        # Asked about units only where a unit factor fits (tests/service/test_target_warnings.py).
        assert ("units" in warning) == ("Scaled by" in warning), warning
    # Soft limits (the default) fold the limb beyond its regions where the free limb reaches the
    # target, and the warning says which joint left its region instead.
    soft = post(http, model_id, "solve", {"target": hollow, "refine": True})
    if soft["reachable"]:
        assert soft["limit_excess_deg"] > 0 and any("outside the rotations" in w for w in soft["warnings"])
    else:
        assert any("nearer than any posture" in w for w in soft["warnings"])
    assert "warnings" in post(http, model_id, "candidates", {"target": hollow})
    hundredth = [v / 100 for v in reachable]
    (warning,) = post(http, model_id, "solve", {"target": hundredth})["warnings"]
    assert "Scaled by 100" in warning
    hundredfold = [v * 100 for v in reachable]
    (warning,) = post(http, model_id, "solve", {"target": hundredfold})["warnings"]
    assert "far outside" in warning and "Scaled by 1/100" in warning
    batch = post(http, model_id, "solve/batch", {"targets": [reachable, hollow, hundredth]})["solutions"]
    assert ["warnings" in s for s in batch] == [False, True, True]


def test_warnings_in_a_batch_are_per_target(http, solvers):
    length = model_length(solvers, LEG)
    targets = [[1.5, -14.0, 2.0], [100.0, 100.0, 100.0], [0.0, -1.49 * length, 0.0], [-1.51 * length, 0.0, 0.0]]
    for refine in (False, True):
        solutions = post(http, LEG, "solve/batch", {"targets": targets, "refine": refine})["solutions"]
        assert ["warnings" in s for s in solutions] == [False, True, False, True]


def test_a_world_space_target_in_metres_is_warned_about_with_the_callers_length(http, solvers):
    # A caller who gave limb_length in metres but sent a target in centimetres.
    answer = post(http, LEG, "solve", {"target": [0.0, -85.0, 10.0], "limb_length": 0.9})
    (warning,) = answer["warnings"]
    assert "0.9" in warning and "limb_length" in warning and f"{model_length(solvers, LEG):.4g}" in warning
    assert "warnings" not in post(http, LEG, "solve", {"target": [0.0, -0.85, 0.1], "limb_length": 0.9})


def test_stream_answers_carry_the_warning(server, solvers):
    length = model_length(solvers, LEG)
    with connect(server.ws_url, open_timeout=30) as socket:
        socket.send(json.dumps([{"id": 1, "op": "solve", "model": LEG, "target": [0.0, -2 * length, 0.0]},
                                {"id": 2, "op": "solve", "model": LEG, "target": [0.0, -2 * length, 0.0], "track": "a"},
                                {"id": 3, "op": "solve", "model": LEG, "target": [1.5, -14.0, 2.0]}]))
        answers = json.loads(socket.recv(timeout=60))
    assert ["warnings" in a["result"] for a in answers] == [True, True, False]
