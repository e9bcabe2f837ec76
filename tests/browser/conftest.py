"""Fixtures for the browser tests: a real ``iik serve`` and Debian's Chromium driven by Playwright.

The server is started with the helpers of tests/service/conftest.py (loaded by path), with the
same test models directory and a clip list set through ``IIK_VIEWER_CLIPS``: one CMU file and
the DeepMimic folder of ../shared/mocap.

Chromium is the system one (``tests/browser/ci-deps.sh`` installs it; ``IIK_CHROMIUM`` names
another binary). Its absence fails the tests, it never skips them. Every page is opened with
a network guard: a request to any host but the test server is recorded and aborted, and each
test ends by checking that there was none and that the console logged no error.

Screenshots are written to the test's temporary directory, and also to ``IIK_VIEWER_SCREENSHOTS``
when it names a directory (``IIK_VIEWER_SCREENSHOTS=docs/img`` refreshes the documentation's).
"""
from __future__ import annotations

import importlib.util
import io
import os
import shutil
import sys
from dataclasses import dataclass, field
from pathlib import Path
from urllib.parse import urlsplit

import httpx
import pytest

PROJECT = Path(__file__).resolve().parents[2]
MOCAP = PROJECT.parent / "shared" / "mocap"
SERVICE_CONFTEST = PROJECT / "tests" / "service" / "conftest.py"
CHROMIUM_ARGS = [
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
    "--disable-background-networking", "--disable-component-update", "--disable-sync",
]
VIEWPORT = {"width": 1280, "height": 800}


def service_helpers():
    """tests/service/conftest.py as a module (``start_server``, ``make_models_dir``, ...)."""
    module = sys.modules.get("iik_service_helpers")
    if module is None:
        spec = importlib.util.spec_from_file_location("iik_service_helpers", SERVICE_CONFTEST)
        module = importlib.util.module_from_spec(spec)
        sys.modules["iik_service_helpers"] = module  # its dataclasses look their module up
        try:
            spec.loader.exec_module(module)
        except BaseException:
            del sys.modules["iik_service_helpers"]
            raise
    return module


def chromium_path() -> str:
    path = os.environ.get("IIK_CHROMIUM") or shutil.which("chromium") or "/usr/bin/chromium"
    if not Path(path).exists():
        pytest.fail(f"Chromium not found at {path}: run tests/browser/ci-deps.sh (apt-get install -y chromium)", pytrace=False)
    return path


@pytest.fixture(scope="session")
def serving():
    """tests/service/conftest.py as a module, for a test module that starts a server of its own."""
    return service_helpers()


@pytest.fixture(scope="session")
def clip_files() -> list[Path]:
    cmu = MOCAP / "cmu" / "131_03.bvh"
    deepmimic = MOCAP / "deepmimic"
    if not cmu.is_file() or not deepmimic.is_dir():
        pytest.fail(f"the browser tests play clips from {MOCAP}: ../shared/mocap must be beside the project", pytrace=False)
    return [cmu, deepmimic]


@pytest.fixture(scope="session")
def server(tmp_path_factory, clip_files, request):
    env = {"IIK_VIEWER_CLIPS": os.pathsep.join(str(p) for p in clip_files)}
    yield from service_helpers().serve_for_tests(tmp_path_factory.mktemp("viewer"), request, env)


@pytest.fixture(scope="session")
def http(server):
    with httpx.Client(base_url=server.url, timeout=60) as client:
        yield client


@pytest.fixture(scope="module")  # not session: Playwright's sync API keeps an event loop running in
def browser():                   # this thread, and later suites' asyncio.run() would fail beside it
    from playwright.sync_api import sync_playwright

    executable = chromium_path()
    with sync_playwright() as playwright:
        launched = playwright.chromium.launch(executable_path=executable, args=CHROMIUM_ARGS)
        try:
            yield launched
        finally:
            launched.close()


@dataclass
class Page:
    """A browser page with what it logged and what it tried to fetch from elsewhere."""

    page: object
    server_url: str
    errors: list[str] = field(default_factory=list)
    external: list[str] = field(default_factory=list)
    sent_frames: list[str] = field(default_factory=list)
    # Every WebSocket frame in the order the browser reported it: ("sent" | "received", payload).
    frames: list[tuple[str, str]] = field(default_factory=list)
    checked: bool = False

    def assert_clean(self) -> None:
        self.checked = True
        assert not self.external, f"the page tried to reach the network: {self.external}"
        assert not self.errors, f"the console logged errors: {self.errors}"


def watch_frames(ws, opened: Page) -> None:
    def sent(payload):
        opened.sent_frames.append(payload)
        opened.frames.append(("sent", payload))

    ws.on("framesent", sent)
    ws.on("framereceived", lambda payload: opened.frames.append(("received", payload)))


@pytest.fixture
def browser_page(browser, server, tmp_path):
    # bypass_csp: Playwright's wait_for_function evaluates its predicate with eval in the page,
    # which the server's Content-Security-Policy refuses. The page under its real policy is
    # tested by tests/browser/test_viewer_keys.py::test_the_viewer_works_under_its_own_policy.
    context = browser.new_context(viewport=VIEWPORT, bypass_csp=True)
    own_host = urlsplit(server.url).netloc
    opened = Page(context.new_page(), server.url)

    def guard(route):
        url = route.request.url
        if urlsplit(url).netloc == own_host or url.startswith("data:"):
            route.continue_()
        else:
            opened.external.append(url)
            route.abort()

    context.route("**/*", guard)
    page = opened.page
    page.on("console", lambda msg: msg.type == "error" and opened.errors.append(f"{msg.text} ({msg.location})"))
    page.on("pageerror", lambda exc: opened.errors.append(f"uncaught: {exc}"))
    page.on("websocket", lambda ws: watch_frames(ws, opened))
    try:
        yield opened
    finally:
        context.close()
    if not opened.checked:  # a test that forgot: still checked
        opened.assert_clean()


@pytest.fixture
def screenshot(tmp_path):
    """``screenshot(locator_or_page, "viewer-solve.png", docs=True)`` → the PNG bytes, saved (see the module notes)."""
    target_dir = os.environ.get("IIK_VIEWER_SCREENSHOTS")

    def _shot(what, name: str, docs: bool = True) -> bytes:
        png = what.screenshot()
        (tmp_path / name).write_bytes(png)
        if target_dir and docs:
            Path(target_dir).mkdir(parents=True, exist_ok=True)
            (Path(target_dir) / name).write_bytes(png)
        return png

    return _shot


def pixel_spread(png: bytes) -> float:
    """Standard deviation of the grey levels: near 0 for a blank (one-colour) picture."""
    from PIL import Image, ImageStat

    image = Image.open(io.BytesIO(png)).convert("L")
    return ImageStat.Stat(image).stddev[0]


@pytest.fixture(scope="session")
def spread():
    return pixel_spread
