"""JSON in and out of the service.

orjson encodes the answers: a batch of 1,000 solutions is about 46,000 floats, and the standard
library's float formatting alone takes ~55 ms for it on the reference machine, orjson ~3 ms.
It also parses strictly: ``NaN``, ``Infinity`` and numbers that overflow to infinity (``1e400``)
are syntax errors rather than silently becoming non-finite floats.

Without orjson the standard library is used with the same strictness (and a warning at
start-up): everything works, large answers are just slower to encode.
"""
from __future__ import annotations

import json
import math

try:
    import orjson
except ImportError:  # pragma: no cover - exercised only where orjson is missing
    orjson = None

FAST = orjson is not None

if FAST:
    JSONDecodeError = orjson.JSONDecodeError

    def dumps(value) -> bytes:
        # OPT_SERIALIZE_NUMPY: a stray numpy scalar or array in an answer encodes instead of failing.
        return orjson.dumps(value, option=orjson.OPT_SERIALIZE_NUMPY)

    def loads(data: bytes | str):
        return orjson.loads(data)

else:
    JSONDecodeError = json.JSONDecodeError

    def dumps(value) -> bytes:
        return json.dumps(value, separators=(",", ":"), allow_nan=False, default=_plain).encode()

    def loads(data: bytes | str):
        if isinstance(data, (bytes, bytearray)):
            try:
                data = bytes(data).decode("utf-8")
            except UnicodeDecodeError as err:
                raise JSONDecodeError(f"str is not valid UTF-8: {err.reason}", "", err.start) from None
        try:
            return json.loads(data, parse_constant=_refuse_constant(data), parse_float=_finite_float(data))
        except RecursionError:
            raise JSONDecodeError("nesting too deep", data, 0) from None


def _refuse_constant(doc: str):
    def refuse(name: str):
        raise JSONDecodeError(f"{name} is not a JSON number", doc, max(doc.find(name), 0))

    return refuse


def _finite_float(doc: str):
    def parse(text: str) -> float:
        value = float(text)
        if not math.isfinite(value):
            raise JSONDecodeError("number is infinity when parsed as double", doc, max(doc.find(text), 0))
        return value

    return parse


def _plain(value):
    """numpy scalars and arrays for the standard-library encoder."""
    if hasattr(value, "tolist"):
        return value.tolist()
    raise TypeError(f"{type(value).__name__} is not JSON serializable")


def decode_problem(err: JSONDecodeError) -> str:
    """The parser's message on one short line."""
    text = str(err.args[0]) if err.args else str(err)
    return text.splitlines()[0][:200] if text else "invalid JSON"
