"""Every refusal: status, a JSON error body naming the problem, no echo of huge or non-finite input,
and never a 5xx — the server goes on answering after each."""
from __future__ import annotations

import json
import socket
from urllib.parse import urlsplit

import pytest

from service.settings import Settings

DEFAULTS = Settings(models_dir=".")  # the tests hold for a server started with default settings
BATCH_LIMIT = DEFAULTS.batch_limit
MAX_BODY_BYTES = DEFAULTS.max_body_bytes

LEG = "cmu/right_leg"
ROUTES = ("solve", "solve/batch", "candidates", "refine")
GOOD = {
    "solve": {"target": [1.5, -14.0, 2.0]},
    "solve/batch": {"targets": [[1.5, -14.0, 2.0]]},
    "candidates": {"target": [1.5, -14.0, 2.0]},
    "refine": {"target": [1.5, -14.0, 2.0], "dofs": [0.0] * 9},
}


def post_raw(http, route: str, content: bytes | str, model: str = LEG):
    return http.post(f"/v1/models/{model}/{route}", content=content, headers={"content-type": "application/json"})


def error_of(response, status: int) -> dict:
    assert response.status_code == status, f"{response.status_code}: {response.text[:500]}"
    assert response.headers["content-type"].startswith("application/json")
    body = response.json()
    assert set(body) == {"error"} and body["error"]["code"] and body["error"]["message"]
    return body["error"]


@pytest.fixture(autouse=True)
def server_still_serves(http):
    yield
    assert http.get("/healthz").status_code == 200


# --- 422: what JSON cannot express, or what the schema refuses --------------------------------

@pytest.mark.parametrize("route", ["solve", "candidates", "refine"])
@pytest.mark.parametrize("literal", ["NaN", "Infinity", "-Infinity", "nan"])
def test_non_finite_literals_are_refused(http, route, literal):
    body = json.dumps(GOOD[route]).replace("1.5", literal, 1)
    error = error_of(post_raw(http, route, body), 422)
    assert "NaN or Infinity" in error["message"]


def test_numbers_that_overflow_to_infinity_are_refused(http):
    error = error_of(post_raw(http, "solve", '{"target": [1e400, 0, 0]}'), 422)
    assert "infinity" in error["message"]


def test_non_finite_in_a_batch_is_refused(http):
    targets = ",".join(["[1, 2, 3]"] * 50 + ["[1, -Infinity, 3]"])
    error_of(post_raw(http, "solve/batch", '{"targets": [' + targets + "]}"), 422)


@pytest.mark.parametrize("target, field, words", [
    ([1.0, 2.0], "target", "exactly 3 numbers, got 2"),
    ([1.0, 2.0, 3.0, 4.0], "target", "exactly 3 numbers, got 4"),
    ([], "target", "exactly 3 numbers, got 0"),
    ([1.0, "2", 3.0], "target[1]", 'must be a number, got "2"'),
    ([1.0, True, 3.0], "target[1]", "must be a number, got true"),
    ([1.0, None, 3.0], "target[1]", "must be a number, got null"),
    ([1.0, [2.0], 3.0], "target[1]", "must be a number"),
    ("1,2,3", "target", "must be an array"),
    ([1.0, 2e9, 3.0], "target[1]", "at most 1e+09"),
])
def test_bad_targets_name_the_field(http, target, field, words):
    error = error_of(http.post(f"/v1/models/{LEG}/solve", json={"target": target}), 422)
    assert error["code"] == "invalid_request"
    assert any(f["field"] == field and words in f["message"] for f in error["fields"]), error
    assert field in error["message"]


@pytest.mark.parametrize("body, field", [
    ({}, "target"),
    ({"target": [1, 2, 3], "refin": True}, "refin"),
    ({"target": [1, 2, 3], "refine": "yes"}, "refine"),
    ({"target": [1, 2, 3], "refine": 1}, "refine"),
    ({"target": [1, 2, 3], "tolerance": -1}, "tolerance"),
    ({"target": [1, 2, 3], "max_iterations": -1}, "max_iterations"),
    ({"target": [1, 2, 3], "max_iterations": 2.5}, "max_iterations"),
    ({"target": [1, 2, 3], "max_iterations": 10_000_000}, "max_iterations"),
])
def test_bad_solve_fields(http, body, field):
    error = error_of(http.post(f"/v1/models/{LEG}/solve", json=body), 422)
    assert field in [f["field"] for f in error["fields"]]


@pytest.mark.parametrize("body, field", [
    ({"target": [1, 2, 3], "max_candidates": 0}, "max_candidates"),
    ({"target": [1, 2, 3], "max_candidates": 65}, "max_candidates"),
    ({"target": [1, 2, 3], "max_distance": -0.5}, "max_distance"),
    ({"target": [1, 2, 3], "max_distance": 1e300}, "max_distance"),
])
def test_bad_candidates_fields(http, body, field):
    error = error_of(http.post(f"/v1/models/{LEG}/candidates", json=body), 422)
    assert field in [f["field"] for f in error["fields"]]


@pytest.mark.parametrize("dofs, words", [([0.0] * 8, "must hold 9 numbers, got 8"), ([0.0] * 10, "got 10"), ([], "got 0")])
def test_refine_dofs_must_match_the_model(http, dofs, words):
    error = error_of(http.post(f"/v1/models/{LEG}/refine", json={"target": [1, 2, 3], "dofs": dofs}), 422)
    assert error["fields"][0]["field"] == "dofs" and words in error["fields"][0]["message"]


def test_refine_dofs_must_be_finite(http):
    body = '{"target": [1, 2, 3], "dofs": [0, 0, 0, 0, NaN, 0, 0, 0, 0]}'
    error_of(post_raw(http, "refine", body), 422)


def test_batch_item_errors_name_the_index(http):
    error = error_of(http.post(f"/v1/models/{LEG}/solve/batch", json={"targets": [[1, 2, 3], [1, 2], [1, 2, 3]]}), 422)
    assert error["fields"][0]["field"] == "targets[1]"


def test_many_problems_are_summarised(http):
    error = error_of(http.post(f"/v1/models/{LEG}/solve/batch", json={"targets": [[1, 2]] * 500}), 422)
    assert len(error["fields"]) <= 5 and "and 495 more problems" in error["message"]


@pytest.mark.parametrize("route", ROUTES)
@pytest.mark.parametrize("content", [b"", b"   ", b"{", b'{"target": [1, 2, 3]', b"not json", b"\xff\xfe\x00",
                                     b"[1, 2, 3]", b'"target"', b"null", b"42"])
def test_malformed_bodies(http, route, content):
    error = error_of(post_raw(http, route, content), 422)
    assert error["code"] in ("invalid_json", "invalid_request")


def test_huge_and_non_finite_inputs_are_not_echoed(http):
    long_text = "x" * 50_000
    response = http.post(f"/v1/models/{LEG}/solve", json={"target": [long_text, 1, 2], "tolerance": long_text})
    error = error_of(response, 422)
    assert long_text[:100] not in response.text and len(response.content) < 2_000
    assert "a string of 50000 characters" in error["message"]
    response = http.post(f"/v1/models/{LEG}/solve", json={"target": [[0.5] * 100_000, 1, 2]})
    assert len(error_of(response, 422)["message"]) < 500 and len(response.content) < 2_000


# --- 404 -----------------------------------------------------------------------------------

@pytest.mark.parametrize("route", ROUTES)
@pytest.mark.parametrize("model", ["cmu/no_such_limb", "nobody/right_leg", "CMU/Right_Leg"])
def test_unknown_model(http, route, model):
    error = error_of(http.post(f"/v1/models/{model}/{route}", json=GOOD[route]), 404)
    assert error["code"] == "unknown_model" and model in error["message"] and LEG in error["message"]


def test_unknown_model_detail(http):
    assert error_of(http.get("/v1/models/cmu/nothing"), 404)["code"] == "unknown_model"


def test_unknown_model_wins_over_a_bad_body(http):
    error_of(post_raw(http, "solve", b"{", model="cmu/nothing"), 404)


def test_unknown_route_and_method_are_json(http):
    assert error_of(http.get("/v2/whatever"), 404)["code"] == "not_found"
    assert error_of(http.delete("/v1/models"), 405)["code"] == "method_not_allowed"
    assert error_of(http.get(f"/v1/models/{LEG}/solve"), 405)["code"] == "method_not_allowed"


# --- 413 -----------------------------------------------------------------------------------

def test_batch_over_the_limit(http):
    targets = [[1.0, -14.0, 2.0]] * (BATCH_LIMIT + 1)
    error = error_of(http.post(f"/v1/models/{LEG}/solve/batch", json={"targets": targets}), 413)
    assert error["code"] == "batch_too_large" and str(BATCH_LIMIT) in error["message"]
    # What to do about it: the setting that sets the limit, and the split that fits under it.
    assert "IIK_BATCH_LIMIT" in error["message"] and f"split them into 2 requests of at most {BATCH_LIMIT}" in \
        error["message"], error["message"]


def test_batch_over_the_limit_is_refused_before_its_items_are_validated(http):
    # Invalid items too: the size is what is reported.
    error = error_of(http.post(f"/v1/models/{LEG}/solve/batch", json={"targets": [["x"]] * (BATCH_LIMIT + 1)}), 413)
    assert error["code"] == "batch_too_large"


def raw_exchange(url: str, head: bytes, body: bytes = b"") -> bytes:
    """Send bytes on a fresh connection and read the whole answer (the server closes after a 413)."""
    parts = urlsplit(url)
    with socket.create_connection((parts.hostname, parts.port), timeout=30) as sock:
        sock.sendall(head + body)
        chunks = []
        while chunk := sock.recv(65536):
            chunks.append(chunk)
    return b"".join(chunks)


def test_declared_oversize_body_is_refused_before_it_is_sent(server):
    head = (f"POST /v1/models/{LEG}/solve/batch HTTP/1.1\r\nHost: test\r\nContent-Type: application/json\r\n"
            f"Content-Length: {MAX_BODY_BYTES + 1}\r\n\r\n").encode()
    # No body byte is sent: the answer can only come from the declared length.
    answer = raw_exchange(server.url, head)
    status_line, _, rest = answer.partition(b"\r\n")
    assert b" 413 " in status_line, answer[:300]
    body = json.loads(rest.split(b"\r\n\r\n", 1)[1])
    assert body["error"]["code"] == "body_too_large" and str(MAX_BODY_BYTES) in body["error"]["message"]


def test_oversize_chunked_body_is_refused_while_reading(http):
    chunk = b" " * 65536

    def body():
        yield b'{"targets": ['
        for _ in range(MAX_BODY_BYTES // len(chunk) + 1):
            yield chunk

    response = http.post(f"/v1/models/{LEG}/solve/batch", content=body(), headers={"content-type": "application/json"})
    assert "content-length" not in response.request.headers  # it really was chunked
    assert error_of(response, 413)["code"] == "body_too_large"


def test_body_just_under_the_limit_is_read(http):
    padding = " " * (MAX_BODY_BYTES - 100)
    response = post_raw(http, "solve", '{"target": [1.5, -14.0, 2.0]}' + padding)
    assert response.status_code == 200


# --- robustness: nothing yields a 5xx --------------------------------------------------------

def fuzz_bodies():
    values = [None, True, 0, -1, 1e308, -1e-308, 2**70, "", "a" * 300, [], {}, [1, 2, 3], [[1, 2, 3]],
              [1.5, -14, 2], {"x": 1}, 1e9, -1e9]
    keys = ["target", "targets", "dofs", "refine", "tolerance", "max_iterations", "max_candidates", "max_distance", "id"]
    bodies = []
    for i, key in enumerate(keys):
        for j, value in enumerate(values):
            body = {"target": [1.5, -14.0, 2.0], "targets": [[1.5, -14.0, 2.0]], "dofs": [0.0] * 9}
            body[key] = value
            if (i + j) % 3 == 0:
                body.pop("targets")
            bodies.append(body)
    return bodies


@pytest.mark.parametrize("route", ROUTES)
def test_no_input_gives_a_5xx(http, route):
    for body in fuzz_bodies():
        response = http.post(f"/v1/models/{LEG}/{route}", json=body)
        assert response.status_code < 500, (body, response.text)
        assert "error" in response.json() or response.status_code == 200


def test_extreme_but_valid_numbers_give_finite_answers(http):
    for target in ([1e9, -1e9, 1e9], [5e-324, 0, 0], [-0.0, 0.0, 0.0]):
        for route, extra in (("solve", {"refine": True}), ("candidates", {"max_distance": 1e9}),
                             ("refine", {"dofs": [1e9] * 9})):
            body = {"target": target, **extra}
            response = http.post(f"/v1/models/{LEG}/{route}", json=body)
            assert response.status_code == 200, (route, body, response.text)
            answer = response.json()
            solution = answer["candidates"][0] if route == "candidates" else answer
            assert isinstance(solution["error"], float)
