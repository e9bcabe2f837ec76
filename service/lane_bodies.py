"""Compute request bodies checked by hand, for the lane (service/lane.py): what the request
schemas accept, without pydantic.

An engine's foot or hand sends the same few options every frame (``refine``, an
``orientation``, a ``hint``, its last answer as ``previous``, its own ``limb_length``). Through
pydantic such a body costs more to validate (about 10 µs) than a plain solve costs to answer,
and the request object (``model_construct`` included) again as much; a check written for
these fields takes about 2 µs.

Each checker takes a parsed JSON value and returns it as the schema's validation would, or
``None`` wherever the schema might refuse it or word it differently: a missing or unknown
field, a null where null is not allowed, a string or boolean for a number, a value out of its
bounds, a vector of the wrong length, a quaternion off the unit sphere. The lane then hands the
body to the route, whose validation answers the error in its own words, so the two never
disagree on what is an error: they only differ in who answers a valid body. A test checks
both against many variants of each field (tests/service/test_fast_paths.py).

Checks that need the model (``previous`` and ``dofs`` against its DOF count) or the scale
(``limb_length`` against the target) stay in :mod:`.compute`, which raises them for either path.
"""
from __future__ import annotations

import math

from .schemas import (
    MAX_CANDIDATES, MAX_ITERATIONS, MAX_MAGNITUDE, MIN_LIMB_LENGTH, UNIT_NORM_TOLERANCE, CandidatesRequest,
    RefineRequest, SolveRequest,
)

# Returned by a field check for a value the schema does not accept as it is (None is a value).
_REFUSED = object()
# The schemas' whole-number rule (schemas._whole_number): a float with no fraction up to 2**53.
_WHOLE_FLOAT_MAX = 2 ** 53


# --- field checks ----------------------------------------------------------------------------

def _floats(values, count: int | None = None):
    """A list of JSON numbers (not booleans) within ±MAX_MAGNITUDE, as floats, as the schema's
    strict ``float`` gives them; ``count`` numbers when given."""
    if type(values) is not list or count is not None and len(values) != count:
        return _REFUSED
    out = []
    for v in values:
        kind = type(v)
        # The parser gives finite floats only (it refuses NaN, Infinity and overflow), and the
        # bounds compare would refuse them anyway.
        if kind is float:
            if not -MAX_MAGNITUDE <= v <= MAX_MAGNITUDE:
                return _REFUSED
        elif kind is int:
            if not -MAX_MAGNITUDE <= v <= MAX_MAGNITUDE:
                return _REFUSED
            v = float(v)  # exact: every int within the bounds is a float
        else:
            return _REFUSED
        out.append(v)
    return out


def _vector3(value):
    if type(value) is list and len(value) == 3:
        x, y, z = value
        # Three floats, the parser's usual output: the list can be kept as it is (nothing else
        # holds it), which saves building a new one on the hot path.
        if (type(x) is float and type(y) is float and type(z) is float and -MAX_MAGNITUDE <= x <= MAX_MAGNITUDE
                and -MAX_MAGNITUDE <= y <= MAX_MAGNITUDE and -MAX_MAGNITUDE <= z <= MAX_MAGNITUDE):
            return value
    return _floats(value, 3)


def _dofs(value):
    # Any length: the DOF count is the model's, checked in compute (its 422 names the model).
    return _floats(value)


def _quaternion(value):
    values = _floats(value, 4)
    if values is _REFUSED:
        return _REFUSED
    # The schema's own test (schemas._unit_quaternion), the same float operations in the same order.
    norm = math.sqrt(sum(v * v for v in values))
    return _REFUSED if abs(norm - 1.0) > UNIT_NORM_TOLERANCE else values


def _bounded(low: float, high: float):
    """A JSON number within [low, high], as a float (the schema's strict float with ge/le)."""

    def check(value):
        kind = type(value)
        if (kind is float or kind is int) and low <= value <= high:
            return float(value)
        return _REFUSED

    return check


def _whole(low: int, high: int):
    """An integer within [low, high]; a float with no fraction counts as one (50.0 is 50), as
    the schema's ``_whole_number`` before its strict int."""

    def check(value):
        kind = type(value)
        if kind is float and value.is_integer() and abs(value) <= _WHOLE_FLOAT_MAX:
            value, kind = int(value), int
        if kind is int and low <= value <= high:
            return value
        return _REFUSED

    return check


def _flag(value):
    return value if type(value) is bool else _REFUSED


def _or_null(check):
    """``check`` for a field whose schema type is ``... | None`` (an explicit null is its default)."""

    def checked(value):
        return None if value is None else check(value)

    return checked


_distance = _bounded(0.0, MAX_MAGNITUDE)
_weight = _bounded(0.0, 1.0)
_limb_length = _bounded(MIN_LIMB_LENGTH, MAX_MAGNITUDE)

# The options every compute request shares.
_COMMON = {
    "target": _vector3,
    "orientation": _or_null(_quaternion),
    "orientation_weight": _weight,
    "hint": _or_null(_vector3),
    "hint_weight": _weight,
    "limb_length": _or_null(_limb_length),
}
SOLVE_FIELDS = {
    **_COMMON,
    "refine": _flag,
    "tolerance": _or_null(_distance),
    "max_iterations": _or_null(_whole(0, MAX_ITERATIONS)),
    "previous": _or_null(_dofs),
}
CANDIDATES_FIELDS = {
    **_COMMON,
    "max_candidates": _whole(1, MAX_CANDIDATES),
    "max_distance": _or_null(_distance),
}
REFINE_FIELDS = {
    **_COMMON,
    "dofs": _dofs,
    "tolerance": _or_null(_distance),
    "max_iterations": _or_null(_whole(0, MAX_ITERATIONS)),
}


# --- the requests ------------------------------------------------------------------------------

class _Checked:
    """A hand-checked body: its fields as attributes, those it did not give at the schema's defaults.

    The defaults are class attributes and the given fields the instance's dict, so building
    one costs a dict assignment (``model_construct`` costs more than checking the body).
    """

    schema: type
    defaults: dict

    def __init__(self, values: dict) -> None:
        self.__dict__ = values

    def model_dump(self) -> dict:
        """Every field, as the schema's ``model_dump()`` has them (for the tests)."""
        return {**self.defaults, **self.__dict__}


def _with_defaults(schema):
    """Give a request class its schema and the schema's defaults (class attributes)."""

    def decorate(cls):
        cls.schema = schema
        cls.defaults = {name: info.default for name, info in schema.model_fields.items() if not info.is_required()}
        for name, default in cls.defaults.items():
            setattr(cls, name, default)
        return cls

    return decorate


@_with_defaults(SolveRequest)
class LaneSolve(_Checked):
    """A solve body with any of SolveRequest's options."""


@_with_defaults(CandidatesRequest)
class LaneCandidates(_Checked):
    """A candidates body."""


@_with_defaults(RefineRequest)
class LaneRefine(_Checked):
    """A refine body (a given posture refined onto the target)."""


def _checked(cls, fields: dict, required: tuple[str, ...], data):
    if type(data) is not dict:
        return None
    values = {}
    for key, value in data.items():
        check = fields.get(key)
        if check is None:  # an unknown field: the route names it
            return None
        value = check(value)
        if value is _REFUSED:
            return None
        values[key] = value
    for name in required:
        if name not in values:
            return None
    return cls(values)


def solve(data) -> LaneSolve | None:
    """``data`` (a parsed body) as a solve request, or None to leave it to the route."""
    return _checked(LaneSolve, SOLVE_FIELDS, ("target",), data)


def candidates(data) -> LaneCandidates | None:
    return _checked(LaneCandidates, CANDIDATES_FIELDS, ("target",), data)


def refine(data) -> LaneRefine | None:
    return _checked(LaneRefine, REFINE_FIELDS, ("target", "dofs"), data)
