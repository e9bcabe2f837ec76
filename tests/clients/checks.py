"""What every engine client must print for the plan (see conftest.py), checked against the server.

A client program prints one JSON object per line, each with a ``kind``. Answers must equal the
server's own HTTP answer to the same request (floats to 1e-9 relative: a JSON round trip through
the engine's number type); conversions must equal the transform computed here with numpy.
"""
from __future__ import annotations

import json
from collections import defaultdict

import numpy as np
from scipy.spatial.transform import Rotation

from support import service_helpers

ORIENTATION_MET_DEG = 5.0  # a real frame's own end-effector rotation, refined: close to met


def parse_lines(stdout: str) -> dict[str, list[dict]]:
    out = defaultdict(list)
    for line in stdout.splitlines():
        line = line.strip()
        if line.startswith("{"):
            doc = json.loads(line)
            out[doc.pop("kind")].append(doc)
    return out


def same(got, expected, path="answer"):
    service_helpers()._assert_same(got, expected, path)


def post(http, path: str, body: dict) -> dict:
    answer = http.post(path, json=body)
    assert answer.status_code == 200, answer.text
    return answer.json()


def check_http(lines, plan, http) -> None:
    base = f"/v1/models/{plan['model']}"
    solves = sorted(lines["http_solve"], key=lambda d: d["i"])
    assert len(solves) == len(plan["targets"])
    for line, target in zip(solves, plan["targets"]):
        expected = post(http, base + "/solve", {"target": target})
        same(line["answer"], expected, f"solve {target}")
        typed = line.get("typed")  # the client's own typed fields, read back out (C#)
        if typed is None:
            continue
        for key in ("dofs", "positions", "end_effector", "error", "reachable", "neuron", "refined", "iterations"):
            same(typed[key], expected[key], f"typed {key}")
        same(typed["quaternions"], [j["quaternion_wxyz"] for j in expected["joints"]], "typed quaternions")
    for line in lines["http_refine"]:
        target = plan["targets"][line["i"]]
        same(line["answer"], post(http, base + "/solve", {"target": target, "refine": True}), f"refined {target}")
    assert not solves[-1]["answer"]["reachable"]  # the far target: an answer, not an error
    [batch] = lines["http_batch"]
    same(batch["answers"], post(http, base + "/solve/batch", {"targets": plan["targets"]})["solutions"], "batch")
    [cands] = lines["http_candidates"]
    same(cands["answers"], post(http, base + "/candidates", {"target": plan["targets"][0], "max_candidates": 4})["candidates"],
         "candidates")
    [detail] = lines["http_detail"]
    same(detail["answer"], http.get(base).json(), "model detail")
    [space] = lines["space"]
    same(space["answer"], http.get(base + "/space").json(), "model space")
    # cmu: forward +Z, up +Y, right -X, read from the server's answer by the client.
    assert (space["forward"], space["up"], space["right"]) == ([0, 0, 1], [0, 1, 0], [-1, 0, 0])


def check_errors(lines) -> None:
    errors = {e["what"]: e for e in lines["error"]}
    assert errors["unknown_model"]["status"] == 404 and errors["unknown_model"]["code"] == "unknown_model"
    assert errors["ws_unknown_model"]["code"] == "unknown_model"
    bad = errors["non_unit_orientation"]
    assert bad["status"] == 422 and "orientation" in bad["message"], bad
    assert "http://" in errors["bad_url"]["message"] and "localhost:8000" in errors["bad_url"]["message"]


def check_stream(lines, plan, http) -> None:
    base = f"/v1/models/{plan['model']}"
    http_answers = {d["i"]: d["answer"] for d in lines["http_solve"]}
    ws = sorted(lines["ws_solve"], key=lambda d: d["i"])
    assert len(ws) == len(plan["targets"])
    for line in ws:
        same(line["answer"], http_answers[line["i"]], f"stream solve {line['i']}")
    [many] = lines["ws_many"]
    expected = [post(http, base + "/solve", {"target": t, "refine": True}) for t in plan["targets"]]
    same(many["answers"], expected, "array message")


def check_tracks(lines, plan, http) -> None:
    """A track's first frame is the stateless refined answer; each later one is the answer to
    ``previous`` = the frame before's dofs; a reset starts afresh."""
    base = f"/v1/models/{plan['model']}"
    track = [d["answer"] for d in sorted(lines["ws_track"], key=lambda d: d["i"])]
    path = plan["track_path"]
    assert len(track) == len(path)
    first = post(http, base + "/solve", {"target": path[0], "refine": True})
    same(_without_tracked(track[0]), _without_tracked(first), "track frame 0")
    for i in range(1, len(path)):
        assert track[i].get("tracked") is True, f"frame {i} of the track is not tracked: {track[i].get('tracked')!r}"
        expected = post(http, base + "/solve", {"target": path[i], "previous": track[i - 1]["dofs"]})
        same(track[i], expected, f"track frame {i}")
    [reset] = lines["ws_track_reset"]
    same(_without_tracked(reset["answer"]), _without_tracked(first), "track after reset")


def check_fields(lines, plan, http) -> None:
    """With fields: a track's compact answers are its full answers' dofs (the same path, so the
    same postures, float for float); an array's answers hold the three fields asked, in order, as
    the server answers them in full; an unknown field is the server's invalid_request."""
    base = f"/v1/models/{plan['model']}"
    full = [d["answer"] for d in sorted(lines["ws_track"], key=lambda d: d["i"])]
    compact = sorted(lines["ws_track_fields"], key=lambda d: d["i"])
    assert len(compact) == len(full) == len(plan["track_path"])
    for line, whole in zip(compact, full):
        same(line["answer"], {"dofs": whole["dofs"]}, f"compact track frame {line['i']}")
        if "typed_dofs" in line:  # the client's own typed field (C#)
            same(line["typed_dofs"], whole["dofs"], f"typed dofs {line['i']}")
    [many] = lines["ws_many_fields"]
    for got, target in zip(many["answers"], plan["targets"]):
        expected = post(http, base + "/solve", {"target": target, "refine": True})
        kept = ["dofs", "error", "reachable"] + (["warnings"] if "warnings" in expected else [])  # as asked, then warnings
        assert list(got) == kept, got
        same(got, {k: expected[k] for k in kept}, f"array with fields {target}")
    error = next(e for e in lines["error"] if e["what"] == "ws_unknown_field")
    assert error["code"] == "invalid_request" and "fields[1]" in error["message"], error


def _without_tracked(answer: dict) -> dict:
    return {k: v for k, v in answer.items() if k != "tracked"}


def check_orientation(lines, plan, http) -> None:
    base = f"/v1/models/{plan['model']}"
    [line] = lines["http_orientation"]
    case = plan["orientation_case"]
    expected = post(http, base + "/solve", {"target": case["target"], "refine": True, "orientation": case["orientation"]})
    same(line["answer"], expected, "6-DOF solve")
    typed = line.get("typed", {"end_effector_orientation_wxyz": expected["end_effector_orientation_wxyz"],
                                "orientation_error_deg": expected["orientation_error_deg"]})
    same(typed["end_effector_orientation_wxyz"], expected["end_effector_orientation_wxyz"], "typed orientation")
    same(typed["orientation_error_deg"], expected["orientation_error_deg"], "typed orientation error")
    assert expected["orientation_error_deg"] < ORIENTATION_MET_DEG, expected["orientation_error_deg"]


def _matrix(wxyz) -> np.ndarray:
    w, x, y, z = wxyz
    return Rotation.from_quat([x, y, z, w]).as_matrix()


def check_conversions(lines, plan, atol: float = 1e-9, rotation_atol: float = 1e-6) -> None:
    """to_limb = C·Pᵀ·(p − origin); a rotation R with rest F goes to C·Pᵀ·R·F⁻¹·Cᵀ; both round-trip."""
    got = {d["case"]: d for d in lines["conversion"]}
    assert len(got) == len(plan["conversions"])
    for k, case in enumerate(plan["conversions"]):
        line = got[k]
        change, parent, rest = np.array(case["change"], float), _matrix(case["parent_wxyz"]), _matrix(case["rest_wxyz"])
        points = np.array(case["points"])
        expected = (change @ parent.T @ (points - case["origin"]).T).T
        np.testing.assert_allclose(line["to_limb"], expected, atol=atol, err_msg=f"case {k} points")
        np.testing.assert_allclose(line["round_trip"], points, atol=atol, err_msg=f"case {k} round trip")
        for i, wxyz in enumerate(case["rotations"]):
            want = change @ parent.T @ _matrix(wxyz) @ rest.T @ change.T
            np.testing.assert_allclose(_matrix(line["rot_to_limb"][i]), want, atol=rotation_atol, err_msg=f"case {k} rotation {i}")
            np.testing.assert_allclose(_matrix(line["rot_round_trip"][i]), _matrix(wxyz), atol=rotation_atol,
                                       err_msg=f"case {k} rotation {i} round trip")
    # One transform by hand: Unreal (forward 1, right 2, up 3) is CMU (x = -right, y = up, z = forward).
    unreal = next(k for k, c in enumerate(plan["conversions"]) if c["engine"] == "unreal")
    np.testing.assert_allclose(got[unreal]["to_limb"][1], [-2.0, 3.0, 1.0], atol=atol)


def check_limits(lines, plan, http) -> None:
    """For a target the limb reaches only outside the learned regions: "strict" misses it
    inside them, "soft" meets it with the excess and a warning naming a joint, each as the
    server's own answer; a track's first frame takes limits as a stateless solve does; a
    value other than "soft" or "strict" is refused by the client, naming it."""
    case = plan["limits_case"]
    base = f"/v1/models/{case['model']}/solve"
    answers = {d["limits"]: d["answer"] for d in lines["http_limits"]}
    assert sorted(answers) == ["soft", "strict"], sorted(answers)
    for limits, answer in answers.items():
        expected = post(http, base, {"target": case["target"], "refine": True, "limits": limits})
        same(answer, expected, f"solve with limits {limits}")
        typed = next((d.get("typed") for d in lines["http_limits"] if d["limits"] == limits), None)
        if typed is not None:  # the client's own typed field (C#)
            same(typed["limit_excess_deg"], expected["limit_excess_deg"], f"typed limit_excess_deg ({limits})")
    strict, soft = answers["strict"], answers["soft"]
    assert not strict["reachable"] and strict["limit_excess_deg"] == 0, strict
    assert soft["reachable"] and soft["limit_excess_deg"] > 0, soft
    assert any(joint in warning for warning in soft.get("warnings", []) for joint in case["joints"]), soft
    tracks = {d["limits"]: d["answer"] for d in lines["ws_limits_track"]}
    assert sorted(tracks) == ["soft", "strict"], sorted(tracks)
    for limits, answer in tracks.items():
        same(_without_tracked(answer), _without_tracked(answers[limits]), f"track frame with limits {limits}")
    [bad] = [e for e in lines["error"] if e["what"] == "bad_limits"]
    assert "limits" in bad["message"].lower() and "hard" in bad["message"] and "strict" in bad["message"], bad
