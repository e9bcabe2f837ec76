"""The viewer's solve loop while the target is dragged, against a real ``iik serve``.

A second of dragging with real mouse events, then what the page shows and records is checked
against the WebSocket traffic Playwright captured on its own (the browser's DevTools events):
at most one solve is ever out, every round trip the page keeps belongs to one captured
request and answer, the figures shown are the last ones kept, and the limb drawn is the last
answer that arrived. No time is asserted (bench/bench_viewer.py measures them).
"""
from __future__ import annotations

import json
import math
import re
import statistics
import time

import numpy as np

from test_viewer import open_viewer, same_positions, wait_answer

MODEL = "cmu/right_leg"
DRAG_SECONDS = 1.0
MIN_MOVES = 15  # on a loaded machine a second holds only a few of Playwright's mouse moves


def drag_in_circles(page, seconds: float) -> int:
    """Hold the target and move the mouse round a small loop for ``seconds``, and at least
    ``MIN_MOVES`` times; the moves made."""
    handle = page.evaluate("window.iikViewer.targetScreen()")
    page.mouse.move(handle["x"], handle["y"])
    page.mouse.down()
    moves, started = 0, time.monotonic()
    while time.monotonic() - started < seconds or moves < MIN_MOVES:
        angle = 0.25 * moves
        page.mouse.move(handle["x"] + 50 * math.sin(angle), handle["y"] + 35 * math.sin(1.3 * angle))
        moves += 1
    page.mouse.up()
    return moves


def shown_times(text: str) -> tuple[float, float]:
    """'1.23 ms · median 1.10' → (1.23, 1.10)."""
    found = re.fullmatch(r"([\d.]+) ms · median ([\d.]+)", text.strip())
    assert found, f"unexpected time shown: {text!r}"
    return float(found.group(1)), float(found.group(2))


def shown_as(shown: float, value: float) -> bool:
    """``value`` written with two decimals (the page's toFixed(2)) reads as ``shown``."""
    return abs(shown - value) <= 0.005 + 1e-9


def test_a_drag_keeps_one_solve_in_flight_and_shows_each_round_trip(browser_page):
    page = open_viewer(browser_page, MODEL)
    first_frame = len(browser_page.frames)
    moves = drag_in_circles(page, DRAG_SECONDS)
    page.wait_for_function("window.iikViewer.state.dragging === false")
    wait_answer(page, 1)

    # The traffic as the browser reported it: solves only, each answered before the next went out.
    traffic = [(way, json.loads(payload)) for way, payload in browser_page.frames[first_frame:]]
    out = 0
    for way, message in traffic:
        assert isinstance(message, dict), f"an array message during a drag: {message}"
        if way == "sent":
            assert message["op"] == "solve" and message["model"] == MODEL, message
            out += 1
            assert out == 1, "a solve went out while another was in flight"
        else:
            out -= 1
            assert out == 0 and "result" in message, message
    sent = [m for way, m in traffic if way == "sent"]
    answers = [m for way, m in traffic if way == "received"]
    assert out == 0 and len(sent) == len(answers) >= 10, f"{len(sent)} solves for {moves} mouse moves"
    assert [a["id"] for a in answers] == [m["id"] for m in sent]
    assert len(sent) <= moves + 1  # moves are coalesced, never multiplied
    assert page.evaluate("window.iikViewer.mostInFlight") == 1

    # The page's records of those answers: one per captured request, in order, with its times.
    kept = page.evaluate("window.iikViewer.stats.answers")
    records = {r["id"]: r for r in kept if r["id"] is not None}
    dragged = [records.get(m["id"]) for m in sent]
    assert all(dragged), f"answers without a record: {[m['id'] for m, r in zip(sent, dragged) if not r]}"
    for before, after in zip(dragged, dragged[1:]):
        assert after["sentAt"] >= before["receivedAt"], "the page sent before the previous answer came"
    for r in dragged:
        assert r["rtt"] > 0 and r["rtt"] == r["receivedAt"] - r["sentAt"]
        assert r["inputAt"] <= r["sentAt"] < r["receivedAt"]
    # Each frame draws the newest answer; one replaced before any frame drew it has no redraw.
    drawn = [r for r in dragged if not r["superseded"]]
    assert not dragged[-1]["superseded"], "the last answer was not drawn"
    for r in drawn:
        assert r["receivedAt"] <= r["drawnAt"] and r["redraw"] == r["drawnAt"] - r["inputAt"] >= r["rtt"]
    assert all(r["drawnAt"] is None and r["redraw"] is None for r in dragged if r["superseded"])

    # The figures shown are the last answer's, beside the median of the kept ones.
    stats = page.evaluate("({rtt: window.iikViewer.stats.rtt, redraw: window.iikViewer.stats.redraw})")
    assert stats["rtt"][-len(dragged):] == [r["rtt"] for r in dragged]
    assert stats["redraw"][-len(drawn):] == [r["redraw"] for r in drawn]
    rtt, rtt_median = shown_times(page.locator("#n-rtt").inner_text())
    redraw, redraw_median = shown_times(page.locator("#n-redraw").inner_text())
    assert shown_as(rtt, dragged[-1]["rtt"]) and shown_as(redraw, dragged[-1]["redraw"])
    assert shown_as(rtt_median, sorted(stats["rtt"])[len(stats["rtt"]) // 2])
    assert shown_as(redraw_median, sorted(stats["redraw"])[len(stats["redraw"]) // 2])

    # The limb drawn is the last answer that arrived, and it answers where the mouse let go.
    same_positions(page.evaluate("window.iikViewer.drawnLimb()"), answers[-1]["result"]["positions"])
    np.testing.assert_allclose(sent[-1]["target"], page.evaluate("window.iikViewer.view.targetPosition()"), rtol=1e-12)
    print(f"\ndrag: {moves} mouse moves, {len(sent)} solves; page round trip median "
          f"{statistics.median(r['rtt'] for r in dragged):.2f} ms, input to redraw median "
          f"{statistics.median(r['redraw'] for r in drawn):.2f} ms ({len(dragged) - len(drawn)} answers superseded)")
    browser_page.assert_clean()


def test_a_picked_candidate_adds_no_round_trip(browser_page):
    page = open_viewer(browser_page, MODEL)
    page.click("#candidates")
    page.wait_for_function("window.iikViewer.drawnGhosts().length > 1")
    before = page.evaluate("window.iikViewer.stats.rtt.length")
    shown = page.locator("#n-rtt").inner_text()
    page.click('#candidate-list button[data-candidate="1"]')
    page.wait_for_function("window.iikViewer.state.picked === 1")
    wait_answer(page, 1)
    assert page.evaluate("window.iikViewer.stats.rtt.length") == before
    assert page.locator("#n-rtt").inner_text() == shown  # still the last request's
    assert all(r > 0 for r in page.evaluate("window.iikViewer.stats.rtt"))
    browser_page.assert_clean()
