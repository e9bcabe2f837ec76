"""Every bad input is answered, with a short error, and the connection kept.

The abuse corpus of the black-box attack, against the server under test: WebSocket messages
whose op is not a string or whose id cannot be echoed, huge unknown field names, a message
over the limit in bytes but not in characters, and the OpenAPI's integers written as 4.0.
"""
from __future__ import annotations

import json

import pytest
from websockets.sync.client import connect

from service.settings import Settings

LEG = "cmu/right_leg"
TARGET = [1.5, -14.0, 2.0]
DEFAULTS = Settings(models_dir=".")
MAX_ERROR_BYTES = 4096


@pytest.fixture
def ws(server):
    with connect(server.ws_url, max_size=None, compression=None, open_timeout=30) as socket:
        yield socket
        # Whatever the test sent, the connection still answers.
        socket.send(json.dumps({"id": "last", "op": "solve", "model": LEG, "target": TARGET}))
        assert "result" in json.loads(socket.recv(timeout=30))


def exchange(ws, message) -> tuple[dict | list, int]:
    ws.send(message if isinstance(message, str) else json.dumps(message))
    text = ws.recv(timeout=60)
    return json.loads(text), len(text.encode())


def nested(depth: int) -> str:
    """JSON text of a 0 inside ``depth`` arrays (built as text: encoders have depth limits too)."""
    return "[" * depth + "0" + "]" * depth


def request(request_id: str, op: str = '"solve"') -> str:
    return f'{{"id": {request_id}, "op": {op}, "model": "{LEG}", "target": [1.5, -14.0, 2.0]}}'


@pytest.mark.parametrize("op", [["solve"], {"solve": 1}, 7, None, True])
def test_an_op_that_is_not_a_string_is_answered(ws, op):
    answer, _ = exchange(ws, {"id": 3, "op": op, "model": LEG, "target": TARGET})
    assert answer["id"] == 3 and answer["error"]["code"] == "unknown_op"


@pytest.mark.parametrize("depth", [253, 254, 300, 1000])
def test_a_deeply_nested_id_is_answered_with_a_null_id(ws, depth):
    answer, size = exchange(ws, request(nested(depth)))
    assert answer["id"] is None
    assert answer["error"]["code"] == "invalid_request" and "id" in answer["error"]["message"]
    assert size < MAX_ERROR_BYTES


def test_a_moderately_nested_id_is_echoed(ws):
    answer, _ = exchange(ws, request(nested(50)))
    assert answer["id"] == json.loads(nested(50)) and "result" in answer


def test_bad_ids_in_an_array_keep_the_valid_answers(ws):
    message = "[" + ", ".join([
        request("1"), request(nested(400)), request("3", '["solve"]'), request('"' + "x" * 5000 + '"'), request("5"),
    ]) + "]"
    answers, _ = exchange(ws, message)
    assert [a["id"] for a in answers] == [1, None, 3, None, 5]
    assert "result" in answers[0] and "result" in answers[4]
    assert [a["error"]["code"] for a in answers[1:4]] == ["invalid_request", "unknown_op", "invalid_request"]


@pytest.mark.parametrize("size", [1_000_000, 7_000_000])
def test_a_huge_unknown_key_is_not_echoed_over_http(http, size):
    body = '{"target": [1.5, -14.0, 2.0], "' + "k" * size + '": 1}'
    response = http.post(f"/v1/models/{LEG}/solve", content=body, headers={"Content-Type": "application/json"})
    assert response.status_code == 422
    assert len(response.content) < MAX_ERROR_BYTES
    assert "is not a known field" in response.json()["error"]["message"]


def test_a_huge_unknown_key_is_not_echoed_on_the_stream(ws):
    message = '{"id": 1, "op": "solve", "model": "cmu/right_leg", "target": [1, 2, 3], "' + "k" * 900_000 + '": 1}'
    answer, size = exchange(ws, message)
    assert answer["error"]["code"] == "invalid_request" and size < MAX_ERROR_BYTES


def test_the_message_limit_counts_bytes(ws):
    # Fewer characters than the limit, more bytes (3 bytes per character in UTF-8).
    chars = DEFAULTS.ws_max_message_bytes // 2
    message = json.dumps({"id": 1, "op": "solve", "model": LEG, "target": TARGET, "note": "€" * chars},
                         ensure_ascii=False)
    assert len(message) < DEFAULTS.ws_max_message_bytes < len(message.encode())
    answer, size = exchange(ws, message)
    assert answer["error"]["code"] == "message_too_large" and "bytes" in answer["error"]["message"]
    assert size < MAX_ERROR_BYTES


@pytest.mark.parametrize("path, field, value", [
    ("candidates", "max_candidates", 4.0),
    ("solve", "max_iterations", 50.0),
    ("refine", "max_iterations", 0.0),
])
def test_integers_written_with_a_decimal_point_are_integers(http, path, field, value):
    body = {"target": TARGET, field: value}
    if path == "refine":
        body["dofs"] = [0.0] * 9
    if path == "solve":
        body["refine"] = True
    response = http.post(f"/v1/models/{LEG}/{path}", json=body)
    assert response.status_code == 200, response.text
    if path == "candidates":
        assert 1 <= len(response.json()["candidates"]) <= 4


@pytest.mark.parametrize("value", [4.5, True, "4", 1e300])
def test_other_non_integers_are_still_refused(http, value):
    response = http.post(f"/v1/models/{LEG}/candidates", json={"target": TARGET, "max_candidates": value})
    assert response.status_code == 422
    assert response.json()["error"]["fields"][0]["field"] == "max_candidates"


def test_the_openapi_gives_each_models_posture_its_length(http):
    spec = http.get("/openapi.json").json()
    models = {m["id"]: m["dof"] for m in http.get("/v1/models").json()["models"]}
    for model_id, dof in models.items():
        for route, field in (("refine", "dofs"), ("solve", "previous"), ("solve/batch", "previous")):
            body = spec["paths"][f"/v1/models/{model_id}/{route}"]["post"]["requestBody"]
            schema = body["content"]["application/json"]["schema"]["properties"][field]
            arrays = [form for form in schema.get("anyOf", [schema]) if form.get("type") == "array"]
            assert arrays and all(a["minItems"] == a["maxItems"] == dof for a in arrays), (model_id, route)
    generic = spec["paths"]["/v1/models/{skeleton}/{limb}/refine"]["post"]["requestBody"]
    dofs = generic["content"]["application/json"]["schema"]["properties"]["dofs"]
    assert (dofs["minItems"], dofs["maxItems"]) == (min(models.values()), max(models.values()))


def test_a_per_model_route_answers_what_its_schema_promises(http):
    spec = http.get("/openapi.json").json()
    operation = spec["paths"][f"/v1/models/{LEG}/refine"]["post"]
    example = operation["requestBody"]["content"]["application/json"]["schema"]["examples"][0]
    assert http.post(f"/v1/models/{LEG}/refine", json=example).status_code == 200
