"""Compact batch answers: ``fields`` keeps only some of each Solution's fields, and
``Accept: application/x-npy`` answers one NumPy structured array; both hold the very values of
the full JSON answer (the server over loopback, the full answer as reference)."""
from __future__ import annotations

import io
import math

import numpy as np
import pytest

LEG = "cmu/right_leg"
ARM = "cmu/left_arm"
NPY = "application/x-npy"
ALL = ["dofs", "joints", "positions", "end_effector", "error", "reachable", "neuron", "refined", "iterations",
       "end_effector_orientation_wxyz", "orientation_error_deg", "tracked", "limit_excess_deg"]
UNIT = [0.9681, 0.0357, -0.0811, 0.2343]


def _targets(count: int = 40) -> list[list[float]]:
    rng = np.random.default_rng(7)
    targets = (rng.normal(size=(count, 3)) * 3.0 + [0.0, -12.0, 1.0]).tolist()
    if count > 3:
        targets[3] = [400.0, 0.0, 0.0]  # far outside the leg's reach: a warning
    return targets


def _sequence(count: int = 30) -> list[list[float]]:
    return [[1.5 + math.cos(i / 5), -14.0, 2.0 + math.sin(i / 5)] for i in range(count)]


BODIES = {
    "plain": {"targets": _targets()},
    "refined with orientations": {"targets": _targets(6), "refine": True, "orientations": [UNIT, None] * 3},
    "sequence": {"targets": _sequence(), "sequence": True},
    "scaled": {"targets": _targets(10), "limb_length": 0.9},
}


def _post(http, body: dict, model: str = LEG, accept: str | None = None):
    headers = {"accept": accept} if accept else {}
    return http.post(f"/v1/models/{model}/solve/batch", json=body, headers=headers)


def _full(http, body: dict, model: str = LEG) -> list[dict]:
    response = _post(http, body, model)
    assert response.status_code == 200, response.text
    return response.json()["solutions"]


@pytest.mark.parametrize("name", list(BODIES))
@pytest.mark.parametrize("fields", [["dofs"], ["dofs", "positions"], ["error", "neuron", "tracked", "joints"],
                                    ["orientation_error_deg", "end_effector", "dofs", "dofs"]], ids=repr)
def test_fields_keep_those_of_the_full_answer(http, assert_same, name, fields):
    body = BODIES[name]
    full = _full(http, body)
    response = _post(http, {**body, "fields": fields})
    assert response.status_code == 200 and response.headers["content-type"].startswith("application/json")
    got = response.json()["solutions"]
    assert len(got) == len(full)
    for solution, reference in zip(got, full):
        expected = {k: reference[k] for k in dict.fromkeys(fields)}
        if "warnings" in reference:  # a warning is about the request: it stays
            expected["warnings"] = reference["warnings"]
        assert list(solution) == list(expected)
        assert_same(solution, expected)


@pytest.mark.parametrize("name", list(BODIES))
def test_npy_holds_the_full_answers_values(http, name):
    body = BODIES[name]
    full = _full(http, body)
    response = _post(http, body, accept=NPY)
    assert response.status_code == 200 and response.headers["content-type"] == NPY
    assert "solve;dur=" in response.headers["server-timing"]
    array = np.load(io.BytesIO(response.content), allow_pickle=False)
    assert array.shape == (len(full),)
    assert list(array.dtype.names) == [f for f in ALL if f != "joints"]
    for row, reference in zip(array, full):
        for field in ("dofs", "positions", "end_effector", "end_effector_orientation_wxyz"):
            np.testing.assert_allclose(row[field], reference[field], rtol=1e-12, atol=0)
        assert row["error"] == pytest.approx(reference["error"], rel=1e-12)
        for field in ("reachable", "refined", "tracked", "iterations"):
            assert row[field] == reference[field], field
        assert row["neuron"] == (-1 if reference["neuron"] is None else reference["neuron"])
        expected = reference["orientation_error_deg"]
        assert math.isnan(row["orientation_error_deg"]) if expected is None else \
            row["orientation_error_deg"] == pytest.approx(expected, rel=1e-12)


def test_npy_with_fields_has_those_columns_and_shapes(http):
    body = {"targets": _sequence(12), "sequence": True, "fields": ["positions", "dofs"]}
    full = _full(http, {k: v for k, v in body.items() if k != "fields"}, ARM)
    array = np.load(io.BytesIO(_post(http, body, ARM, accept=NPY).content), allow_pickle=False)
    assert array.dtype.names == ("positions", "dofs")
    dof, positions = len(full[0]["dofs"]), len(full[0]["positions"])
    assert array["dofs"].shape == (12, dof) and array["positions"].shape == (12, positions, 3)
    np.testing.assert_allclose(array["dofs"], [s["dofs"] for s in full], rtol=1e-12)


def test_an_empty_batch_in_npy_has_the_columns_and_no_rows(http):
    array = np.load(io.BytesIO(_post(http, {"targets": [], "fields": ["dofs"]}, accept=NPY).content))
    assert array.shape == (0,) and array.dtype["dofs"].shape == (9,)


def test_json_is_answered_unless_npy_is_asked(http):
    for accept in (None, "application/json", "*/*", "text/html"):
        response = _post(http, {"targets": _targets(3), "fields": ["dofs"]}, accept=accept)
        assert response.headers["content-type"].startswith("application/json"), accept
        assert list(response.json()["solutions"][0]) == ["dofs"]


@pytest.mark.parametrize("fields, problem", [
    ([], "fields"),
    (["dofs", "bogus"], "fields[1]"),
    ("dofs", "fields"),
    ([1], "fields[0]"),
])
def test_bad_fields_are_refused_by_name(http, fields, problem):
    response = _post(http, {"targets": _targets(3), "fields": fields})
    assert response.status_code == 422
    assert response.json()["error"]["fields"][0]["field"] == problem, response.json()


def test_joints_are_not_in_npy(http):
    response = _post(http, {"targets": _targets(3), "fields": ["dofs", "joints"]}, accept=NPY)
    assert response.status_code == 422 and response.headers["content-type"].startswith("application/json")
    error = response.json()["error"]
    assert error["fields"][0]["field"] == "fields" and "joints" in error["message"]
