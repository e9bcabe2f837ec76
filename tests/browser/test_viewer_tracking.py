"""The viewer's v1.1 toggles in headless Chromium: tracking, orientation and hint.

Each drawn answer is compared with the server's HTTP answer to the same request: a tracked
answer with ``previous`` set to the page's previous answer (the contract: a WebSocket track
answers as if its last dofs were sent as ``previous``), a 6-DOF one with the same orientation
and hint. The clip test plays the same clip stateless, then tracked, and compares the two
plots' largest per-frame joint rotation change over the frames both reached.
"""
from __future__ import annotations

import json
import time

import numpy as np

from test_viewer import open_viewer, same_positions, shown_number, wait_answer

MODEL = "cmu/right_leg"


def type_target(page, target) -> None:
    solves = page.evaluate("window.iikViewer.stats.solves")
    for cell, value in zip(("#tx", "#ty", "#tz"), target):
        page.fill(cell, str(value))
    page.press("#tz", "Enter")
    wait_answer(page, solves + 1)


def test_toggles_are_offered_when_the_server_has_them(browser_page):
    page = open_viewer(browser_page, MODEL)
    for box in ("#track", "#orient", "#use-hint"):
        assert page.is_enabled(box), f"{box} is disabled although the server answers with v1.1 fields"
    browser_page.assert_clean()


def test_tracking_a_dragged_target(browser_page, http):
    page = open_viewer(browser_page, MODEL)
    page.check("#track")
    wait_answer(page, 2)
    previous = page.evaluate("window.iikViewer.state.answer")
    frames_before = len(browser_page.sent_frames)
    target = [1.0, -13.5, 3.0]
    type_target(page, target)
    sent = [json.loads(f) for f in browser_page.sent_frames[frames_before:]]
    assert sent[-1]["track"] == "viewer-drag" and "reset" not in sent[-1]
    answer = page.evaluate("window.iikViewer.state.answer")
    assert answer["tracked"] is True and answer["refined"] is True
    assert "tracked" in shown_number(page, "n-kind")
    expected = http.post(f"/v1/models/{MODEL}/solve", json={"target": target, "previous": previous["dofs"]}).json()
    assert expected["tracked"] is True
    same_positions(page.evaluate("window.iikViewer.drawnLimb()"), expected["positions"])
    browser_page.assert_clean()


def test_orientation_and_hint(browser_page, http):
    page = open_viewer(browser_page, MODEL)
    page.check("#refine")
    wait_answer(page, 2)
    page.check("#orient")
    page.click("#orient-current")  # the current answer's foot orientation
    orientation = [float(page.input_value(c)) for c in ("#ow", "#ox", "#oy", "#oz")]
    page.check("#use-hint")
    hint = [0.0, -7.0, 6.0]
    for cell, value in zip(("#hx", "#hy", "#hz"), hint):
        page.fill(cell, str(value))
        page.dispatch_event(cell, "change")
    target = [0.5, -13.0, 3.5]
    type_target(page, target)
    expected = http.post(f"/v1/models/{MODEL}/solve", json={
        "target": target, "refine": True, "orientation": orientation, "hint": hint}).json()
    same_positions(page.evaluate("window.iikViewer.drawnLimb()"), expected["positions"])
    shown = shown_number(page, "n-orientation")
    assert shown.endswith("°") and float(shown[:-1]) == round(expected["orientation_error_deg"], 2)
    assert page.evaluate("window.iikViewer.hintShown()") == hint
    browser_page.assert_clean()


def play_for_a_second(page, tracked: bool) -> dict:
    page.set_checked("#track", tracked)
    page.select_option("#clip", "131_03")
    page.click("#play")
    page.wait_for_function("window.iikViewer.state.clip && window.iikViewer.state.clip.shown >= 0")
    time.sleep(1.0)
    answer = page.evaluate("window.iikViewer.state.answer")
    page.click("#stop")
    return answer


def test_stateless_and_tracked_clip_streaming_compared(browser_page, screenshot):
    page = open_viewer(browser_page, MODEL)
    stateless = play_for_a_second(page, tracked=False)
    tracked = play_for_a_second(page, tracked=True)
    assert not stateless.get("tracked") and tracked["tracked"] is True
    series = page.evaluate("window.iikViewer.plotSeries()")
    assert series["previous"]["label"] == "stateless" and series["current"]["label"] == "tracked"
    n = min(len(series["previous"]["values"]), len(series["current"]["values"]))
    assert n >= 10
    legend = page.locator("#plot-legend").inner_text()
    assert "tracked: max" in legend and "stateless: max" in legend
    worst_stateless = max(series["previous"]["values"][:n])
    worst_tracked = max(series["current"]["values"][:n])
    print(f"\nlargest joint rotation change per frame over {n} frames of 131_03: "
          f"stateless {worst_stateless:.1f} deg, tracked {worst_tracked:.1f} deg")
    assert worst_tracked < worst_stateless
    screenshot(page.locator("#plot").locator(".."), "viewer-tracking.png")
    browser_page.assert_clean()
