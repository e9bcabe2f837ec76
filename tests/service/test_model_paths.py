"""Paths under /v1/models: a path naming no loaded model is 404 ``unknown_model`` (never 405), and the
``/space`` route says what limb space is (units, axes, rest positions)."""
from __future__ import annotations

from pathlib import Path

import pytest

LEG = "cmu/right_leg"
SHIPPED = Path(__file__).resolve().parents[2] / "models"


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


# --- the ``/space`` route says what limb space is ---------------------------------------------------


def test_the_detail_states_units_axes_and_rest_positions(http):
    from iik_core.model_file import load_model

    for model_id, units, up, forward in (("cmu/right_leg", "inch", "+Y", "+Z"), ("deepmimic/right_leg", "metres", "+Y", "+X")):
        space = http.get(f"/v1/models/{model_id}/space").json()
        assert units in space["units"] and space["up"] == up and space["forward"] == forward
        assert space["handedness"] == "right"
        limb = load_model(SHIPPED / f"{model_id}.iikm").limb
        assert space["rest_positions"] == limb.forward([0.0] * limb.dof).tolist()
        assert space["rest_positions"][0] == [0.0, 0.0, 0.0]  # the first joint is the origin
        # The rest toe lies forward of the hip and below it, as the axes say.
        toe = space["rest_positions"][-1]
        axis = {"+Z": 2, "+X": 0}[forward]
        assert toe[axis] > 0 and toe[1] < 0


def test_space_of_an_unknown_model_is_404(http):
    assert error_of(http.get("/v1/models/cmu/no_such/space"), 404)["code"] == "unknown_model"
    assert error_of(http.post(f"/v1/models/{LEG}/space", json={}), 405)["code"] == "method_not_allowed"


def test_data_of_unknown_origin_has_no_units():
    import dataclasses

    from iik_core.model import DataSource
    from iik_core.model_file import load_model
    from iik_core.serialize import limb_space

    model = load_model(SHIPPED / "cmu" / "right_leg.iikm")
    other = dataclasses.replace(model, source=DataSource())  # trained without --units, --up, ...
    space = limb_space(other)
    assert space["units"] is None and space["up"] is None and space["right"] is None and space["data"] is None
    assert space["handedness"] == "right"  # BVH's
    assert space["rest_positions"] == limb_space(model)["rest_positions"]


def test_the_space_route_is_the_details_space(http):
    for model_id in ("cmu/right_leg", "deepmimic/right_leg"):
        assert http.get(f"/v1/models/{model_id}/space").json() == http.get(f"/v1/models/{model_id}").json()["space"]
