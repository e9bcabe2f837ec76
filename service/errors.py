"""Errors as the API reports them: ``{"error": {"code", "message", "fields"?}}``.

The same error object is the ``error`` member of a WebSocket answer. Messages name the field
and, when it is short and finite, the offending value; a long string, a big array or a
non-finite number is described (``"a string of 5000 characters"``, ``"NaN"``), never echoed.
"""
from __future__ import annotations

import math

from pydantic import ValidationError

from . import codec

MAX_FIELDS_REPORTED = 5


class ApiError(Exception):
    """A request the service refuses; ``status`` is its HTTP status."""

    def __init__(self, status: int, code: str, message: str, fields: list[dict] | None = None,
                 headers: dict[str, str] | None = None) -> None:
        super().__init__(message)
        self.status = status
        self.code = code
        self.message = message
        self.fields = fields
        self.headers = headers  # HTTP only (e.g. Allow on a 405)

    def detail(self) -> dict:
        out = {"code": self.code, "message": self.message}
        if self.fields:
            out["fields"] = self.fields
        return out

    def body(self) -> bytes:
        return codec.dumps({"error": self.detail()})


def unknown_model(model_id: str, known: list[str]) -> ApiError:
    listing = ", ".join(known) if known else "none"
    return ApiError(404, "unknown_model", f"no model {_short(model_id)} is loaded (available: {listing})")


def invalid_json(err: codec.JSONDecodeError, what: str = "the body") -> ApiError:
    return ApiError(422, "invalid_json", f"{what} is not valid JSON: {codec.decode_problem(err)}")


def from_validation(err: ValidationError, prefix: tuple = ()) -> ApiError:
    """One 422 naming every problem pydantic found (the first few in the message)."""
    problems = err.errors(include_url=False)
    fields = [{"field": field_path(prefix + tuple(p["loc"])), "message": _problem(p)} for p in problems]
    shown = "; ".join(f"{f['field']}: {f['message']}" for f in fields[:MAX_FIELDS_REPORTED])
    more = len(fields) - MAX_FIELDS_REPORTED
    if more > 0:
        shown += f"; and {more} more problem{'s' if more > 1 else ''}"
    return ApiError(422, "invalid_request", shown, fields[:MAX_FIELDS_REPORTED])


def field_path(loc: tuple) -> str:
    """``("targets", 3, 1)`` → ``"targets[3][1]"``; the body itself is ``"body"``."""
    out = ""
    for part in loc:
        out += f"[{part}]" if isinstance(part, int) else (f".{part}" if out else str(part))
    return out or "body"


_KINDS = {
    "float_type": "a number", "int_type": "an integer", "int_from_float": "an integer",
    "bool_type": "true or false", "list_type": "an array", "model_type": "an object",
    "dict_type": "an object", "string_type": "a string",
}


_BOUNDS = {
    "greater_than_equal": ("at least", "ge"), "less_than_equal": ("at most", "le"),
    "greater_than": ("greater than", "gt"), "less_than": ("less than", "lt"),
}


def _problem(problem: dict) -> str:
    kind, ctx, value = problem["type"], problem.get("ctx") or {}, problem.get("input")
    if kind == "missing":
        return "is required"
    if kind == "extra_forbidden":
        return "is not a known field"
    if kind == "finite_number":
        return f"must be a finite number (got {describe(value)})"
    if kind in _KINDS:
        return f"must be {_KINDS[kind]}, got {describe(value)}"
    if kind in ("too_short", "too_long"):
        return _length_problem(ctx)
    if kind in _BOUNDS:
        word, key = _BOUNDS[kind]
        bound = ctx.get(key)
        return f"must be {word} {bound:g}, got {describe(value)}" if isinstance(bound, (int, float)) else (
            f"{_lower_first(problem['msg'])}, got {describe(value)}")
    return f"{_lower_first(problem['msg'])} (got {describe(value)})"


def _length_problem(ctx: dict) -> str:
    low, high, actual = ctx.get("min_length"), ctx.get("max_length"), ctx.get("actual_length")
    if low == 3 or high == 3:  # the only fixed-length arrays are 3-vectors
        return f"must hold exactly 3 numbers, got {actual}"
    bound = f"at least {low}" if low is not None else f"at most {high}"
    return f"must hold {bound} items, got {actual}"


def describe(value) -> str:
    """A short, safe description of a request value for an error message."""
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float) and not math.isfinite(value):
        return "NaN" if math.isnan(value) else ("infinity" if value > 0 else "-infinity")
    if isinstance(value, (int, float)):
        text = repr(value)
        return text if len(text) <= 32 else "a very long number"
    if isinstance(value, str):
        return codec.dumps(value).decode() if len(value) <= 32 else f"a string of {len(value)} characters"
    if isinstance(value, (list, tuple)):
        return f"an array of {len(value)} item{'' if len(value) == 1 else 's'}"
    if isinstance(value, dict):
        return "an object"
    return type(value).__name__


def _short(text: str, limit: int = 64) -> str:
    return repr(text) if len(text) <= limit else f"{text[:limit]!r}…"


def _lower_first(text: str) -> str:
    text = text.replace("Input should be", "should be")
    return text[:1].lower() + text[1:]
