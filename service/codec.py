"""JSON in and out of the service, with orjson.

orjson encodes the answers: a batch of 1,000 solutions is about 46,000 floats, and the standard
library's float formatting alone takes ~55 ms for it on the reference machine, orjson ~3 ms.
It also parses strictly: ``NaN``, ``Infinity`` and numbers that overflow to infinity (``1e400``)
are syntax errors rather than silently becoming non-finite floats. Fragments let fixed parts of
an answer (a neuron's posture) be encoded once and spliced in.
"""
from __future__ import annotations

import orjson

JSONDecodeError = orjson.JSONDecodeError


def dumps(value) -> bytes:
    # OPT_SERIALIZE_NUMPY: a stray numpy scalar or array in an answer encodes instead of failing.
    return orjson.dumps(value, option=orjson.OPT_SERIALIZE_NUMPY)


def loads(data: bytes | str):
    return orjson.loads(data)


def fragment(value) -> orjson.Fragment:
    """``value`` encoded now, to be embedded as it is by later :func:`dumps` calls."""
    return orjson.Fragment(dumps(value))


def decode_problem(err: JSONDecodeError) -> str:
    """The parser's message on one short line."""
    text = str(err.args[0]) if err.args else str(err)
    return text.splitlines()[0][:200] if text else "invalid JSON"
