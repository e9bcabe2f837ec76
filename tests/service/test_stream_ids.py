"""WebSocket ids are echoed exactly, integers of any size included, against the server under test.

A JSON parser that reads integers into 64 bits rounds one outside them to the nearest float
(-2⁶³-1 came back as -9.223372036854776e+18): the answer's id must be the very integer sent,
in a single request, in an array, nested in an id, and in an error answer. The answers are
read with the standard library's parser, which keeps integers whole, and the id's digits are
looked for in the answer's text.
"""
from __future__ import annotations

import json

import pytest
from websockets.sync.client import connect

LEG = "cmu/right_leg"
TARGET = "[1.5, -14.0, 2.0]"
# Integers at and past the edges of what 64-bit parsers keep exact.
EDGES = [2**63 - 1, 2**63, 2**64 - 1, 2**64, -(2**63), -(2**63) - 1, 10**30, -(10**40)]


@pytest.fixture
def ws(server):
    with connect(server.ws_url, max_size=None, compression=None, open_timeout=30) as socket:
        yield socket


def exchange(ws, text: str):
    ws.send(text)
    answer = ws.recv(timeout=60)
    return json.loads(answer), answer


def request(id_text: str, op: str = '"solve"') -> str:
    return f'{{"id": {id_text}, "op": {op}, "model": "{LEG}", "target": {TARGET}}}'


@pytest.mark.parametrize("value", EDGES)
def test_an_integer_id_of_any_size_is_echoed_exactly(ws, value):
    answer, text = exchange(ws, request(str(value)))
    assert answer["id"] == value and type(answer["id"]) is int
    assert f'"id":{value},' in text
    assert "result" in answer


def test_the_ids_of_an_array_are_echoed_exactly(ws):
    ids = [-(2**63) - 1, 7, 2**64, "frame", 3.5]
    message = "[" + ", ".join(request(json.dumps(i)) for i in ids) + "]"
    answers, _ = exchange(ws, message)
    assert [a["id"] for a in answers] == ids
    assert all("result" in a for a in answers)


def test_an_integer_nested_in_an_id_is_echoed_exactly(ws):
    nested = [-(2**63) - 1, {"frame": 10**25, "limb": "left"}, 1.25]
    answer, _ = exchange(ws, request(json.dumps(nested)))
    assert answer["id"] == nested and "result" in answer


def test_an_error_answer_echoes_its_id_exactly(ws):
    answer, _ = exchange(ws, request(str(-(2**63) - 1), op='"fly"'))
    assert answer["id"] == -(2**63) - 1
    assert answer["error"]["code"] == "unknown_op"


@pytest.mark.parametrize("id_text, expected", [("1e19", 1e19), ("-9.5e18", -9.5e18), ("0.1", 0.1)])
def test_a_float_id_is_echoed_as_the_same_number(ws, id_text, expected):
    answer, _ = exchange(ws, request(id_text))
    assert answer["id"] == expected and type(answer["id"]) is float


def test_a_big_id_beside_a_bad_item_in_an_array(ws):
    message = "[" + ", ".join([request(str(2**70)), '"not a request"', request(str(-(2**65)))]) + "]"
    answers, _ = exchange(ws, message)
    assert [a["id"] for a in answers] == [2**70, None, -(2**65)]
    assert "result" in answers[0] and "error" in answers[1] and "result" in answers[2]
