"""Reading and validating request bodies (HTTP bodies and WebSocket messages alike).

The routes read their bodies themselves instead of letting FastAPI do it, for three reasons:
the size limit is enforced while reading (from the declared ``Content-Length`` before a byte
is read, and by counting for chunked bodies); a batch over the limit is refused before its
targets are validated; and every problem is reported in the service's own error shape.
The codec parses (it refuses NaN, Infinity and overflowing numbers outright), pydantic validates.
"""
from __future__ import annotations

import math
import re

from pydantic import BaseModel, ValidationError
from starlette.requests import Request

from . import codec
from .errors import ApiError, from_validation, invalid_json
from .schemas import MAX_MAGNITUDE, UNIT_NORM_TOLERANCE, SolveRequest

# Longest field name or value an error message repeats: past it, a name is cut (with "…"), so a
# 50,000-character unknown key does not come back in the answer.
MAX_ECHO = 100
# Messages of the schemas' own checks, which already say what the value is: the generic
# "(got an array of 4 items)" the error formatter appends is dropped after them.
_SELF_DESCRIBING = ("must be a unit quaternion", "must hold exactly 4 numbers")


async def read_body(request: Request, limit: int) -> bytes:
    declared = declared_length(request.scope)
    if declared is not None and declared > limit:
        raise _too_large(f"the body declares {declared} bytes", limit)
    # Straight from the ASGI receive channel: most bodies arrive in one message, and this
    # skips the async-generator machinery of Request.stream() on the hot path.
    receive, chunks, size = request.receive, [], 0
    while True:
        message = await receive()
        if message["type"] == "http.disconnect":
            raise ApiError(400, "client_disconnected", "the client went away before sending its whole body")
        chunk = message.get("body", b"")
        size += len(chunk)
        if size > limit:
            raise _too_large(f"the body exceeds {limit} bytes", limit)
        chunks.append(chunk)
        if not message.get("more_body", False):
            return chunks[0] if len(chunks) == 1 else b"".join(chunks)


def decode(raw: bytes | str, what: str = "the body"):
    if not raw or not raw.strip():
        raise ApiError(422, "invalid_json", f"{what} is empty; send a JSON object")
    try:
        return codec.loads(raw)
    except codec.JSONDecodeError as err:
        if _non_finite_at(raw, err.pos):
            raise _non_finite(what, _key_before(raw, err.pos)) from None
        raise invalid_json(err, what) from None


def _non_finite(what: str, field: str | None) -> ApiError:
    where = f" (in {field})" if field else ""
    message = f"{what} holds NaN or Infinity{where}, which are not JSON numbers; send finite numbers"
    fields = [{"field": field, "message": "must hold finite numbers (got NaN or Infinity)"}] if field else None
    return ApiError(422, "invalid_json", message, fields)


_KEY = re.compile(r'"((?:[^"\\]|\\.){1,100})"\s*:')


def _key_before(raw: bytes | str, pos: int) -> str | None:
    """The last object key before ``pos``: the field a NaN literal was sent in (the parse
    stopped there, so no parsed value can tell). Only on this error path."""
    window = raw[max(0, pos - 4096) : pos]
    if isinstance(window, bytes):
        window = window.decode("utf-8", "replace")
    keys = _KEY.findall(window)
    return keys[-1] if keys else None


def _non_finite_at(raw: bytes | str, pos: int) -> bool:
    """Whether the parse failed on a NaN / Infinity literal (a common mistake worth naming)."""
    window = raw[pos : pos + 9]
    if isinstance(window, bytes):
        window = window.decode("ascii", "replace")
    return window.lstrip("-+").startswith(("NaN", "nan", "Infinity", "inf"))


def validate(model: type[BaseModel], data, prefix: tuple = ()) -> BaseModel | PlainSolve:
    if model is SolveRequest:
        plain = _plain_solve(data)
        if plain is None:
            plain = _checked_solve(data)
        if plain is not None:
            return plain
    try:
        return model.model_validate(data)
    except ValidationError as err:
        raise _tidy(from_validation(err, prefix)) from None


def _tidy(err: ApiError) -> ApiError:
    """Cap long field names (unknown keys are the client's text) and drop redundant tails."""
    for problem in err.fields or ():
        field, message = problem["field"], problem["message"]
        short_field = field if len(field) <= MAX_ECHO else field[:MAX_ECHO] + "…"
        short_message = message
        if message.startswith(_SELF_DESCRIBING) and " (got " in message:
            short_message = message[: message.rindex(" (got ")]
        if (short_field, short_message) != (field, message):
            err.message = err.message.replace(f"{field}: {message}", f"{short_field}: {short_message}", 1)
            problem["field"], problem["message"] = short_field, short_message
    return err


class PlainSolve:
    """A checked ``{"target": [x, y, z]}``: SolveRequest's fields, the options at their defaults.

    A slotted object rather than ``SolveRequest.model_construct``, which costs more than the
    rest of the request's handling on this path.
    """

    __slots__ = ("target",)
    refine = False
    tolerance = None
    max_iterations = None
    previous = None
    orientation = None
    orientation_weight = 1.0
    hint = None
    hint_weight = 1.0
    limb_length = None
    limits = "soft"

    def __init__(self, target: list[float]) -> None:
        self.target = target

    def model_dump(self) -> dict:
        return {**_SOLVE_DEFAULTS, "target": self.target}


_SOLVE_DEFAULTS = {name: getattr(PlainSolve, name) for name in SolveRequest.model_fields if name != "target"}


def _plain_solve(data) -> PlainSolve | None:
    """The most frequent request, ``{"target": [x, y, z]}``, checked by hand (what the schema
    would accept, and nothing else); ``None`` sends anything else through pydantic.

    It is every frame of a streaming rig: skipping the general validator here is a measurable
    share of a WebSocket round trip.
    """
    if type(data) is not dict or len(data) != 1:
        return None
    return plain_solve(data.get("target"))


def plain_solve(target) -> PlainSolve | None:
    """``{"target": target}`` checked by hand: the PlainSolve, or ``None`` when ``target`` is
    not a list of 3 finite JSON numbers within MAX_MAGNITUDE (pydantic then words the error).
    Also what the stream's plain frames are checked with (see ``stream_protocol.py``)."""
    if type(target) is list and len(target) == 3:
        x, y, z = target
        # Three floats, the parser's usual output: the bounds compare also refuses NaN and
        # infinities, and the parsed list is the target (no other code holds it).
        if (type(x) is float and type(y) is float and type(z) is float and -MAX_MAGNITUDE <= x <= MAX_MAGNITUDE
                and -MAX_MAGNITUDE <= y <= MAX_MAGNITUDE and -MAX_MAGNITUDE <= z <= MAX_MAGNITUDE):
            return PlainSolve(target)
    values = _numbers(target, 3)
    return None if values is None else PlainSolve(values)


class CheckedSolve(PlainSolve):
    """A hand-checked solve with some of ``orientation``, ``hint`` and ``refine`` besides its
    target (a tracked or 6-DOF frame); the other options at their defaults."""

    __slots__ = ("orientation", "hint", "refine")

    def __init__(self, target: list[float], orientation=None, hint=None, refine: bool = False) -> None:
        super().__init__(target)
        self.orientation, self.hint, self.refine = orientation, hint, refine

    def model_dump(self) -> dict:
        return {**super().model_dump(), "orientation": self.orientation, "hint": self.hint, "refine": self.refine}


_CHECKED_FIELDS = frozenset(("target", "orientation", "hint", "refine"))


def _checked_solve(data) -> CheckedSolve | None:
    """A solve with a target and any of ``orientation``, ``hint`` and ``refine``, checked by
    hand as the schema would (numbers finite and within MAX_MAGNITUDE, a unit quaternion of 4
    numbers, a hint of 3, a true boolean); ``None`` for anything else, a null included, so that
    pydantic validates it and words its errors as ever."""
    if type(data) is not dict or not data.keys() <= _CHECKED_FIELDS:
        return None
    target = _numbers(data.get("target"), 3)
    if target is None:
        return None
    orientation = hint = None
    if "orientation" in data:
        orientation = _numbers(data["orientation"], 4)
        if orientation is None or abs(math.sqrt(sum(v * v for v in orientation)) - 1.0) > UNIT_NORM_TOLERANCE:
            return None
    if "hint" in data:
        hint = _numbers(data["hint"], 3)
        if hint is None:
            return None
    refine = data.get("refine", False)
    if type(refine) is not bool:
        return None
    return CheckedSolve(target, orientation, hint, refine)


def _numbers(values, count: int) -> list[float] | None:
    """``values`` as floats if they are a list of ``count`` finite JSON numbers within bounds."""
    if type(values) is not list or len(values) != count:
        return None
    for v in values:
        if type(v) is not float and type(v) is not int or abs(v) > MAX_MAGNITUDE or not math.isfinite(v):
            return None
    return [float(v) for v in values]


def check_batch_size(data, limit: int, field: str = "targets") -> None:
    """413 for an over-long batch, before validating any of its items."""
    items = data.get(field) if isinstance(data, dict) else data
    if isinstance(items, list) and len(items) > limit:
        parts = -(-len(items) // limit)
        unit = "messages" if field == "message" else "requests"
        raise ApiError(413, "batch_too_large",
                       f"{field}: {len(items)} items exceed the batch limit of {limit} (the server's IIK_BATCH_LIMIT): "
                       f"split them into {parts} {unit} of at most {limit} items each")


def declared_length(scope) -> int | None:
    """The request's Content-Length, or None (absent, chunked or not a number)."""
    # Read straight from the ASGI headers: cheaper than building a Headers object per request.
    for name, value in scope["headers"]:
        if name == b"content-length":
            try:
                return int(value)
            except ValueError:
                return None
    return None


def _too_large(what: str, limit: int) -> ApiError:
    return ApiError(413, "body_too_large", f"{what}; the request body limit is {limit} bytes")
