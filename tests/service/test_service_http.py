"""The REST endpoints against the running server, compared with iik_core called directly."""
from __future__ import annotations

import re

import numpy as np
import pytest

from iik_core.serialize import batch_to_dicts, model_detail, model_summary, solution_to_dict

MODELS = ("cmu/right_leg", "cmu/left_arm", "deepmimic/right_leg")
LEG = "cmu/right_leg"
TIMING = re.compile(r"^solve;dur=(\d+(\.\d+)?)$")


def targets_for(solver, count: int, seed: int = 0) -> np.ndarray:
    """Targets near the map's end effectors (reachable) plus a few far outside the limb's reach."""
    rng = np.random.default_rng(seed)
    ends = solver.model.fk_table.end_effectors
    picked = ends[rng.integers(0, len(ends), count)]
    noise = rng.normal(scale=0.02 * solver.limb.limb_length, size=picked.shape)
    out = picked + noise
    out[::10] *= 5.0  # every tenth target out of reach
    return out


def server_timing_ms(response) -> float:
    match = TIMING.match(response.headers.get("server-timing", ""))
    assert match, f"Server-Timing header missing or malformed: {response.headers.get('server-timing')!r}"
    return float(match.group(1))


def test_healthz(http):
    response = http.get("/healthz")
    assert response.status_code == 200
    assert response.json() == {"status": "ok"}


def test_model_listing_matches_core(http, solvers, server):
    listed = {m["id"]: m for m in http.get("/v1/models").json()["models"]}
    assert set(MODELS) <= set(listed)
    if server.started_by_tests:  # our own models directory: exactly the loadable files
        assert set(listed) == set(MODELS)
    for model_id in MODELS:
        served = {k: listed[model_id].pop(k) for k in ("folder", "sha256", "loaded_at")}  # where and when
        assert listed[model_id] == model_summary(solvers[model_id].model)
        assert len(served["sha256"]) == 64 and served["folder"] and served["loaded_at"].endswith("Z")


@pytest.mark.parametrize("model_id", MODELS)
def test_model_detail_matches_core(http, solvers, assert_same, model_id):
    response = http.get(f"/v1/models/{model_id}")
    assert response.status_code == 200
    detail = response.json()
    served = {k: detail.pop(k) for k in ("folder", "sha256", "loaded_at")}  # where and when it was loaded
    assert_same(detail, model_detail(solvers[model_id].model))
    assert served == {k: v for k, v in http.get("/v1/models").json()["models"][0].items() if k in served} or \
        all(served.values())
    assert len(detail["dof_ranges"]) == detail["dof"]


@pytest.mark.parametrize("model_id", MODELS)
@pytest.mark.parametrize("refine", [False, True])
def test_solve_matches_core(http, solvers, assert_same, model_id, refine):
    solver = solvers[model_id]
    for target in targets_for(solver, 12, seed=1):
        response = http.post(f"/v1/models/{model_id}/solve", json={"target": target.tolist(), "refine": refine})
        assert response.status_code == 200, response.text
        server_timing_ms(response)
        expected = solution_to_dict(solver.limb, solver.solve(target, refine=refine))
        assert_same(response.json(), expected)


def test_solve_passes_tolerance_and_iteration_cap(http, solvers, assert_same):
    solver = solvers[LEG]
    target = targets_for(solver, 1, seed=2)[0] + 1.0
    body = {"target": target.tolist(), "refine": True, "tolerance": 0.5, "max_iterations": 3}
    answer = http.post(f"/v1/models/{LEG}/solve", json=body).json()
    assert answer["refined"] is True and answer["iterations"] <= 3
    expected = solver.solve(target, refine=True, tolerance=0.5, max_iterations=3)
    assert_same(answer, solution_to_dict(solver.limb, expected))
    capped = http.post(f"/v1/models/{LEG}/solve", json={**body, "max_iterations": 0}).json()
    assert capped["iterations"] == 0 and capped["refined"] is True


def test_unreachable_target_is_an_answer_not_an_error(http):
    response = http.post(f"/v1/models/{LEG}/solve", json={"target": [500.0, 500.0, 500.0]})
    assert response.status_code == 200
    answer = response.json()
    assert answer["reachable"] is False and answer["error"] > 100


@pytest.mark.parametrize("model_id", MODELS)
def test_batch_matches_core_in_order(http, solvers, assert_same, model_id):
    solver = solvers[model_id]
    targets = targets_for(solver, 1000, seed=3)
    response = http.post(f"/v1/models/{model_id}/solve/batch", json={"targets": targets.tolist()})
    assert response.status_code == 200, response.text
    server_timing_ms(response)
    expected = batch_to_dicts(solver.limb, solver.solve_batch(targets))
    assert_same(response.json(), {"solutions": expected})


def test_refined_batch_matches_core(http, solvers, assert_same):
    solver = solvers[LEG]
    targets = targets_for(solver, 40, seed=4)
    response = http.post(f"/v1/models/{LEG}/solve/batch", json={"targets": targets.tolist(), "refine": True})
    assert response.status_code == 200, response.text
    expected = batch_to_dicts(solver.limb, solver.solve_batch(targets, refine=True))
    assert_same(response.json()["solutions"], expected)


def test_batch_at_the_limit_is_answered(http):
    targets = [[0.1 * (i % 50), -12.0, 1.0] for i in range(10_000)]
    response = http.post(f"/v1/models/{LEG}/solve/batch", json={"targets": targets})
    assert response.status_code == 200
    assert len(response.json()["solutions"]) == 10_000


def test_empty_batch(http):
    for refine in (False, True):
        response = http.post(f"/v1/models/{LEG}/solve/batch", json={"targets": [], "refine": refine})
        assert response.status_code == 200
        assert response.json() == {"solutions": []}


@pytest.mark.parametrize("model_id", MODELS)
def test_candidates_match_core(http, solvers, assert_same, model_id):
    solver = solvers[model_id]
    for target in targets_for(solver, 6, seed=5):
        body = {"target": target.tolist(), "max_candidates": 5, "max_distance": 0.1 * solver.limb.limb_length}
        response = http.post(f"/v1/models/{model_id}/candidates", json=body)
        assert response.status_code == 200, response.text
        server_timing_ms(response)
        expected = solver.candidates(target, 5, 0.1 * solver.limb.limb_length)
        assert_same(response.json(), {"candidates": [solution_to_dict(solver.limb, s) for s in expected]})
        assert 1 <= len(response.json()["candidates"]) <= 5  # best first by their modes' weight (core tests)


def test_candidates_defaults(http, solvers, assert_same):
    solver = solvers[LEG]
    target = targets_for(solver, 1, seed=6)[0]
    answer = http.post(f"/v1/models/{LEG}/candidates", json={"target": target.tolist()}).json()
    expected = [solution_to_dict(solver.limb, s) for s in solver.candidates(target)]
    assert_same(answer["candidates"], expected)


@pytest.mark.parametrize("model_id", MODELS)
def test_refine_matches_core(http, solvers, assert_same, model_id):
    solver = solvers[model_id]
    rng = np.random.default_rng(7)
    lo, hi = solver.model.ranges.lo, solver.model.ranges.hi
    for target in targets_for(solver, 6, seed=8):
        start = rng.uniform(lo, hi)
        response = http.post(f"/v1/models/{model_id}/refine", json={"target": target.tolist(), "dofs": start.tolist()})
        assert response.status_code == 200, response.text
        server_timing_ms(response)
        answer = response.json()
        assert answer["refined"] is True and answer["neuron"] is None
        assert_same(answer, solution_to_dict(solver.limb, solver.refine(target, start)))


def test_solution_shape_follows_the_contract(http, solvers):
    solver = solvers[LEG]
    answer = http.post(f"/v1/models/{LEG}/solve", json={"target": [1.5, -14.0, 2.0]}).json()
    limb = solver.limb
    assert len(answer["dofs"]) == limb.dof
    assert [j["name"] for j in answer["joints"]] == list(limb.joint_names)
    assert [j["channels"] for j in answer["joints"]] == [list(c) for c in limb.channels]
    assert sum((j["rotation_deg"] for j in answer["joints"]), []) == answer["dofs"]
    assert all(len(j["quaternion_wxyz"]) == 4 for j in answer["joints"])
    assert len(answer["positions"]) == limb.n_joints + 1
    assert answer["end_effector"] == answer["positions"][-1]
    assert answer["positions"][0] == [0.0, 0.0, 0.0]
    assert isinstance(answer["neuron"], int) and answer["iterations"] == 0 and answer["refined"] is False


def test_integers_are_accepted_as_numbers(http):
    response = http.post(f"/v1/models/{LEG}/solve", json={"target": [1, -14, 2]})
    assert response.status_code == 200


def test_openapi_documents_the_bodies(http):
    spec = http.get("/openapi.json").json()
    solve = spec["paths"]["/v1/models/{skeleton}/{limb}/solve"]["post"]
    schema = solve["requestBody"]["content"]["application/json"]["schema"]
    assert "target" in schema["properties"] and schema.get("examples")
    assert "200" in solve["responses"] and "422" in solve["responses"]
    assert [p["name"] for p in solve["parameters"]] == ["skeleton", "limb"]
    assert http.get("/docs").status_code == 200
