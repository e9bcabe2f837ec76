"""JSON in and out of the service, with orjson.

orjson encodes the answers: a batch of 1,000 solutions is about 46,000 floats, and the standard
library's float formatting alone takes ~55 ms for it on the reference machine, orjson ~3 ms.
It also parses strictly: ``NaN``, ``Infinity`` and numbers that overflow to infinity (``1e400``)
are syntax errors rather than silently becoming non-finite floats. Fragments let fixed parts of
an answer (a neuron's posture) be encoded once and spliced in.

A batch answer (``{"solutions": [...]}``) of more than ``PIECE`` solutions is encoded a piece
at a time. orjson holds the interpreter for the whole of one call, and a heavy-work thread
encoding the largest refined batch the budget allows (10,000 solutions, 14 MB) in one call
held it for 60-70 ms: every frame-rate client waited that long. In pieces of ``PIECE`` the
event loop gets the interpreter back between them (within the 1 ms switch interval the
service sets); the bytes are the same.
"""
from __future__ import annotations

import orjson

JSONDecodeError = orjson.JSONDecodeError


# OPT_SERIALIZE_NUMPY: a stray numpy scalar or array in an answer encodes instead of failing.
_OPTIONS = orjson.OPT_SERIALIZE_NUMPY
PIECE = 128  # solutions a call: ~0.2 MB of JSON, ~0.5 ms


def dumps(value) -> bytes:
    if type(value) is dict and len(value) == 1:  # a batch answer? (one compare on the hot path's dicts)
        solutions = value.get("solutions")
        if type(solutions) is list and len(solutions) > PIECE:
            return _in_pieces(solutions)
    return orjson.dumps(value, option=_OPTIONS)


def _in_pieces(solutions: list) -> bytes:
    """``{"solutions": [...]}`` encoded ``PIECE`` solutions a call; one copy joins them."""
    parts = [orjson.dumps(solutions[i:i + PIECE], option=_OPTIONS)[1:-1] for i in range(0, len(solutions), PIECE)]
    parts[0] = b'{"solutions":[' + parts[0]
    parts[-1] += b"]}"
    return b",".join(parts)


def loads(data: bytes | str):
    return orjson.loads(data)


def fragment(value) -> orjson.Fragment:
    """``value`` encoded now, to be embedded as it is by later :func:`dumps` calls."""
    return orjson.Fragment(dumps(value))


def decode_problem(err: JSONDecodeError) -> str:
    """The parser's message on one short line."""
    text = str(err.args[0]) if err.args else str(err)
    return text.splitlines()[0][:200] if text else "invalid JSON"
