"""What a public replica shows a hostile client or page: no key in any log (debug included),
a key that a browser can send outside the URL (a WebSocket subprotocol), no stream opened by a
page of another site, no body computed that is not declared JSON, security headers on every
answer, and log fields that cannot forge a line.

One server started here with API keys, the access log on and ``IIK_LOG_LEVEL=debug`` (the level
at which the WebSocket library logs every header of an upgrade), ``IIK_CORS_ORIGINS`` naming one
origin, and a model file whose name holds a newline; over loopback.
"""
from __future__ import annotations

import base64
import hashlib
import json
import shutil
from urllib.parse import quote

import httpx
import pytest
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect

import wire

LEG = "cmu/right_leg"
TARGET = [1.5, -14.0, 2.0]
API_KEY = "doors-key Zq8/+w=="  # a space, a slash and a plus: base64url and the URL must carry them
ALLOWED = "https://rigs.example"
FORGED = "INFO:     forged line"
WAIT = 30.0


def key_protocol(key: str) -> str:
    return "iik-key." + base64.urlsafe_b64encode(key.encode()).decode().rstrip("=")


@pytest.fixture(scope="module")
def doors(tmp_path_factory):
    helpers = wire.service_helpers()
    root = tmp_path_factory.mktemp("doors")
    models = helpers.make_models_dir(root)
    shutil.copy(models / "cmu" / "right_leg.iikm", models / "cmu" / f"evil\n{FORGED}.iikm")
    keys = root / "keys"
    keys.write_text(hashlib.sha256(API_KEY.encode()).hexdigest() + "\n")
    server = helpers.start_server(models, root / "server.log", env={
        "IIK_API_KEYS_FILE": str(keys), "IIK_ACCESS_LOG": "true", "IIK_LOG_LEVEL": "debug",
        "IIK_CORS_ORIGINS": ALLOWED})
    try:
        yield server
    finally:
        helpers.stop_server(server)


def solved(ws) -> bool:
    ws.send(json.dumps({"id": 1, "op": "solve", "model": LEG, "target": TARGET}))
    return "result" in json.loads(ws.recv(timeout=WAIT))


def bearer() -> dict:
    return {"Authorization": f"Bearer {API_KEY}"}


def refused(url: str, **options) -> httpx.Response:
    with pytest.raises(InvalidStatus) as refusal:
        with connect(url, open_timeout=WAIT, **options):
            pass
    return refusal.value.response


# --- item: the key outside the URL -------------------------------------------------------------

def test_a_key_offered_as_a_subprotocol_opens_a_stream(doors):
    with connect(doors.ws_url, subprotocols=["iik", key_protocol(API_KEY)], open_timeout=WAIT) as ws:
        assert ws.subprotocol == "iik"  # a browser fails a connection that answers no offered protocol
        assert solved(ws)


def test_a_wrong_key_offered_as_a_subprotocol_is_refused_at_the_upgrade(doors):
    for offered in (key_protocol("not the key"), "iik-key.***"):
        response = refused(doors.ws_url, subprotocols=["iik", offered])
        assert response.status_code == 401 and json.loads(response.body)["error"]["code"] == "unauthorized"


def test_the_older_ways_of_sending_a_key_still_work(doors):
    with connect(f"{doors.ws_url}?key={quote(API_KEY)}", open_timeout=WAIT) as ws:
        assert solved(ws)
    with connect(doors.ws_url, additional_headers=bearer(), open_timeout=WAIT) as ws:
        assert solved(ws)


def test_no_key_is_logged_even_at_debug(doors):
    with connect(f"{doors.ws_url}?key={quote(API_KEY)}", open_timeout=WAIT) as ws:
        solved(ws)
    with connect(doors.ws_url, additional_headers=bearer(), open_timeout=WAIT) as ws:
        solved(ws)
    with connect(doors.ws_url, subprotocols=["iik", key_protocol(API_KEY)], open_timeout=WAIT) as ws:
        solved(ws)
    httpx.post(f"{doors.url}/v1/models/{LEG}/solve", json={"target": TARGET}, headers=bearer(), timeout=WAIT)
    log = doors.log()
    assert "GET /v1/stream" in log  # the WebSocket library's debug lines are there
    for secret in (API_KEY, quote(API_KEY), API_KEY.split()[1], key_protocol(API_KEY)[len("iik-key."):]):
        assert secret not in log


# --- item: cross-origin pages --------------------------------------------------------------------

def test_a_page_of_another_origin_cannot_open_a_stream(doors):
    response = refused(doors.ws_url, origin="https://evil.example", additional_headers=bearer())
    assert response.status_code == 403
    assert json.loads(response.body)["error"]["code"] == "forbidden_origin"


@pytest.mark.parametrize("origin", [ALLOWED, "same"])
def test_the_allowed_origin_and_the_servers_own_pages_open_streams(doors, origin):
    if origin == "same":
        origin = doors.url  # the viewer, served by this server
    with connect(doors.ws_url, origin=origin, additional_headers=bearer(), open_timeout=WAIT) as ws:
        assert solved(ws)


@pytest.mark.parametrize("content_type", ["text/plain", "application/x-www-form-urlencoded", None])
def test_a_page_of_another_site_posting_a_body_not_declared_json_is_refused_before_any_work(doors, content_type):
    headers = {**bearer(), "Origin": "https://elsewhere.example", **({"Content-Type": content_type} if content_type else {})}
    body = json.dumps({"target": TARGET}).encode()
    response = httpx.post(f"{doors.url}/v1/models/{LEG}/solve", content=body, headers=headers, timeout=WAIT)
    if content_type is None:
        assert "content-type" not in response.request.headers
    assert response.status_code == 415, response.text
    assert response.json()["error"]["code"] == "unsupported_media_type"
    # No page behind it (curl -d, an engine): no Origin, served whatever the declared type.
    del headers["Origin"]
    served = httpx.post(f"{doors.url}/v1/models/{LEG}/solve", content=body, headers=headers, timeout=WAIT)
    assert served.status_code == 200, served.text


def test_a_json_body_with_parameters_is_served(doors):
    headers = {**bearer(), "Content-Type": "application/json; charset=utf-8"}
    response = httpx.post(f"{doors.url}/v1/models/{LEG}/solve", content=json.dumps({"target": TARGET}),
                          headers=headers, timeout=WAIT)
    assert response.status_code == 200


# --- item: security headers ----------------------------------------------------------------------

@pytest.mark.parametrize("path, keyed, policy", [
    ("/viewer", False, "default-src 'self'"), ("/viewer/static/js/api.js", False, "default-src 'self'"),
    ("/docs", False, "script-src 'self' 'unsafe-inline'"), ("/v1/models", True, "default-src 'none'"),
    ("/v1/models", False, "default-src 'none'"), ("/healthz", False, "default-src 'none'"),
])
def test_every_answer_carries_security_headers(doors, path, keyed, policy):
    response = httpx.get(doors.url + path, headers=bearer() if keyed else None, timeout=WAIT)
    assert response.status_code in (200, 401)
    assert response.headers["x-content-type-options"] == "nosniff"
    assert response.headers["x-frame-options"] == "DENY"
    assert response.headers["referrer-policy"] == "no-referrer"
    csp = response.headers["content-security-policy"]
    assert policy in csp and "frame-ancestors 'none'" in csp


def test_the_viewer_policy_allows_its_one_inline_script(doors):
    page = httpx.get(doors.url + "/viewer", timeout=WAIT)
    inline = page.text.split('<script type="importmap">', 1)[1].split("</script>", 1)[0]
    digest = base64.b64encode(hashlib.sha256(inline.encode()).digest()).decode()
    assert f"'sha256-{digest}'" in page.headers["content-security-policy"]
    assert "'unsafe-inline'" not in page.headers["content-security-policy"]


# --- item: log fields ----------------------------------------------------------------------------

def test_a_newline_in_a_model_file_name_cannot_forge_a_log_line(doors):
    log = doors.log()
    assert "evil\\n" + FORGED in log  # the file is named, its newline escaped
    assert not any(line.startswith(FORGED) for line in log.splitlines())
