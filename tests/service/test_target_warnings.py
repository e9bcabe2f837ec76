"""The warnings for a target out of place, from HTTP and from ``iik solve`` alike, on the cases a
user met: metres sent to a model in centimetre-like units, a target 1.54 limb lengths away (no
inch factor offered: it does not fit), a target just inside the body (no question of units),
and metres sent to the CMU unit of 5.64 cm (the factor into that unit is named)."""
from __future__ import annotations

import json

import numpy as np
import pytest

from iik_core.folders import SHIPPED_MODELS_DIR as SHIPPED

LEG = "cmu/right_leg"


def http_warnings(http, target) -> list[str]:
    answer = http.post(f"/v1/models/{LEG}/solve", json={"target": list(map(float, target))})
    assert answer.status_code == 200, answer.text
    return answer.json().get("warnings", [])


def cli_warnings(run_iik, server, target) -> list[str]:
    # The shipped models the server loaded, read here (a container's own path is not this machine's).
    done = run_iik("solve", LEG, *map(repr, map(float, target)), "--models-dir", str(SHIPPED))
    assert done.returncode == 0, done.stderr
    assert json.loads(done.stdout)["dofs"]
    prefix = "iik solve: warning: "
    return [line[len(prefix):] for line in done.stderr.splitlines() if line.startswith(prefix)]


@pytest.fixture(scope="module")
def leg(solvers):
    return solvers[LEG].model


def both(http, run_iik, local_server, target) -> str:
    """The one warning both give the target, checked equal word for word."""
    over_http = http_warnings(http, target)
    assert over_http == cli_warnings(run_iik, local_server, target)
    assert len(over_http) == 1, over_http
    return over_http[0]


def test_metres_sent_to_a_model_in_centimetre_units_name_100(http, run_iik, local_server):
    warning = both(http, run_iik, local_server, [-0.03, -0.14, 0.01])
    assert "Scaled by 100 (as from metres to centimetres) it would be within reach" in warning, warning


def test_a_target_1_54_limb_lengths_away_is_not_offered_an_inch_factor(http, run_iik, local_server, leg):
    """A direction where the target divided by 2.54 lies in the reach grid (the factor the old
    wording offered); at 1.54 limb lengths that is not a unit mistake."""
    length = leg.limb.limb_length
    toes = leg.fk_table.end_effectors
    directions = toes / np.linalg.norm(toes, axis=1, keepdims=True)
    fitting = [d for d in directions if leg.workspace.contains_one(d * 1.54 * length / 2.54)]
    assert fitting, "no direction where 1/2.54 brings the target into the grid"
    warning = both(http, run_iik, local_server, fitting[0] * 1.54 * length)
    assert "1.5 times the model's limb length" in warning and "far outside" in warning, warning
    assert "2.54" not in warning and "Scaled by" not in warning, warning


def test_a_target_just_inside_the_body_is_not_asked_about_units(http, run_iik, local_server, leg):
    nearest = leg.workspace.nearest_reach
    warning = both(http, run_iik, local_server, [0.0, -0.9 * nearest, 0.0])
    assert "nearer than any posture inside the joint limits" in warning and f"{nearest:.4g}" in warning, warning
    assert "units" not in warning and "Scaled by" not in warning, warning


def test_metres_sent_to_the_cmu_unit_name_the_factor_into_that_unit(http, run_iik, local_server, leg):
    metres_per_unit = leg.source.metres_per_unit
    toe = leg.fk_table.end_effectors[0]
    assert leg.workspace.contains_one(toe)
    warning = both(http, run_iik, local_server, toe * metres_per_unit)
    assert f"Scaled by {1 / metres_per_unit:.4g} (as from metres to this model's unit of 5.644 cm)" in warning, warning


def test_a_reachable_target_gets_no_warning_anywhere(http, run_iik, local_server, leg):
    toe = leg.fk_table.end_effectors[0]
    assert http_warnings(http, toe) == [] and cli_warnings(run_iik, local_server, toe) == []
