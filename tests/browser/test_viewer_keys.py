"""The viewer against a server with API keys, in headless Chromium: without a key the page says
the server needs one; with the key typed into its field, it reads the models over HTTP with
``Authorization: Bearer`` and solves over a WebSocket that offers the key as a subprotocol (never
in its URL, which proxies log); a wrong key is refused with the server's message. The key never
appears in the page's address or text, and the page logs no error (a Content-Security-Policy
violation included) beyond the refusals before it had the key.
"""
from __future__ import annotations

import hashlib
import importlib.util
import sys
from pathlib import Path
from urllib.parse import parse_qs, urlsplit

import pytest

KEY = "viewer-test-key-5Rz"
READY = "window.iikViewer && window.iikViewer.ready"
SOLVED = "window.iikViewer.stats.solves >= 1"
VIEWPORT = {"width": 1280, "height": 800}
# What Chromium logs for a refused request: the page's own refusals before it has the key.
REFUSALS = ("status of 401", "HTTP Authentication failed")


def service_helpers():
    """tests/service/conftest.py (start_server, make_models_dir, ...), loaded by path under the
    name tests/browser/conftest.py gives it (``import conftest`` could find another folder's)."""
    module = sys.modules.get("iik_service_helpers")
    if module is None:
        path = Path(__file__).resolve().parents[1] / "service" / "conftest.py"
        spec = importlib.util.spec_from_file_location("iik_service_helpers", path)
        module = importlib.util.module_from_spec(spec)
        sys.modules["iik_service_helpers"] = module
        spec.loader.exec_module(module)
    return module


def only_refusals(errors: list[str]) -> bool:
    return all(any(words in error for words in REFUSALS) for error in errors)


@pytest.fixture(scope="module")
def keyed_server(tmp_path_factory):
    helpers = service_helpers()
    root = tmp_path_factory.mktemp("viewer-keys")
    keys = root / "keys"
    keys.write_text(hashlib.sha256(KEY.encode()).hexdigest() + "\n")
    server = helpers.start_server(helpers.make_models_dir(root), root / "server.log",
                                  env={"IIK_API_KEYS_FILE": str(keys)})
    try:
        yield server
    finally:
        helpers.stop_server(server)


def open_page(browser, keyed_server, bypass_csp: bool):
    """A page that may reach only the keyed server; what it requested and logged is recorded.
    ``bypass_csp`` for the tests that wait with wait_for_function (Playwright evaluates its
    predicate with eval, which the server's policy refuses)."""
    context = browser.new_context(viewport=VIEWPORT, bypass_csp=bypass_csp)
    own = urlsplit(keyed_server.url).netloc
    seen = {"external": [], "requests": [], "sockets": [], "errors": []}

    def guard(route):
        if urlsplit(route.request.url).netloc == own or route.request.url.startswith("data:"):
            route.continue_()
        else:
            seen["external"].append(route.request.url)
            route.abort()

    context.route("**/*", guard)
    opened = context.new_page()
    opened.on("request", lambda request: seen["requests"].append(request))
    opened.on("websocket", lambda ws: seen["sockets"].append(ws.url))
    opened.on("console", lambda msg: msg.type == "error" and seen["errors"].append(msg.text))
    opened.on("pageerror", lambda exc: seen["errors"].append(f"uncaught: {exc}"))
    opened.seen = seen
    return context, opened


@pytest.fixture(params=[True], ids=["bypass_csp"])
def page(request, browser, keyed_server):
    """The recorded page; ``bypass_csp`` False under ``strict_page``."""
    context, opened = open_page(browser, keyed_server, bypass_csp=request.param)
    try:
        yield opened
    finally:
        context.close()


strict_page = pytest.mark.parametrize("page", [False], ids=["own_policy"], indirect=True)


def poll(page, expression: str, tries: int = 600) -> None:
    """Until ``expression`` is true in the page, asked through the DevTools protocol (which the
    page's policy does not govern), at most ``tries`` times 0.1 s apart (a bound, not a speed check)."""
    for _ in range(tries):
        if page.evaluate(f"() => Boolean({expression})"):
            return
        page.wait_for_timeout(100)
    pytest.fail(f"not true in the page: {expression}; status: {status(page)}")


def status(page) -> str:
    return page.locator("#status").inner_text()


def use_key(page, key: str) -> None:
    page.fill("#api-key", key)
    page.click("#use-key")


def test_the_viewer_asks_for_the_key_then_works_with_it(page, keyed_server):
    page.goto(keyed_server.url + "/viewer")
    page.wait_for_function("document.querySelector('#status').textContent.includes('API key')", timeout=60_000)
    assert "this server needs an API key" in status(page)
    assert page.locator("#model option").count() == 0

    use_key(page, KEY)
    page.wait_for_function(READY, timeout=60_000)
    page.wait_for_function(SOLVED, timeout=60_000)
    assert page.locator("#model option").count() == 3
    assert page.evaluate("window.iikViewer.state.answer.dofs.length") > 0

    models = [r for r in page.seen["requests"] if urlsplit(r.url).path == "/v1/models"]
    assert models and models[-1].headers.get("authorization") == f"Bearer {KEY}"
    # The stream that solved carried the key as a subprotocol: no socket's URL holds it.
    assert page.seen["sockets"], "no WebSocket opened"
    assert not any("key" in parse_qs(urlsplit(url).query) for url in page.seen["sockets"]), page.seen["sockets"]
    assert KEY not in page.url and KEY not in page.locator("body").inner_text()
    assert page.input_value("#api-key") == ""  # not left on screen
    assert not page.seen["external"]
    # The only errors logged are the refusals before the key was given (the browser logs each).
    assert only_refusals(page.seen["errors"]), page.seen["errors"]


def test_a_wrong_key_is_refused_with_the_servers_message(page, keyed_server):
    page.goto(keyed_server.url + "/viewer")
    page.wait_for_function("document.querySelector('#status').textContent.includes('API key')", timeout=60_000)
    use_key(page, "not-the-key")
    page.wait_for_function("document.querySelector('#status').textContent.includes('not valid')", timeout=60_000)
    assert "the API key is not valid" in status(page) and "not-the-key" not in status(page)
    assert page.locator("#model option").count() == 0
    assert only_refusals(page.seen["errors"]), page.seen["errors"]


@strict_page
def test_the_viewer_works_under_its_own_policy(page, keyed_server):
    """Under the server's Content-Security-Policy (nothing bypassed), the viewer loads, takes the
    key and solves over its stream, and the console shows no violation."""
    page.goto(keyed_server.url + "/viewer")
    poll(page, "document.querySelector('#status').textContent.includes('API key')")
    use_key(page, KEY)
    poll(page, f"{READY} && {SOLVED}")
    assert page.locator("#model option").count() == 3
    assert not page.seen["external"]
    assert only_refusals(page.seen["errors"]), page.seen["errors"]
