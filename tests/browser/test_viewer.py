"""The viewer in headless Chromium against a real ``iik serve``: choose a model, drag the target
with real mouse events, type a target, show and pick candidates, refine from the picked one,
play a clip. What the page draws is read back from its 3-D scene (``window.iikViewer``) and
compared with the server's own answer to the same request over REST.

Times (round trip, input to redraw) are printed, not asserted: speed is measured in bench/.
"""
from __future__ import annotations

import json
import time

import numpy as np
import pytest

READY = "window.iikViewer && window.iikViewer.ready"
IDLE = "(() => { const s = window.iikViewer.state; return !s.inFlight && !s.pending && s.redrawFrom === null; })()"
# The frame at rest after a drag is drawn: at full resolution (adaptive resolution lowers it while moving).
AT_REST = ("(() => { const v = window.iikViewer.view; return v.interactions.size === 0 && !v.renderPending "
           "&& v.renderer.getPixelRatio() === v.fullRatio; })()")
MIN_SPREAD = 8.0  # grey-level standard deviation of a canvas with the limb, grid and labels


def open_viewer(viewer, model: str | None = None):
    page = viewer.page
    page.goto(viewer.server_url + "/viewer" + (f"?model={model}" if model else ""))
    page.wait_for_function(READY, timeout=60_000)
    wait_answer(page, 1)
    return page


def wait_answer(page, solves: int) -> None:
    """Until the page has drawn at least ``solves`` answers and nothing is in flight."""
    page.wait_for_function(f"window.iikViewer.stats.solves >= {solves} && {IDLE}", timeout=30_000)


def same_positions(drawn, expected) -> None:
    assert drawn is not None, "the page draws no limb"
    np.testing.assert_allclose(np.array(drawn, dtype=float), np.array(expected, dtype=float), rtol=1e-12, atol=1e-12)


def most_out(frames) -> int:
    """The most WebSocket requests out at once, from the (direction, payload) frames in order."""
    out = most = 0
    for way, _ in frames:
        out += 1 if way == "sent" else -1
        most = max(most, out)
    return most


def shown_number(page, cell: str) -> str:
    return page.locator(f"#{cell}").inner_text().strip()


def print_times(page, what: str) -> None:
    stats = page.evaluate("({rtt: window.iikViewer.stats.rtt, redraw: window.iikViewer.stats.redraw})")
    rtt, redraw = np.median(stats["rtt"]), np.median(stats["redraw"])
    print(f"\n{what}: {len(stats['rtt'])} answers, solve round trip median {rtt:.2f} ms, "
          f"input to redraw median {redraw:.2f} ms (max {max(stats['redraw']):.2f} ms)")


def test_choose_model_and_drag_the_target(browser_page, http, screenshot, spread):
    page = open_viewer(browser_page)
    models = [m["id"] for m in http.get("/v1/models").json()["models"]]
    assert page.locator("#model option").all_inner_texts() and len(page.locator("#model option").all()) == len(models)

    page.select_option("#model", "deepmimic/right_leg")
    page.wait_for_function("window.iikViewer.state.model && window.iikViewer.state.model.id === 'deepmimic/right_leg'")
    page.wait_for_function(f"window.iikViewer.state.answer && {IDLE}")
    assert "right_hip" in page.locator("#model-info").inner_text()
    start_target = page.evaluate("window.iikViewer.state.answer.end_effector")
    solves_before = page.evaluate("window.iikViewer.stats.solves")
    frames_before = len(browser_page.sent_frames)

    handle = page.evaluate("window.iikViewer.targetScreen()")
    page.mouse.move(handle["x"], handle["y"])
    page.mouse.down()
    for step in range(1, 16):
        page.mouse.move(handle["x"] + 6 * step, handle["y"] - 4 * step)
        time.sleep(0.02)
    page.mouse.up()
    wait_answer(page, solves_before + 1)

    # A solve request for the dragged target went out over the WebSocket.
    sent = [json.loads(f) for f in browser_page.sent_frames[frames_before:]]
    solves = [m for m in sent if isinstance(m, dict) and m.get("op") == "solve" and m.get("model") == "deepmimic/right_leg"]
    assert solves, f"no solve request went out while dragging: {sent}"
    target = solves[-1]["target"]
    np.testing.assert_allclose(page.evaluate("window.iikViewer.state.answer.end_effector"),
                               page.evaluate("window.iikViewer.drawnLimb()")[-1], rtol=1e-12)
    assert np.linalg.norm(np.subtract(target, start_target)) > 0.01, "the drag did not move the target"

    # The limb drawn is the server's answer for that target.
    expected = http.post("/v1/models/deepmimic/right_leg/solve", json={"target": target}).json()
    same_positions(page.evaluate("window.iikViewer.drawnLimb()"), expected["positions"])
    assert float(shown_number(page, "n-error").split()[0]) == pytest.approx(expected["error"], rel=5e-3, abs=1e-9)
    assert shown_number(page, "n-neuron") == str(expected["neuron"])
    assert shown_number(page, "n-iterations") == "0"
    assert "ms" in shown_number(page, "n-rtt") and "ms" in shown_number(page, "n-redraw")
    print_times(page, "drag")

    page.wait_for_function(AT_REST)
    png = screenshot(page.locator("#view"), "viewer-solve-view.png", docs=False)
    assert spread(png) > MIN_SPREAD, "the 3-D view looks blank"
    screenshot(page, "viewer-solve.png")
    browser_page.assert_clean()


def test_typed_target_with_refine(browser_page, http):
    page = open_viewer(browser_page, "cmu/right_leg")
    page.check("#refine")
    wait_answer(page, 2)
    solves = page.evaluate("window.iikViewer.stats.solves")
    target = [2.0, -12.0, 3.0]
    for cell, value in zip(("#tx", "#ty", "#tz"), target):
        page.fill(cell, str(value))
    page.press("#tz", "Enter")
    wait_answer(page, solves + 1)
    expected = http.post("/v1/models/cmu/right_leg/solve", json={"target": target, "refine": True}).json()
    same_positions(page.evaluate("window.iikViewer.drawnLimb()"), expected["positions"])
    assert shown_number(page, "n-iterations") == str(expected["iterations"])
    assert "refined" in shown_number(page, "n-kind")

    # One typed solve at a time on an idle page: the round trip the page shows without a drag's
    # frames being drawn meanwhile (printed, not asserted).
    page.evaluate("window.iikViewer.stats.rtt.length = 0; window.iikViewer.stats.redraw.length = 0")
    for n in range(20):
        solves = page.evaluate("window.iikViewer.stats.solves")
        page.fill("#tx", str(2.0 + 0.05 * n))
        page.press("#tx", "Enter")
        wait_answer(page, solves + 1)
    print_times(page, "typed targets, refined")
    browser_page.assert_clean()


def topmost_label(page, count: int) -> int:
    """A candidate whose label is not covered by another at its centre (labels may overlap)."""
    for i in range(count):
        on_top = page.evaluate(
            """(i) => { const el = document.querySelector(`.ghost-label[data-candidate="${i}"]`);
                       const r = el.getBoundingClientRect();
                       return document.elementFromPoint(r.left + r.width / 2, r.top + r.height / 2) === el; }""", i)
        if on_top:
            return i
    pytest.fail("every candidate label is covered by another")


def test_candidates_pick_and_refine_from_here(browser_page, http, screenshot, spread):
    page = open_viewer(browser_page, "cmu/right_leg")
    target = [0.0, -14.0, 0.0]  # five distinct natural postures reach it
    for cell, value in zip(("#tx", "#ty", "#tz"), target):
        page.fill(cell, str(value))
    solves = page.evaluate("window.iikViewer.stats.solves")
    page.click("#go")
    wait_answer(page, solves + 1)

    page.click("#candidates")
    page.wait_for_function("window.iikViewer.drawnGhosts().length > 0")
    expected = http.post("/v1/models/cmu/right_leg/candidates", json={"target": target, "max_candidates": 6}).json()["candidates"]
    ghosts = page.evaluate("window.iikViewer.drawnGhosts()")
    assert len(ghosts) == len(expected) >= 2
    for drawn, candidate in zip(ghosts, expected):
        same_positions(drawn, candidate["positions"])
    assert page.locator(".ghost-label").count() == len(expected)
    assert "error" in page.locator(".ghost-label").first.inner_text()

    # Pick one by clicking its label in the 3-D view with the mouse.
    index = topmost_label(page, len(expected))
    box = page.locator(f'.ghost-label[data-candidate="{index}"]').bounding_box()
    page.mouse.click(box["x"] + box["width"] / 2, box["y"] + box["height"] / 2)
    page.wait_for_function(f"window.iikViewer.state.picked === {index}")
    same_positions(page.evaluate("window.iikViewer.drawnLimb()"), expected[index]["positions"])
    assert f"candidate #{index + 1}" in shown_number(page, "n-kind")
    assert page.locator(f'#candidate-list button[data-candidate="{index}"]').get_attribute("class") == "picked"
    png = screenshot(page.locator("#view"), "viewer-candidates.png")
    assert spread(png) > MIN_SPREAD

    # Refine from the picked posture: the server's refine from those dofs.
    solves = page.evaluate("window.iikViewer.stats.solves")
    page.click("#refine-here")
    wait_answer(page, solves + 1)
    refined = http.post("/v1/models/cmu/right_leg/refine",
                        json={"target": target, "dofs": expected[index]["dofs"]}).json()
    same_positions(page.evaluate("window.iikViewer.drawnLimb()"), refined["positions"])
    assert "refined from the picked posture" in shown_number(page, "n-kind")
    assert float(shown_number(page, "n-error").split()[0]) == pytest.approx(refined["error"], rel=5e-3, abs=1e-9)
    browser_page.assert_clean()


def test_a_clip_plays(browser_page, http, screenshot, spread):
    page = open_viewer(browser_page, "cmu/right_leg")
    # Its picture is taken while the clip plays: at full resolution, not the lowered one a slow
    # renderer draws a clip at (tests/browser/test_viewer_resolution.py tests that).
    page.evaluate("window.iikViewer.view.frameBudget = Infinity")
    names = page.locator("#clip option").all_inner_texts()
    assert names == [c["name"] for c in http.get("/viewer/clips", params={"model": "cmu/right_leg"}).json()["clips"]]
    page.select_option("#clip", "131_03")
    frames_before = len(browser_page.sent_frames)
    traffic_before = len(browser_page.frames)
    page.click("#play")
    page.wait_for_function("window.iikViewer.state.clip && window.iikViewer.state.clip.shown >= 0")
    time.sleep(1.0)
    now = page.evaluate("""(() => { const v = window.iikViewer, c = v.state.clip;
        return { shown: c.shown, frames: c.frames, drawn: v.drawnLimb(), captured: v.drawnCaptured(),
                 plotted: v.plotPoints(), info: document.getElementById('clip-info').textContent,
                 boxes: ['tx', 'ty', 'tz'].map((id) => Number(document.getElementById(id).value)) }; })()""")
    clip = http.get("/viewer/clips/131_03", params={"model": "cmu/right_leg"}).json()
    assert now["frames"] == clip["frames"] == 1102
    assert now["shown"] >= 10, f"only {now['shown']} frames streamed in a second"
    assert now["plotted"] >= now["shown"] - 1 > 0
    assert f"frame {now['shown'] + 1} / 1102" in now["info"]
    same_positions(now["captured"], clip["positions"][now["shown"]])
    # The target boxes show the frame drawn, not the clip's first target (to their 3 decimals).
    np.testing.assert_allclose(now["boxes"], clip["targets"][now["shown"]], atol=5e-4)
    expected = http.post("/v1/models/cmu/right_leg/solve", json={"target": clip["targets"][now["shown"]]}).json()
    same_positions(now["drawn"], expected["positions"])
    # Frames go out in order, several per message when the display is slower than the clip.
    streamed = [json.loads(f) for f in browser_page.sent_frames[frames_before:]]
    targets = [r["target"] for m in streamed if isinstance(m, list) for r in m]
    np.testing.assert_allclose(targets[: now["shown"] + 1], clip["targets"][: now["shown"] + 1], rtol=1e-12)
    assert most_out(browser_page.frames[traffic_before:]) == 1, "a clip message went out while another was in flight"
    print_times(page, f"clip ({now['shown'] + 1} frames in about a second)")

    png = screenshot(page.locator("#view"), "viewer-clip-view.png", docs=False)
    assert spread(png) > MIN_SPREAD
    screenshot(page, "viewer-clip.png")
    page.click("#stop")
    assert page.evaluate("window.iikViewer.state.clip") is None
    browser_page.assert_clean()


def test_the_clips_offered_are_those_of_the_models_skeleton(browser_page, http, clip_files):
    page = open_viewer(browser_page, "cmu/right_leg")
    offered = "window.iikViewer.state.clips && window.iikViewer.state.clips.model === '{}'"
    page.wait_for_function(offered.format("cmu/right_leg"))
    listed = [c["name"] for c in http.get("/viewer/clips").json()["clips"]]
    deepmimic = sorted(p.stem for p in clip_files[1].glob("*.bvh"))
    assert listed == ["131_03", *deepmimic]
    assert page.locator("#clip option").all_inner_texts() == ["131_03"]
    assert "1 of the 16 listed fit this model" in page.locator("#clip-info").inner_text()
    page.select_option("#model", "deepmimic/right_leg")
    page.wait_for_function(offered.format("deepmimic/right_leg"))
    assert page.locator("#clip option").all_inner_texts() == deepmimic
    assert page.locator("#play").is_enabled()
    browser_page.assert_clean()


def test_the_first_target_is_within_reach(browser_page, http):
    page = open_viewer(browser_page)
    models = http.get("/v1/models").json()["models"]
    for model in models:
        solves = page.evaluate("window.iikViewer.stats.solves")
        page.select_option("#model", model["id"])
        page.wait_for_function(f"window.iikViewer.state.model.id === {model['id']!r} "
                               f"&& window.iikViewer.stats.solves > {solves} && {IDLE}")
        answer = page.evaluate("window.iikViewer.state.answer")
        # The first target is the end effector of a posture inside the regions; unrefined, the answer
        # is the expected posture there, its end effector near the target, and drawn as answered.
        assert answer["reachable"] is True and answer["error"] <= 0.05 * model["limb_length"], (model["id"], answer["error"])
        same_positions(page.evaluate("window.iikViewer.drawnLimb()")[-1], answer["end_effector"])
        assert page.locator("#n-reachable").inner_text() == "yes"
    browser_page.assert_clean()
