"""The Python client (service/client.py, service/client_space.py) against a real server, with the
same checks as the C# and Godot clients (checks.py), plus what only its program prints: an
array message with one refused item, and tracks driven through ``Track.request``."""
from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

import checks
from support import HERE

PROGRAM = HERE / "python" / "client_check.py"


@pytest.fixture(scope="module")
def lines(plan_file):
    run = subprocess.run([sys.executable, str(PROGRAM), str(plan_file)], capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    parsed = checks.parse_lines(run.stdout)
    assert parsed["done"], "the program did not run to its end:\n" + run.stdout[-3000:]
    return parsed


def test_http_answers_equal_the_servers(lines, plan, http):
    checks.check_http(lines, plan, http)


def test_errors_name_the_problem(lines):
    checks.check_errors(lines)


def test_stream_answers_equal_http(lines, plan, http):
    checks.check_stream(lines, plan, http)


def test_tracks_answer_from_the_previous_frame(lines, plan, http):
    checks.check_tracks(lines, plan, http)


def test_tracks_driven_by_requests_in_array_messages_answer_the_same(lines, plan, http):
    """``Track.request`` frames sent through ``many``: tracked as ``Track.solve``'s, the reset included."""
    [line] = lines["ws_track_requests"]
    framed = [{"kind": "ws_track", "i": i, "answer": a} for i, a in enumerate(line["answers"][:-1])]
    checks.check_tracks({"ws_track": framed, "ws_track_reset": [{"answer": line["answers"][-1]}]}, plan, http)


def test_one_refused_item_keeps_the_frames_other_answers(lines, plan, http):
    [line] = lines["ws_many_mixed"]
    first, refused, third = line["answers"]
    base = f"/v1/models/{plan['model']}/solve"
    checks.same(first, checks.post(http, base, {"target": plan["targets"][0]}), "item 0")
    checks.same(third, checks.post(http, base, {"target": plan["targets"][1]}), "item 2")
    assert (refused["item"], refused["model"], refused["request_id"], refused["code"]) == \
        (1, "cmu/no_such_limb", "bad", "unknown_model"), refused
    assert refused["text"].startswith("item 1 (cmu/no_such_limb, id 'bad'): unknown_model"), refused["text"]


def test_orientation_target(lines, plan, http):
    checks.check_orientation(lines, plan, http)


def test_world_limb_conversion(lines, plan):
    checks.check_conversions(lines, plan)
    for line in lines["conversion"]:  # an (n, 3) array at once gives the points one by one
        np.testing.assert_allclose(line["all_at_once"], line["to_limb"], atol=1e-12)


def test_bones_aimed_at_an_answer_reach_the_target(lines):
    [doc] = lines["pose"]
    np.testing.assert_allclose(doc["posed"], doc["wanted"], atol=1e-9)
    np.testing.assert_allclose(doc["posed"][-1], doc["target_world"], atol=1e-9 + doc["error"])


def test_batch_with_orientations_and_hints(lines, plan, http):
    [line] = lines["http_batch_6dof"]
    body = {"targets": plan["targets"], "refine": True,
            "orientations": [plan["orientation_case"]["orientation"], None, None], "hints": [None, [0, -7, 5], None]}
    checks.same(line["answers"], checks.post(http, f"/v1/models/{plan['model']}/solve/batch", body)["solutions"],
                "6-DOF batch")


def test_limits_soft_meets_what_strict_misses(lines, plan, http):
    checks.check_limits(lines, plan, http)


def test_limits_on_every_call_that_refines(lines, plan, http):
    """batch, candidates, refine, array-message track frames and the async client send limits;
    left out, it is the server's default ("soft")."""
    case = plan["limits_case"]
    base = f"/v1/models/{case['model']}"
    for line in lines["http_limits_calls"]:
        limits, target = line["limits"], case["target"]
        body = {"target": target, "limits": limits}
        checks.same(line["batch"], checks.post(http, base + "/solve/batch",
                                               {"targets": [target], "refine": True, "limits": limits})["solutions"],
                    f"batch ({limits})")
        checks.same(line["candidates"], checks.post(http, base + "/candidates", {**body, "max_candidates": 2})["candidates"],
                    f"candidates ({limits})")
        refined = checks.post(http, base + "/refine", {**body, "dofs": line["start"]})
        checks.same(line["refine"], refined, f"refine ({limits})")
        assert refined["reachable"] is (limits == "soft"), refined
    soft = next(d["answer"] for d in lines["http_limits"] if d["limits"] == "soft")
    [default] = lines["http_limits_default"]
    checks.same(default["answer"], soft, "limits left out")
    for line in lines["ws_limits_track_request"]:
        first = next(d["answer"] for d in lines["ws_limits_track"] if d["limits"] == line["limits"])
        checks.same(line["answer"], first, f"Track.request frame ({line['limits']})")
    [strict] = lines["async_limits"]
    checks.same(strict["answer"], checks.post(http, base + "/solve", {"target": case["target"], "refine": True,
                                                                      "limits": "strict"}), "async strict")
    [bad] = [e for e in lines["error"] if e["what"] == "ws_bad_limits"]
    assert "'Soft'" in bad["message"], bad
