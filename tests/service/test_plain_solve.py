"""The hand-checked path for ``{"target": [x, y, z]}`` accepts exactly what the schema accepts."""
from __future__ import annotations

import pytest
from pydantic import ValidationError

from service.bodies import _plain_solve, validate
from service.errors import ApiError
from service.schemas import SolveRequest

CASES = [
    {"target": [1, 2, 3]},
    {"target": [1.5, -14.0, 2e-300]},
    {"target": [0, 0, 1e9]},
    {"target": [0, 0, 1.0000001e9]},
    {"target": [0, 0, -(10**30)]},
    {"target": [True, 1, 2]},
    {"target": ["1", 2, 3]},
    {"target": [None, 2, 3]},
    {"target": [1, 2]},
    {"target": [1, 2, 3, 4]},
    {"target": [1, 2, float("nan")]},
    {"target": [1, 2, float("inf")]},
    {"target": (1, 2, 3)},
    {"target": [1, 2, 3], "refine": True},
    {"target": [1, 2, 3], "tolerance": 0.1},
    {"target": [1, 2, 3], "bogus": 1},
    {"targets": [1, 2, 3]},
    {},
]


@pytest.mark.parametrize("data", CASES, ids=repr)
def test_plain_path_agrees_with_the_schema(data):
    try:
        expected = SolveRequest.model_validate(data).model_dump()
    except ValidationError:
        expected = None
    plain = _plain_solve(data)
    if plain is not None:  # taken only for what the schema accepts, with the same result
        assert plain.model_dump() == expected
    try:
        got = validate(SolveRequest, data).model_dump()
    except ApiError:
        got = None
    assert got == expected


def test_plain_path_is_taken_for_the_common_message():
    assert _plain_solve({"target": [1.5, -14.0, 2]}) is not None
