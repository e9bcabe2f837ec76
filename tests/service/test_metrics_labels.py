"""``/metrics`` labels come from a bounded set: the models the server serves, plus ``unknown``.

A client names any model it likes (a 404 ``unknown_model``); were each name a label, a stream
of requests with fresh names would grow the server and every scrape without bound. Against the
session's server, over loopback: many requests naming models that do not exist, over HTTP (the
plain-solve lane's request and every compute route) and over the stream, leave no label but the
served models' and ``unknown``, and no more series than one round of them did.
"""
from __future__ import annotations

import json
import secrets

import httpx
import pytest
from prometheus_client.parser import text_string_to_metric_families
from websockets.sync.client import connect

ROUTES = ("solve", "solve/batch", "candidates", "refine")
LEG = "cmu/right_leg"
TARGET = [1.5, -14.0, 2.0]


def scrape(http) -> list:
    response = http.get("/metrics")
    assert response.status_code == 200, response.text
    return list(text_string_to_metric_families(response.text))


def model_labels(families) -> set[str]:
    return {sample.labels["model"] for family in families for sample in family.samples if "model" in sample.labels}


def series(families) -> int:
    return sum(len(family.samples) for family in families if family.name.startswith("iik_"))


def unknown_404s(families) -> float:
    return sum(sample.value for family in families for sample in family.samples
               if sample.name == "iik_http_requests_total" and sample.labels.get("model") == "unknown"
               and sample.labels.get("status") == "404")


def ask_for_models_that_do_not_exist(http, ws_url: str, rounds: int, length: int) -> None:
    bodies = {"solve": {"target": TARGET}, "solve/batch": {"targets": [TARGET]},
              "candidates": {"target": TARGET}, "refine": {"target": TARGET, "dofs": [0.0] * 9}}
    for _ in range(rounds):
        name = secrets.token_hex(length // 2)
        for route in ROUTES:
            response = http.post(f"/v1/models/{name}/{name}/{route}", json=bodies[route])
            assert response.status_code == 404 and response.json()["error"]["code"] == "unknown_model"
    with connect(ws_url, open_timeout=30) as ws:
        for i in range(rounds):
            ws.send(json.dumps({"id": i, "op": "solve", "model": f"{secrets.token_hex(16)}/x", "target": TARGET}))
            assert json.loads(ws.recv(timeout=30))["error"]["code"] == "unknown_model"


@pytest.fixture(scope="module")
def served(http) -> set[str]:
    return {model["id"] for model in http.get("/v1/models").json()["models"]}


def test_a_model_label_names_a_served_model_or_unknown(http, server, served):
    http.post(f"/v1/models/{LEG}/solve", json={"target": TARGET}).raise_for_status()  # one served label at least
    before = scrape(http)
    ask_for_models_that_do_not_exist(http, server.ws_url, rounds=50, length=64)
    after = scrape(http)
    labels = model_labels(after)
    assert LEG in labels and "unknown" in labels
    assert labels <= served | {"unknown"}, sorted(labels - served)[:3]
    # Every one of them counted, under the one label.
    assert unknown_404s(after) - unknown_404s(before) == 50 * len(ROUTES)


def test_fresh_names_add_no_series(http, server):
    ask_for_models_that_do_not_exist(http, server.ws_url, rounds=5, length=64)
    settled = series(scrape(http))
    ask_for_models_that_do_not_exist(http, server.ws_url, rounds=200, length=4000)
    assert series(scrape(http)) == settled


def test_the_lanes_request_for_an_unknown_model_is_counted_as_unknown(server):
    # The exact body the plain-solve lane answers, for a model that is not served: the route
    # refuses it, and counts it, without a label of its own.
    name = "nobody-" + secrets.token_hex(8)
    with httpx.Client(base_url=server.url, timeout=30) as client:
        response = client.post(f"/v1/models/{name}/leg/solve", content=json.dumps({"target": TARGET}),
                               headers={"content-type": "application/json"})
        assert response.status_code == 404
        assert name not in client.get("/metrics").text
