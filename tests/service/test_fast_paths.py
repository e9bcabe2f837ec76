"""The hand-checked path for tracked and 6-DOF solves (a target with any of ``orientation``,
``hint`` and ``refine``, beside ``track``/``reset``) accepts exactly what the schema accepts,
and the server answers and refuses such frames as through the full validation.

Over the stream, a request is sent twice: as is (the hand-checked path where it qualifies) and
with ``"hint_weight": 1.0`` added, its default, which no hand-checked path takes, so pydantic
validates it. Both must get the same answers and the same errors.
"""
from __future__ import annotations

import json
import math

import pytest
from pydantic import ValidationError
from websockets.sync.client import connect

from service.bodies import CheckedSolve, _checked_solve, validate
from service.errors import ApiError
from service.schemas import SolveRequest

LEG = "cmu/right_leg"
TARGET = [1.5, -14.0, 2.0]
UNIT = [0.9681, 0.0357, -0.0811, 0.2343]  # |q| within 1e-3 of 1
HINT = [0.6, -6.8, 6.0]
NORM = math.sqrt(sum(v * v for v in UNIT))

CASES = [
    {"target": TARGET, "orientation": UNIT},
    {"target": TARGET, "orientation": [1, 0, 0, 0]},
    {"target": TARGET, "orientation": [v / NORM for v in UNIT], "refine": True},
    {"target": TARGET, "orientation": [1.0009, 0, 0, 0]},
    {"target": TARGET, "orientation": [1.0011, 0, 0, 0]},
    {"target": TARGET, "orientation": [0.5, 0, 0, 0]},
    {"target": TARGET, "orientation": [1, 0, 0]},
    {"target": TARGET, "orientation": [1, 0, 0, 0, 0]},
    {"target": TARGET, "orientation": [True, 0, 0, 0]},
    {"target": TARGET, "orientation": ["1", 0, 0, 0]},
    {"target": TARGET, "orientation": [1, 0, 0, float("nan")]},
    {"target": TARGET, "orientation": None},
    {"target": TARGET, "orientation": (1, 0, 0, 0)},
    {"target": TARGET, "hint": HINT},
    {"target": TARGET, "hint": [0, 0, 1e9]},
    {"target": TARGET, "hint": [0, 0, 1.0000001e9]},
    {"target": TARGET, "hint": [0, 0]},
    {"target": TARGET, "hint": [0, 0, False]},
    {"target": TARGET, "hint": None},
    {"target": TARGET, "hint": HINT, "orientation": UNIT, "refine": False},
    {"target": TARGET, "refine": True},
    {"target": TARGET, "refine": False},
    {"target": TARGET, "refine": 1},
    {"target": TARGET, "refine": "true"},
    {"target": TARGET, "refine": None},
    {"target": [True, 0, 0], "refine": True},
    {"target": [0, 0, 10**30], "orientation": UNIT},
    {"target": [0, 0], "hint": HINT},
    {"orientation": UNIT},
    {"target": TARGET, "orientation": UNIT, "orientation_weight": 0.5},
    {"target": TARGET, "hint": HINT, "bogus": 1},
]


@pytest.mark.parametrize("data", CASES, ids=repr)
def test_checked_path_agrees_with_the_schema(data):
    try:
        expected = SolveRequest.model_validate(data).model_dump()
    except ValidationError:
        expected = None
    checked = _checked_solve(data)
    if checked is not None:  # taken only for what the schema accepts, with the same result
        assert checked.model_dump() == expected
    try:
        got = validate(SolveRequest, data).model_dump()
    except ApiError:
        got = None
    assert got == expected


def test_checked_path_is_taken_for_tracked_and_6dof_frames():
    for data in ({"target": TARGET, "orientation": UNIT, "refine": True}, {"target": TARGET, "hint": HINT},
                 {"target": TARGET, "orientation": UNIT, "hint": HINT}):
        assert type(validate(SolveRequest, data)) is CheckedSolve


def _exchange(ws, message: dict) -> dict:
    ws.send(json.dumps(message))
    return json.loads(ws.recv(timeout=30))


def _frames() -> list[dict]:
    """A track going round a small circle, some frames with an orientation or a hint, one reset."""
    out = []
    for i in range(24):
        angle = 2 * math.pi * i / 24
        frame = {"id": i, "op": "solve", "model": LEG, "track": "leg",
                 "target": [TARGET[0] + math.cos(angle), TARGET[1], TARGET[2] + math.sin(angle)]}
        if i % 3 == 1:
            frame["orientation"] = UNIT
        if i % 4 == 2:
            frame["hint"] = HINT
        if i == 12:
            frame["reset"] = True
        out.append(frame)
    return out


def test_tracked_frames_are_answered_as_through_the_full_validation(server, assert_same):
    with connect(server.ws_url, open_timeout=30) as fast, connect(server.ws_url, open_timeout=30) as full:
        for frame in _frames():
            got = _exchange(fast, frame)
            expected = _exchange(full, {**frame, "hint_weight": 1.0})
            assert "result" in got, got
            assert got["result"]["tracked"] is (frame["id"] not in (0, 12))
            assert_same(got, expected)


@pytest.mark.parametrize("fields", [
    {"orientation": [1.0011, 0, 0, 0]},
    {"orientation": [1, 0, 0]},
    {"orientation": [True, 0, 0, 0]},
    {"orientation": None, "refine": "yes"},
    {"hint": [0, 0]},
    {"hint": [0, 0, 1.0000001e9]},
    {"refine": 1},
    {"target": [0, 0, "1"]},
], ids=repr)
def test_bad_tracked_frames_get_the_same_errors(server, fields):
    with connect(server.ws_url, open_timeout=30) as ws:
        first = {"id": 1, "op": "solve", "model": LEG, "target": TARGET, "track": "leg"}
        assert "result" in _exchange(ws, first)
        bad = {**first, "id": 2, **fields}
        got = _exchange(ws, bad)
        expected = _exchange(ws, {**bad, "hint_weight": 1.0})
        assert got == expected and got["error"]["code"] == "invalid_request", got
        field = got["error"]["fields"][0]["field"]
        assert field.split("[")[0] in fields, got
        # The refused frame left the track as it was: the next one is still tracked.
        assert _exchange(ws, {**first, "id": 3})["result"]["tracked"] is True
