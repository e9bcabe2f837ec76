"""The Godot addon (clients/godot/addons/iik/), run headless by Debian's godot3-server against a real server.

The test makes a throw-away Godot project holding the addon and tests/clients/godot/client_check.gd,
runs it with ``godot3-server --no-window -s``, and compares the JSON lines it prints with the
server's own answers. Godot 3's Vector3 and Basis hold 32-bit floats: the world <-> limb
conversion is checked to 1e-4 units (answers themselves stay 64-bit: JSON numbers are doubles).
"""
from __future__ import annotations

import numpy as np
import pytest

import checks
from support import HERE, godot_project, run_godot

SCRIPT = HERE / "godot" / "client_check.gd"


@pytest.fixture(scope="module")
def lines(plan_file, tmp_path_factory):
    project = godot_project(tmp_path_factory.mktemp("godot"), SCRIPT)
    run = run_godot(project, "res://client_check.gd", {"IIK_PLAN": str(plan_file)}, timeout=300)
    parsed = checks.parse_lines(run.stdout)
    assert parsed["aim"], "the script did not run to its end:\n" + run.stdout[-3000:] + run.stderr[-3000:]
    return parsed


def test_http_answers_equal_the_servers(lines, plan, http):
    checks.check_http(lines, plan, http)


def test_errors_name_the_problem(lines):
    checks.check_errors(lines)


def test_stream_answers_equal_http(lines, plan, http):
    checks.check_stream(lines, plan, http)


def test_tracks_answer_from_the_previous_frame(lines, plan, http):
    checks.check_tracks(lines, plan, http)


def test_compact_stream_answers(lines, plan, http):
    checks.check_fields(lines, plan, http)


def test_orientation_target(lines, plan, http):
    checks.check_orientation(lines, plan, http)


def test_world_limb_conversion(lines, plan):
    checks.check_conversions(lines, plan, atol=1e-4, rotation_atol=1e-5)


def test_aim_points_the_bone_at_the_target(lines):
    [aim] = lines["aim"]
    np.testing.assert_allclose(aim["axis"], aim["wanted"], atol=1e-5)
    assert abs(aim["determinant"] - 1) < 1e-5  # a rotation, no scale or mirror


def test_a_skeleton_posed_from_an_answer_reaches_the_target(lines, plan):
    """The engine guide's recipe, end to end in Godot: limb space from the rig's bones, the
    answer posed by aiming each bone, the posed joints read back in world space."""
    [doc] = lines["skeleton"]
    np.testing.assert_allclose(doc["posed"], doc["wanted"], atol=1e-3)  # every joint where the answer put it
    np.testing.assert_allclose(doc["posed"][-1], doc["target_world"], atol=1e-3 + doc["answer"]["error"])
    np.testing.assert_allclose(doc["limb_target"], plan["targets"][1], atol=1e-4)


def test_limits_soft_meets_what_strict_misses(lines, plan, http):
    checks.check_limits(lines, plan, http)
    refused = {e["what"]: e for e in lines["error"]}
    assert refused["bad_limits"]["code"] == refused["ws_bad_limits"]["code"] == "invalid_request", refused
    assert '"Soft"' in refused["ws_bad_limits"]["message"], refused["ws_bad_limits"]
    [frame] = lines["ws_many_bad_limits"]
    assert frame["codes"] == ["invalid_request", "invalid_request"], frame  # the frame's limbs go together
