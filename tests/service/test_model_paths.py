"""Paths under /v1/models that name no loaded model: 404 ``unknown_model``, never 405."""
from __future__ import annotations

import pytest

LEG = "cmu/right_leg"


def error_of(answer, status: int) -> dict:
    assert answer.status_code == status, answer.text
    return answer.json()["error"]


@pytest.mark.parametrize("path", ["/v1/models/right_leg/solve", "/v1/models/right_leg/solve/batch",
                                  "/v1/models/right_leg/candidates", "/v1/models/right_leg/refine",
                                  "/v1/models/a/b/c/solve"])
def test_a_model_id_without_its_skeleton_is_an_unknown_model(http, path):
    error = error_of(http.post(path, json={"target": [1.5, -14.0, 2.0]}), 404)
    assert error["code"] == "unknown_model"
    assert "SKELETON/LIMB" in error["message"] and LEG in error["message"]  # says the form and lists the loaded ones


def test_the_short_path_names_the_model_part(http):
    error = error_of(http.post("/v1/models/right_leg/solve", json={"target": [1.5, -14.0, 2.0]}), 404)
    assert "'right_leg'" in error["message"]


def test_a_loaded_model_with_the_wrong_method_is_still_405(http):
    assert error_of(http.get(f"/v1/models/{LEG}/solve"), 405)["code"] == "method_not_allowed"
    assert error_of(http.post(f"/v1/models/{LEG}", json={}), 405)["code"] == "method_not_allowed"
    assert error_of(http.delete(f"/v1/models/{LEG}/refine"), 405)["code"] == "method_not_allowed"


def test_an_unknown_operation_of_a_loaded_model_is_not_found(http):
    assert error_of(http.post(f"/v1/models/{LEG}/teleport", json={}), 404)["code"] == "not_found"


def test_an_unknown_model_on_a_compute_route_is_unchanged(http):
    assert error_of(http.post("/v1/models/cmu/no_such/solve", json={"target": [0, 0, 0]}), 404)["code"] == "unknown_model"
