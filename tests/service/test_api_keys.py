"""API keys (``IIK_API_KEYS_FILE``, ``IIK_METRICS_KEYS_FILE``): files of SHA-256 hashes, one per
line. With keys on, no request reaches the service without a valid key (none, wrong, right; the
plain-solve lane, every route of the OpenAPI document, the WebSocket by header and by ``?key=``);
the probes and static pages stay open; ``/metrics`` takes its own key; a key is never logged or
echoed; a malformed file stops ``iik serve`` with one line naming the file and line; repeated
failures from one address are slowed down.

Against servers started here with keys, over loopback.
"""
from __future__ import annotations

import hashlib
import json
import os
import threading

import httpx
import pytest
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect

import wire

from service.keys import FREE_FAILURES, MAX_DELAYED, MAX_KEY_FILE_BYTES

LEG = "cmu/right_leg"
TARGET = [1.5, -14.0, 2.0]
API_KEY = "iik-test-key-7Hq2kS9x"
OTHER_API_KEY = "another key, with spaces"
METRICS_KEY = "iik-metrics-key-P4m8"
OPEN = ["/healthz", "/readyz", "/viewer", "/viewer/static/js/api.js", "/docs", "/redoc"]


def sha256(key: str) -> str:
    return hashlib.sha256(key.encode()).hexdigest()


def bearer(key: str) -> dict:
    return {"Authorization": f"Bearer {key}"}


def write_keys(path, *lines: str):
    path.write_text("".join(line + "\n" for line in lines))
    return path


@pytest.fixture(scope="module")
def keyed(tmp_path_factory):
    """A server with two API keys (one written in upper case, with a comment) and a metrics key,
    and the access log on (so that it would show a key if one were logged)."""
    helpers = wire.service_helpers()
    root = tmp_path_factory.mktemp("keys")
    api = write_keys(root / "api-keys", "# rigs", sha256(API_KEY) + "  # stage rig 1", "", sha256(OTHER_API_KEY).upper())
    metrics = write_keys(root / "metrics-keys", sha256(METRICS_KEY))
    server = helpers.start_server(helpers.make_models_dir(root), root / "server.log", env={
        "IIK_API_KEYS_FILE": str(api), "IIK_METRICS_KEYS_FILE": str(metrics), "IIK_ACCESS_LOG": "true"})
    try:
        yield server
    finally:
        helpers.stop_server(server)


def solve(server, headers=None, body=None) -> httpx.Response:
    return httpx.post(f"{server.url}/v1/models/{LEG}/solve", json=body or {"target": TARGET}, headers=headers,
                      timeout=30)


def error_of(response: httpx.Response, status: int, code: str) -> dict:
    assert response.status_code == status, response.text
    assert response.headers["content-type"].startswith("application/json")
    error = response.json()["error"]
    assert error["code"] == code and error["message"]
    return error


# --- HTTP --------------------------------------------------------------------------------------

def test_no_key_is_refused(keyed):
    response = solve(keyed)  # exactly the plain-solve lane's request
    error = error_of(response, 401, "unauthorized")
    assert "Authorization: Bearer" in error["message"]
    assert response.headers["www-authenticate"].startswith("Bearer")


def test_a_wrong_key_is_refused_and_not_echoed(keyed):
    for wrong in ("not-the-key", API_KEY + "x", API_KEY[:-1], sha256(API_KEY)):
        response = solve(keyed, bearer(wrong))
        error_of(response, 401, "unauthorized")
        assert wrong not in response.text


@pytest.mark.parametrize("header", [f"Basic {API_KEY}", "Bearer", f"Token {API_KEY}", API_KEY])
def test_a_malformed_authorization_is_a_wrong_key(keyed, header):
    error_of(solve(keyed, {"Authorization": header}), 401, "unauthorized")


@pytest.mark.parametrize("key", [API_KEY, OTHER_API_KEY])
def test_a_right_key_is_served(keyed, key):
    for body in ({"target": TARGET}, {"target": TARGET, "refine": True}):
        response = solve(keyed, bearer(key), body)
        assert response.status_code == 200 and "dofs" in response.json()
    assert httpx.get(f"{keyed.url}/v1/models", headers={"authorization": f"bearer {key}"}, timeout=30).status_code == 200


def test_every_route_needs_a_key(keyed):
    spec = httpx.get(f"{keyed.url}/openapi.json", headers=bearer(API_KEY), timeout=30).json()
    checked = 0
    for path, operations in spec["paths"].items():
        concrete = path.replace("{skeleton}", "cmu").replace("{limb}", "right_leg").replace("{name:path}", "x")
        concrete = concrete.replace("{name}", "x")
        for method in operations:
            response = httpx.request(method.upper(), keyed.url + concrete, json={"target": TARGET}, timeout=30)
            expected = 200 if concrete in OPEN else 401
            assert response.status_code == expected, (method, concrete, response.status_code)
            checked += expected == 401
    for path in ("/openapi.json", "/metrics", "/v1/nothing", "/viewer/clips", f"/v1/models/{LEG}/solve/"):
        assert httpx.get(keyed.url + path, timeout=30).status_code == 401, path
    assert checked > 20


@pytest.mark.parametrize("path", OPEN)
def test_probes_and_static_pages_stay_open(keyed, path):
    assert httpx.get(keyed.url + path, timeout=30).status_code == 200


# --- /metrics ----------------------------------------------------------------------------------

def test_metrics_take_their_own_key(keyed):
    metrics = f"{keyed.url}/metrics"
    error_of(httpx.get(metrics, timeout=30), 401, "unauthorized")
    error_of(httpx.get(metrics, headers=bearer(API_KEY), timeout=30), 401, "unauthorized")
    response = httpx.get(metrics, headers=bearer(METRICS_KEY), timeout=30)
    assert response.status_code == 200 and "iik_unauthorized_total" in response.text
    assert 'iik_unauthorized_total{reason="missing"}' in response.text
    error_of(httpx.get(f"{keyed.url}/v1/models", headers=bearer(METRICS_KEY), timeout=30), 401, "unauthorized")


def test_without_a_metrics_file_an_api_key_opens_metrics(tmp_path, test_models_dir, launch):
    api = write_keys(tmp_path / "keys", sha256(API_KEY))
    started = launch(test_models_dir, env={"IIK_API_KEYS_FILE": str(api)})
    assert httpx.get(f"{started.url}/metrics", timeout=30).status_code == 401
    assert httpx.get(f"{started.url}/metrics", headers=bearer(API_KEY), timeout=30).status_code == 200


def test_metrics_keys_alone_leave_the_api_open(tmp_path, test_models_dir, launch):
    metrics = write_keys(tmp_path / "keys", sha256(METRICS_KEY))
    started = launch(test_models_dir, env={"IIK_METRICS_KEYS_FILE": str(metrics)})
    assert solve(started).status_code == 200
    assert httpx.get(f"{started.url}/metrics", timeout=30).status_code == 401
    assert httpx.get(f"{started.url}/metrics", headers=bearer(METRICS_KEY), timeout=30).status_code == 200


# --- WebSocket ---------------------------------------------------------------------------------

def frame_answer(ws) -> dict:
    ws.send(json.dumps({"id": 1, "op": "solve", "model": LEG, "target": TARGET}))
    return json.loads(ws.recv(timeout=30))


@pytest.mark.parametrize("query, headers", [("", None), ("?key=wrong", None), ("", bearer("wrong")),
                                            (f"?key={METRICS_KEY}", None)])
def test_a_websocket_without_a_valid_key_is_refused_at_the_upgrade(keyed, query, headers):
    with pytest.raises(InvalidStatus) as refused:
        connect(keyed.ws_url + query, additional_headers=headers, open_timeout=30)
    response = refused.value.response
    assert response.status_code == 401
    assert json.loads(response.body)["error"]["code"] == "unauthorized"


def test_a_websocket_with_the_key_in_its_header_is_served(keyed):
    with connect(keyed.ws_url, additional_headers=bearer(API_KEY), open_timeout=30) as ws:
        assert "result" in frame_answer(ws)


def test_a_websocket_with_the_key_in_its_query_is_served(keyed):
    from urllib.parse import quote

    with connect(f"{keyed.ws_url}?key={quote(OTHER_API_KEY)}&rig=7", open_timeout=30) as ws:
        assert "result" in frame_answer(ws)


def test_no_key_is_ever_logged(keyed):
    with connect(f"{keyed.ws_url}?key={API_KEY}", open_timeout=30) as ws:
        frame_answer(ws)
    solve(keyed, bearer(API_KEY))
    solve(keyed, bearer("a-wrong-key-1234"))
    httpx.get(f"{keyed.url}/healthz?key={API_KEY}", timeout=30)
    log = keyed.log()
    assert "WebSocket /v1/stream" in log and '"POST /v1/models/cmu/right_leg/solve' in log  # the access log is on
    for secret in (API_KEY, OTHER_API_KEY, METRICS_KEY, "a-wrong-key-1234"):
        assert secret not in log


# --- the key files ---------------------------------------------------------------------------

@pytest.mark.parametrize("lines, words", [
    ((sha256(API_KEY), API_KEY), "line 2 is not a SHA-256 hash"),
    ((sha256(API_KEY)[:-1],), "line 1 is not a SHA-256 hash"),
    (("# only a comment", ""), "holds no key hash"),
])
def test_a_malformed_key_file_stops_the_server_with_one_line(tmp_path, test_models_dir, run_iik, lines, words):
    keys = write_keys(tmp_path / "keys.txt", *lines)
    done = run_iik("serve", "--models-dir", str(test_models_dir), "--port", "0", env={"IIK_API_KEYS_FILE": str(keys)})
    assert done.returncode != 0
    assert done.stderr.count("\n") == 1 and "Traceback" not in done.stderr
    assert "IIK_API_KEYS_FILE" in done.stderr and str(keys) in done.stderr and words in done.stderr
    assert API_KEY not in done.stderr


def test_a_missing_key_file_stops_the_server(tmp_path, test_models_dir, run_iik):
    missing = tmp_path / "no-such-file"
    done = run_iik("serve", "--models-dir", str(test_models_dir), "--port", "0",
                   env={"IIK_METRICS_KEYS_FILE": str(missing)})
    assert done.returncode != 0 and "IIK_METRICS_KEYS_FILE" in done.stderr and str(missing) in done.stderr


# --- repeated failures -------------------------------------------------------------------------

def test_repeated_failures_from_one_address_are_slowed_down(tmp_path, test_models_dir, launch):
    api = write_keys(tmp_path / "keys", sha256(API_KEY))
    started = launch(test_models_dir, env={"IIK_API_KEYS_FILE": str(api)})
    for _ in range(FREE_FAILURES):
        error_of(solve(started, bearer("guess")), 401, "unauthorized")
    # Past the free failures, each failure waits; with MAX_DELAYED waiting, the next is refused at once.
    statuses: list[int] = []

    def guess() -> None:
        statuses.append(solve(started, bearer("guess")).status_code)

    threads = [threading.Thread(target=guess) for _ in range(MAX_DELAYED + 4)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(timeout=60)
    assert sorted(set(statuses)) == [401, 429], statuses
    assert statuses.count(401) >= 1 and statuses.count(429) >= 1
    # Once the slowed answers are out, a right key is served.
    assert solve(started, bearer(API_KEY)).status_code == 200


def test_a_right_key_is_never_slowed_by_others_failures(tmp_path, test_models_dir, launch):
    """An attacker failing keys as fast as it can, from the same address as a rig (loopback here,
    as every client is behind a balancer), never turns the rig's right key into a refusal."""
    api = write_keys(tmp_path / "keys", sha256(API_KEY))
    started = launch(test_models_dir, env={"IIK_API_KEYS_FILE": str(api)})
    stop = threading.Event()
    attacker_statuses: list[int] = []

    def attack(headers) -> None:
        with httpx.Client(timeout=30) as client:
            while not stop.is_set():
                attacker_statuses.append(
                    client.post(f"{started.url}/v1/models/{LEG}/solve", json={"target": TARGET},
                                headers=headers).status_code)

    attackers = [threading.Thread(target=attack, args=(bearer("guess") if n % 2 else None,))
                 for n in range(2 * MAX_DELAYED)]
    for thread in attackers:
        thread.start()
    try:
        for _ in range(600):  # until the address is saturated (bounded, should the attack stall)
            if attacker_statuses.count(429) >= MAX_DELAYED:
                break
            stop.wait(0.05)
        right = [solve(started, bearer(API_KEY)).status_code for _ in range(60)]
        streams = []
        for _ in range(10):
            with connect(started.ws_url, additional_headers=bearer(API_KEY), open_timeout=30) as ws:
                streams.append("result" in frame_answer(ws))
    finally:
        stop.set()
        for thread in attackers:
            thread.join(timeout=60)
    assert right == [200] * 60
    assert streams == [True] * 10
    assert 429 in attacker_statuses  # the attacker itself was slowed down all along


# --- key-setting mistakes ----------------------------------------------------------------------

def _refused_at_start(done, *words: str) -> None:
    assert done.returncode != 0
    assert done.stderr.count("\n") == 1 and "Traceback" not in done.stderr, done.stderr
    for word in words:
        assert word in done.stderr, done.stderr


@pytest.mark.parametrize("env, words", [
    ({"IIK_API_KEYS_FILE": ""}, ("IIK_API_KEYS_FILE is set but empty", "IIK_API_KEYS=off")),
    ({"IIK_API_KEY_FILE": "/etc/iik/keys"}, ("IIK_API_KEY_FILE is not a setting", "IIK_API_KEYS=off")),
    ({"IIK_METRICS_KEYS_FILE": " "}, ("IIK_METRICS_KEYS_FILE is set but empty",)),
    ({"IIK_API_KEYS": "no"}, ("IIK_API_KEYS='no'", "only value is off")),
])
def test_a_key_setting_that_would_leave_keys_off_stops_the_start(test_models_dir, run_iik, env, words):
    done = run_iik("serve", "--models-dir", str(test_models_dir), "--port", "0", env=env)
    _refused_at_start(done, *words)


def test_keys_off_said_explicitly_serves_open(test_models_dir, launch):
    started = launch(test_models_dir, env={"IIK_API_KEYS_FILE": "", "IIK_API_KEYS": "off"})
    assert solve(started).status_code == 200


def test_a_fifo_or_a_device_as_key_file_is_refused_at_once(tmp_path, test_models_dir, run_iik):
    fifo = tmp_path / "keys.fifo"
    os.mkfifo(fifo)
    for path in (fifo, "/dev/zero"):
        done = run_iik("serve", "--models-dir", str(test_models_dir), "--port", "0",
                       env={"IIK_API_KEYS_FILE": str(path)}, timeout=60)
        _refused_at_start(done, str(path), "not a regular file")


def test_a_key_file_over_the_size_bound_is_refused(tmp_path, test_models_dir, run_iik):
    line = (sha256(API_KEY) + "\n").encode()
    big = tmp_path / "keys"
    big.write_bytes(line * (MAX_KEY_FILE_BYTES // len(line) + 1))
    done = run_iik("serve", "--models-dir", str(test_models_dir), "--port", "0",
                   env={"IIK_API_KEYS_FILE": str(big)}, timeout=60)
    _refused_at_start(done, str(big), "bytes")
