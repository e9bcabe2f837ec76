"""How the viewer draws a limb, against a real ``iik serve``: its joints and bones as two
instanced draws (not one draw per joint and bone), whose float32 instance matrices place the
joints where the server's answer puts them, while the positions the page reports stay the
answer's float64 values exactly.
"""
from __future__ import annotations

import numpy as np

from test_viewer import open_viewer, same_positions
from test_viewer_tracking import type_target

MODEL = "cmu/right_leg"

# Draw calls of one frame with some figures shown, and of one with them hidden (three.js counts them).
DRAWS = """(which) => { const v = window.iikViewer.view, info = v.renderer.info;
  const groups = which === "limb" ? [v.limb.group] : v.ghosts.map((g) => g.figure.group);
  v.renderer.render(v.scene, v.camera); const shown = info.render.calls;
  for (const g of groups) g.visible = false;
  v.renderer.render(v.scene, v.camera); const hidden = info.render.calls;
  for (const g of groups) g.visible = true;
  v.requestRender();
  return { shown, hidden, figures: groups.length, joints: v.limb.positions.length }; }"""


def test_the_limb_is_two_draws_placed_at_the_answer(browser_page, http):
    page = open_viewer(browser_page, MODEL)
    target = [2.0, -12.0, 4.0]
    type_target(page, target)
    expected = http.post(f"/v1/models/{MODEL}/solve", json={"target": target}).json()
    same_positions(page.evaluate("window.iikViewer.drawnLimb()"), expected["positions"])
    # What the GPU is given: float32, so equal to the answer within float32's precision.
    instances = np.array(page.evaluate("window.iikViewer.drawnLimbInstances()"))
    scale = np.abs(np.array(expected["positions"])).max()
    np.testing.assert_allclose(instances, expected["positions"], rtol=0, atol=4 * np.finfo(np.float32).eps * scale)
    draws = page.evaluate(DRAWS, "limb")
    assert draws["joints"] == len(expected["positions"]) >= 4
    assert draws["shown"] - draws["hidden"] == 2, draws  # spheres and cylinders, whatever the joint count
    browser_page.assert_clean()


def test_ghosts_are_two_draws_each(browser_page, http):
    page = open_viewer(browser_page, MODEL)
    target = [0.0, -14.0, 0.0]
    type_target(page, target)
    page.click("#candidates")
    page.wait_for_function("window.iikViewer.drawnGhosts().length > 0")
    expected = http.post(f"/v1/models/{MODEL}/candidates", json={"target": target, "max_candidates": 6}).json()["candidates"]
    for drawn, candidate in zip(page.evaluate("window.iikViewer.drawnGhosts()"), expected, strict=True):
        same_positions(drawn, candidate["positions"])
    draws = page.evaluate(DRAWS, "ghosts")
    assert draws["figures"] == len(expected) >= 2
    assert draws["shown"] - draws["hidden"] == 2 * len(expected), draws
    browser_page.assert_clean()
