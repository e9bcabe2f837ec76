"""``/docs`` (Swagger UI) and ``/redoc`` work with no network: their scripts come from the service.

Each page is opened in headless Chromium with every request to another host aborted and
recorded; it must render every operation of the OpenAPI document and log no console error.
"""
from __future__ import annotations

import re

HTTP_METHODS = {"get", "post", "put", "delete", "patch"}


def operations(http) -> list[tuple[str, str, str]]:
    spec = http.get("/openapi.json").json()
    return [(method.upper(), path, op.get("summary", "")) for path, item in spec["paths"].items()
            for method, op in item.items() if method in HTTP_METHODS]


def test_docs_pages_load_no_cdn(http):
    for page in ("/docs", "/redoc"):
        html = http.get(page).text
        scripts = re.findall(r'(?:src|href)="([^"]+)"', html)
        assert scripts, f"{page} loads nothing"
        assert all(s.startswith("/") for s in scripts), f"{page} loads from elsewhere: {scripts}"
        for src in scripts:
            answer = http.get(src)
            assert answer.status_code == 200 and len(answer.content) > 1000, f"{page}: {src} answered {answer.status_code}"
    missing = http.get("/docs/assets/../../etc/passwd")
    assert missing.status_code == 404
    assert http.get("/docs/assets/nothing.js").json()["error"]["code"] == "not_found"


def test_swagger_ui_renders_every_operation_offline(browser_page, http):
    ops = operations(http)
    assert len(ops) >= 8
    page = browser_page.page
    page.goto(browser_page.server_url + "/docs")
    page.wait_for_selector(".opblock", timeout=30_000)
    page.wait_for_function(f"document.querySelectorAll('.opblock').length >= {len(ops)}", timeout=30_000)
    shown = page.locator(".opblock-summary-path").all_inner_texts()
    for method, path, _ in ops:
        assert any(path in s.replace("\u200b", "") for s in shown), f"Swagger UI does not show {method} {path}"
    assert "iik pose service" in page.locator(".title").first.inner_text()
    browser_page.assert_clean()


def test_redoc_renders_every_operation_offline(browser_page, http):
    ops = operations(http)
    page = browser_page.page
    page.goto(browser_page.server_url + "/redoc")
    page.wait_for_selector("h1", timeout=30_000)
    page.wait_for_function(f"document.querySelectorAll('[data-section-id*=\"operation/\"]').length >= {len(ops)}",
                           timeout=30_000)
    text = page.locator("body").inner_text()
    for _, _, summary in ops:
        assert summary in text, f"ReDoc does not show the operation {summary!r}"
    browser_page.assert_clean()


def test_both_pages_render_under_their_own_policy(browser, server, http):
    """With the server's Content-Security-Policy applied (nothing bypassed, unlike the fixture's
    pages), Swagger UI and ReDoc render every operation and the console shows no violation."""
    ops = operations(http)
    context = browser.new_context()
    errors: list[str] = []
    try:
        page = context.new_page()
        page.on("console", lambda msg: msg.type == "error" and errors.append(msg.text))
        page.on("pageerror", lambda exc: errors.append(f"uncaught: {exc}"))
        for path, selector in (("/docs", ".opblock"), ("/redoc", '[data-section-id*="operation/"]')):
            answer = page.goto(server.url + path)
            assert "frame-ancestors 'none'" in answer.headers["content-security-policy"]
            page.wait_for_selector(selector, timeout=30_000)
            page.locator(selector).nth(len(ops) - 1).wait_for(state="attached", timeout=30_000)
            assert page.locator(selector).count() >= len(ops)
    finally:
        context.close()
    assert not errors, errors
