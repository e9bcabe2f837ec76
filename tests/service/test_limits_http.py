"""``limits`` ("soft" or "strict") on every route that refines, and ``limit_excess_deg`` in every
Solution, against one real server (the test models plus cmu/right_arm) shared by the module.

The arm's regions come from walking (131_01/02): targets out to the side and up lie where the
captured shoulder never turned. The targets are found by the server itself, with one strict
batch along lines out from the shoulder, within the free limb's reach.
"""
from __future__ import annotations

import io
import json
import shutil

import httpx
import numpy as np
import pytest
from websockets.sync.client import connect

import wire

ARM = "cmu/right_arm"
BASE = f"/v1/models/{ARM}"
NPY = "application/x-npy"
WAIT = 60.0
# Directions out from the shoulder (limb space), at these fractions of the limb's length.
DIRECTIONS = [[1, 1, 0], [0, 1, 0], [1, 0.5, -0.5], [-1, 0, -0.5], [1, 0, 0], [0, 1, 1]]
REACH = (0.6, 0.8)


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    helpers = wire.service_helpers()
    root = tmp_path_factory.mktemp("limits")
    models = helpers.make_models_dir(root)
    shutil.copy(helpers.SHIPPED / "cmu" / "right_arm.iikm", models / "cmu" / "right_arm.iikm")
    started = helpers.start_server(models, root / "server.log")
    try:
        yield started
    finally:
        helpers.stop_server(started)


@pytest.fixture(scope="module")
def http(server):
    with httpx.Client(base_url=server.url, timeout=WAIT) as client:
        yield client


@pytest.fixture(scope="module")
def outside(http) -> list[list[float]]:
    """Targets the limb reaches (well within its length) that strict limits miss."""
    length = ok(http.get(BASE))["limb_length"]
    units = np.asarray(DIRECTIONS, float) / np.linalg.norm(DIRECTIONS, axis=1, keepdims=True)
    targets = [(unit * reach * length).tolist() for unit in units for reach in REACH]
    strict = ok(http.post(BASE + "/solve/batch", json={"targets": targets, "refine": True, "limits": "strict",
                                                        "fields": ["reachable"]}))["solutions"]
    missed = [t for t, s in zip(targets, strict) if not s["reachable"]]
    assert len(missed) >= 2, f"strict limits met every target of {DIRECTIONS} at {REACH} × {length}"
    return missed[:3]


@pytest.fixture(scope="module")
def joints(http) -> list[str]:
    return ok(http.get(BASE))["joints"]  # the chain joints' names


def ok(response: httpx.Response) -> dict:
    assert response.status_code == 200, response.text
    return response.json()


def names_a_joint(answer: dict, joints: list[str]) -> bool:
    return any(joint in warning for warning in answer.get("warnings") or [] for joint in joints)


def solve(http, body: dict) -> dict:
    return ok(http.post(BASE + "/solve", json=body))


def test_strict_misses_inside_and_soft_meets_outside_with_a_warning(http, outside, joints):
    for target in outside:
        strict = solve(http, {"target": target, "refine": True, "limits": "strict"})
        soft = solve(http, {"target": target, "refine": True, "limits": "soft"})
        assert not strict["reachable"] and strict["limit_excess_deg"] == 0, strict
        assert not names_a_joint(strict, joints), strict
        assert soft["reachable"] and soft["limit_excess_deg"] > 0, soft
        assert names_a_joint(soft, joints), soft
        assert solve(http, {"target": target, "refine": True}) == soft  # soft is the default


def test_every_route_that_refines_takes_limits(http, outside, joints):
    target = outside[0]
    start = solve(http, {"target": target})["dofs"]
    for limits, reached in (("strict", False), ("soft", True)):
        answers = {
            "solve with previous": solve(http, {"target": target, "previous": start, "limits": limits}),
            "batch": ok(http.post(BASE + "/solve/batch", json={"targets": [target], "refine": True,
                                                                "limits": limits}))["solutions"][0],
            "sequence": ok(http.post(BASE + "/solve/batch", json={"targets": [target, target], "sequence": True,
                                                                   "limits": limits}))["solutions"][-1],
            "refine": ok(http.post(BASE + "/refine", json={"target": target, "dofs": start, "limits": limits})),
        }
        for route, answer in answers.items():
            assert answer["reachable"] is reached, (route, limits, answer)
            assert (answer["limit_excess_deg"] > 0) is reached, (route, limits, answer)
            assert names_a_joint(answer, joints) is reached, (route, limits, answer)
        candidates = ok(http.post(BASE + "/candidates", json={"target": target, "limits": limits}))["candidates"]
        assert candidates and all(c["limit_excess_deg"] == 0 for c in candidates), candidates  # inside, as ever


def test_an_answer_inside_has_no_excess_and_no_limit_warning(http, joints):
    inside = solve(http, {"target": [0.0, 0.0, 0.0], "refine": False})["end_effector"]  # the expected posture's own hand
    for limits in ("soft", "strict"):
        answer = solve(http, {"target": inside, "refine": True, "limits": limits})
        assert answer["reachable"] and answer["limit_excess_deg"] == 0, answer
        assert not names_a_joint(answer, joints), answer


@pytest.mark.parametrize("route, body", [
    ("/solve", {"target": [1.0, 2.0, 3.0], "refine": True}),
    ("/solve/batch", {"targets": [[1.0, 2.0, 3.0]], "refine": True}),
    ("/candidates", {"target": [1.0, 2.0, 3.0]}),
    ("/refine", {"target": [1.0, 2.0, 3.0], "dofs": "START"}),
])
@pytest.mark.parametrize("value", ["x", "Soft", 1, None])
def test_a_bad_limits_is_refused_naming_the_field(http, route, body, value):
    if body.get("dofs") == "START":
        body = {**body, "dofs": solve(http, {"target": [1.0, 2.0, 3.0]})["dofs"]}
    response = http.post(BASE + route, json={**body, "limits": value})
    assert response.status_code == 422, response.text
    error = response.json()["error"]
    assert error["code"] == "invalid_request" and "limits" in error["message"], error
    assert [f["field"] for f in error["fields"]] == ["limits"], error


def test_batch_fields_and_npy_carry_the_excess(http, outside):
    body = {"targets": outside, "refine": True}
    full = ok(http.post(BASE + "/solve/batch", json=body))["solutions"]
    excess = [s["limit_excess_deg"] for s in full]
    assert all(e > 0 for e in excess), excess
    compact = ok(http.post(BASE + "/solve/batch", json={**body, "fields": ["limit_excess_deg"]}))["solutions"]
    assert [s["limit_excess_deg"] for s in compact] == excess
    assert all(set(s) <= {"limit_excess_deg", "warnings"} for s in compact), compact
    assert all(s.get("warnings") for s in compact), compact  # warnings come whenever present
    for fields in (None, ["limit_excess_deg", "reachable"]):
        asked = body if fields is None else {**body, "fields": fields}
        response = http.post(BASE + "/solve/batch", json=asked, headers={"accept": NPY})
        assert response.status_code == 200 and response.headers["content-type"].startswith(NPY), response.text
        array = np.load(io.BytesIO(response.content), allow_pickle=False)
        assert "limit_excess_deg" in array.dtype.names, array.dtype
        assert array["limit_excess_deg"].tolist() == excess
    strict = http.post(BASE + "/solve/batch", json={**body, "limits": "strict", "fields": ["limit_excess_deg"]},
                       headers={"accept": NPY})
    assert np.load(io.BytesIO(strict.content), allow_pickle=False)["limit_excess_deg"].tolist() == [0.0] * len(outside)


def test_stream_frames_take_limits(server, http, outside, joints):
    target = outside[0]
    with connect(server.ws_url, open_timeout=WAIT) as ws:
        def ask(request: dict) -> dict:
            ws.send(json.dumps(request))
            return json.loads(ws.recv(timeout=WAIT))

        for i, limits in enumerate(("strict", "soft")):
            stateless = solve(http, {"target": target, "refine": True, "limits": limits})
            frame = ask({"id": i, "op": "solve", "model": ARM, "target": target, "track": f"hand-{limits}",
                         "limits": limits})["result"]
            assert {k: v for k, v in frame.items() if k != "tracked"} == \
                {k: v for k, v in stateless.items() if k != "tracked"}, limits  # a track's first frame
            again = ask({"id": 10 + i, "op": "solve", "model": ARM, "target": target, "track": f"hand-{limits}",
                         "limits": limits})["result"]
            assert again["tracked"] and again["reachable"] is (limits == "soft"), again
            assert names_a_joint(again, joints) is (limits == "soft"), again
        refused = ask({"id": "bad", "op": "solve", "model": ARM, "target": target, "track": "hand-bad", "limits": "x"})
        assert refused["id"] == "bad" and "limits" in refused["error"]["message"], refused
        assert [f["field"] for f in refused["error"].get("fields", [])] == ["limits"], refused
        for op, extra in (("candidates", {}), ("refine", {"dofs": solve(http, {"target": target})["dofs"]})):
            answer = ask({"id": op, "op": op, "model": ARM, "target": target, "limits": "strict", **extra})
            assert "result" in answer, answer
