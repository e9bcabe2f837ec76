"""Adaptive resolution, against a real ``iik serve``: while the target is dragged or a clip plays,
a page whose full-resolution frame is over its budget draws at a lower pixel ratio, and at rest
it draws at full resolution again; the joints drawn stay exactly the server's answer.

The budget is the page's own (``view.frameBudget``, a share of the display's frame interval by
default). The tests set it to 0 (every frame over budget) or to Infinity (none) to check both
ways on any machine, and check the default against the page's own measured frame cost. No time
is asserted: bench/bench_viewer.py measures what it saves.
"""
from __future__ import annotations

import io
import math

import numpy as np
from PIL import Image

from test_viewer import AT_REST, IDLE, open_viewer, same_positions, wait_answer

MODEL = "cmu/right_leg"

# The canvas's drawing buffer and the size it would have at full resolution (CSS size x the
# page's full pixel ratio, as three.js sizes it: floored), with what the page decided.
CANVAS = """(() => { const v = window.iikViewer.view, c = v.renderer.domElement;
  return { width: c.width, height: c.height, cssWidth: c.clientWidth, cssHeight: c.clientHeight,
           dpr: window.devicePixelRatio, full: v.fullRatio, software: v.software, motion: v.motionScale,
           ratio: v.renderer.getPixelRatio(), cost: v.fullFrameCost(), budget: v.budget(),
           decided: v.decided, drawn: window.iikViewer.drawnLimb(), answer: window.iikViewer.state.answer.positions }; })()"""


def set_budget(page, budget: str) -> None:
    page.evaluate(f"window.iikViewer.view.frameBudget = {budget}")


def full_size(canvas: dict, scale: float = 1.0) -> tuple[int, int]:
    ratio = canvas["full"] * scale
    return math.floor(canvas["cssWidth"] * ratio), math.floor(canvas["cssHeight"] * ratio)


def at_rest(page) -> dict:
    """Once the page is idle and has drawn its frame at rest (at full resolution: it must come)."""
    page.wait_for_function(f"{IDLE} && {AT_REST}")
    return page.evaluate(CANVAS)


def sharpness(png: bytes) -> float:
    """Mean absolute difference of neighbouring grey levels: an upscaled picture has less of it."""
    grey = np.asarray(Image.open(io.BytesIO(png)).convert("L"), dtype=float)
    return float(np.abs(np.diff(grey, axis=0)).mean() + np.abs(np.diff(grey, axis=1)).mean())


def wait_cost_known(page) -> None:
    """The page has measured enough full-resolution frames to decide (it decides nothing before):
    plain frames are asked for until it has."""
    page.evaluate("""async () => { const v = window.iikViewer.view;
        for (let i = 0; i < 100 && v.fullFrameCost() === null; i++) {
          v.requestRender(); await new Promise((done) => setTimeout(done, 50)); } }""")
    assert page.evaluate("window.iikViewer.view.fullFrameCost()") is not None, "no frame cost measured in 100 frames"


def start_drag(page) -> tuple[dict, float]:
    """Press on the target and move a little until a frame drawn during the drag handed over an answer."""
    handle = page.evaluate("window.iikViewer.targetScreen()")
    since = page.evaluate("performance.now()")
    page.mouse.move(handle["x"], handle["y"])
    page.mouse.down()
    for step in range(1, 13):
        page.mouse.move(handle["x"] + 3 * step, handle["y"] - 2 * step)
    page.wait_for_function(f"""window.iikViewer.state.dragging && window.iikViewer.stats.answers.some(
        (r) => r.inputAt > {since} && !r.superseded)""", timeout=30_000)
    return handle, since


def drawn_during(page, since: float) -> list[dict]:
    return page.evaluate(f"window.iikViewer.stats.answers.filter((r) => r.inputAt > {since} && !r.superseded)")


def test_at_rest_the_canvas_is_full_resolution(browser_page):
    page = open_viewer(browser_page, MODEL)
    canvas = at_rest(page)
    # One drawing-buffer pixel per CSS pixel on a software renderer, the screen's density otherwise.
    assert canvas["full"] == (1 if canvas["software"] else canvas["dpr"])
    assert canvas["ratio"] == canvas["full"]
    assert (canvas["width"], canvas["height"]) == full_size(canvas)
    browser_page.assert_clean()


def test_over_budget_a_drag_draws_fewer_pixels_then_full_ones_at_rest(browser_page, http, screenshot):
    page = open_viewer(browser_page, MODEL)
    wait_cost_known(page)
    set_budget(page, "0")  # every frame over budget
    handle, since = start_drag(page)
    during = page.evaluate(CANVAS)
    assert during["motion"] < 1
    assert during["ratio"] == during["full"] * during["motion"]
    assert (during["width"], during["height"]) == full_size(during, during["motion"])
    assert during["width"] < full_size(during)[0] and during["height"] < full_size(during)[1]
    # The scene is drawn smaller, not elsewhere: the joints are the answer's, exactly.
    same_positions(during["drawn"], during["answer"])
    assert {r["scale"] for r in drawn_during(page, since)} == {during["motion"]}

    # Held still, then let go where it is: the same scene, drawn lowered, then at rest at full
    # resolution, which a picture taken now shows (sharper than the lowered one).
    page.wait_for_function(f"{IDLE} && !window.iikViewer.view.renderPending")
    moving = screenshot(page.locator("#view"), "viewer-while-dragging.png", docs=False)
    page.mouse.up()
    rest = at_rest(page)
    assert (rest["width"], rest["height"]) == full_size(rest)
    target = page.evaluate("window.iikViewer.view.targetPosition()")
    expected = http.post(f"/v1/models/{MODEL}/solve", json={"target": target}).json()
    same_positions(rest["drawn"], expected["positions"])
    still = screenshot(page.locator("#view"), "viewer-rest-after-drag.png", docs=False)
    print(f"\nsharpness (mean neighbour difference): dragging {sharpness(moving):.2f}, at rest {sharpness(still):.2f}")
    assert sharpness(still) > sharpness(moving)
    assert page.evaluate("window.iikViewer.view.renderer.domElement.width") == full_size(rest)[0]
    browser_page.assert_clean()


def test_under_budget_a_drag_keeps_full_resolution(browser_page):
    page = open_viewer(browser_page, MODEL)
    wait_cost_known(page)
    set_budget(page, "Infinity")  # a GPU's frames: never over budget
    handle, since = start_drag(page)
    during = page.evaluate(CANVAS)
    assert during["ratio"] == during["full"]
    assert (during["width"], during["height"]) == full_size(during)
    same_positions(during["drawn"], during["answer"])
    assert {r["scale"] for r in drawn_during(page, since)} == {1}
    page.mouse.up()
    browser_page.assert_clean()


def test_the_page_lowers_the_resolution_when_its_own_frame_cost_says_so(browser_page):
    page = open_viewer(browser_page, MODEL)
    wait_cost_known(page)
    handle, since = start_drag(page)
    page.wait_for_function(f"{IDLE} && !window.iikViewer.view.renderPending")
    during = page.evaluate(CANVAS)
    # What the last frame was drawn at, from the cost and budget it was decided with.
    decided = during["decided"]
    assert decided["moving"] and decided["cost"] is not None
    over = decided["cost"] > decided["budget"]
    print(f"\nfull-resolution frame {decided['cost']:.2f} ms, budget {decided['budget']:.2f} ms: "
          f"dragged at pixel ratio {decided['ratio']:g} ({during['width']} x {during['height']})")
    assert decided["ratio"] == during["full"] * (during["motion"] if over else 1)
    assert during["ratio"] == decided["ratio"]
    assert (during["width"], during["height"]) == full_size(during, decided["ratio"] / during["full"])
    page.mouse.up()
    rest = at_rest(page)
    assert (rest["width"], rest["height"]) == full_size(rest)
    browser_page.assert_clean()


def test_over_budget_a_clip_plays_at_a_lower_resolution_and_stops_at_full(browser_page, http):
    page = open_viewer(browser_page, MODEL)
    wait_cost_known(page)
    set_budget(page, "0")
    page.select_option("#clip", "131_03")
    page.click("#play")
    page.wait_for_function("window.iikViewer.state.clip && window.iikViewer.state.clip.shown >= 3")
    since = page.evaluate("window.iikViewer.state.clip.startedAt")
    page.wait_for_function(f"window.iikViewer.stats.answers.some((r) => r.inputAt > {since} && !r.superseded)")
    during = page.evaluate(CANVAS)
    assert during["ratio"] == during["full"] * during["motion"]
    assert (during["width"], during["height"]) == full_size(during, during["motion"])
    same_positions(during["drawn"], during["answer"])
    page.click("#stop")
    rest = at_rest(page)
    assert (rest["width"], rest["height"]) == full_size(rest)
    browser_page.assert_clean()
