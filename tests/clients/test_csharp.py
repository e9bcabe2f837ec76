"""The C# client (clients/csharp/), compiled with Mono's mcs, run with mono against a real server."""
from __future__ import annotations

import subprocess

import numpy as np
import pytest

import checks
from support import PROJECT, require_tool

SOURCES = sorted((PROJECT / "clients" / "csharp").glob("*.cs"))
PROGRAM = PROJECT / "tests" / "clients" / "csharp" / "ClientCheck.cs"


@pytest.fixture(scope="module")
def lines(plan_file, tmp_path_factory):
    mcs, mono = require_tool("mcs"), require_tool("mono")
    exe = tmp_path_factory.mktemp("csharp") / "ClientCheck.exe"
    build = subprocess.run([mcs, "-warnaserror+", "-out:" + str(exe), "-r:System.Net.Http.dll", *map(str, SOURCES), str(PROGRAM)],
                           capture_output=True, text=True, timeout=300)
    assert build.returncode == 0, build.stdout + build.stderr
    run = subprocess.run([mono, str(exe), str(plan_file)], capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    return checks.parse_lines(run.stdout)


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
    checks.check_conversions(lines, plan)


def test_bones_aimed_at_an_answer_reach_the_target(lines):
    """Unity axes, a turned and leaning character, bones in arbitrary poses: aimed root to tip
    at the answer's world joints, their forward kinematics lands on them and on the target."""
    [doc] = lines["pose"]
    np.testing.assert_allclose(doc["posed"], doc["wanted"], atol=1e-9)
    np.testing.assert_allclose(doc["posed"][-1], doc["target_world"], atol=1e-9 + doc["error"])


def test_batch_with_orientations_and_hints(lines, plan, http):
    [line] = lines["http_batch_6dof"]
    body = {"targets": plan["targets"], "refine": True,
            "orientations": [plan["orientation_case"]["orientation"], None, None], "hints": [None, [0, -7, 5], None]}
    checks.same(line["answers"], checks.post(http, f"/v1/models/{plan['model']}/solve/batch", body)["solutions"], "6-DOF batch")


def test_limits_soft_meets_what_strict_misses(lines, plan, http):
    checks.check_limits(lines, plan, http)
