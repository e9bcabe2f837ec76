"""The viewer on models trained on other skeletons than the shipped ones, against a real server.

This module starts its own ``iik serve`` (its ``server`` and ``http`` fixtures replace the
session's) on a models directory that holds only models the module trains with ``iik train``
from ``../shared/mocap/deepmimic/``:

- ``mine/arm``: the right arm, ``right_shoulder → right_elbow → End Site``;
- ``mine/neck``: ``chest → neck → End Site``, which points up: the point below the first joint
  whose nearest posture the page starts from is out of its reach;
- ``own/arm``: the same arm on the same motions with every joint renamed (``own_right_elbow``):
  a skeleton of its own, which no listed clip has.

Its clip list is the session's (the CMU clip ``131_03`` and the DeepMimic folder) plus
``swapped.bvh``, a copy of the DeepMimic walk that a test replaces while the page is open.
"""
from __future__ import annotations

import os
import re
import shutil
import subprocess
from pathlib import Path

import httpx
import numpy as np
import pytest

from test_viewer import IDLE, open_viewer, same_positions

DEEPMIMIC = Path(__file__).resolve().parents[3] / "shared" / "mocap" / "deepmimic"
TRAINED = {  # model id -> (chain, end effector, whether its joints are renamed)
    "mine/arm": ("right_shoulder,right_elbow", "end-site", False),
    "mine/neck": ("chest,neck", "end-site", False),
    "own/arm": ("own_right_shoulder,own_right_elbow", "end-site", True),
}
BELOW = (0.0, -0.7, 0.15)  # × limb length: the point whose nearest posture the page starts from


def renamed(text: str) -> str:
    """The BVH text with every joint named ``own_<name>``: another skeleton, the same motion."""
    return re.sub(r"^(\s*(?:ROOT|JOINT)\s+)(\S+)", r"\1own_\2", text, flags=re.MULTILINE)


@pytest.fixture(scope="module")
def custom_root(tmp_path_factory, clip_files, serving):
    root = tmp_path_factory.mktemp("custom")
    own_clips = root / "own-skeleton"
    own_clips.mkdir()
    for path in sorted(DEEPMIMIC.glob("*.bvh")):
        (own_clips / path.name).write_text(renamed(path.read_text()))
    models = root / "models"
    iik = serving.iik_command()
    for model_id, (chain, end, own) in TRAINED.items():
        skeleton, limb = model_id.split("/")
        files = sorted((own_clips if own else DEEPMIMIC).glob("*.bvh"))
        done = subprocess.run([*iik, "train", *map(str, files), "--skeleton", skeleton, "--limb", limb,
                               "--chain", chain, "--end-effector", end, "--models-dir", str(models)],
                              capture_output=True, text=True, timeout=600, cwd=root)
        assert done.returncode == 0, f"iik train {model_id} failed:\n{done.stderr}"
    shutil.copy(DEEPMIMIC / "walk.bvh", root / "swapped.bvh")
    return root


@pytest.fixture(scope="module")
def server(custom_root, clip_files, serving, request):
    clips = [*clip_files, custom_root / "swapped.bvh"]
    started = serving.start_server(custom_root / "models", custom_root / "server.log",
                                   env={"IIK_VIEWER_CLIPS": os.pathsep.join(map(str, clips))})
    try:
        yield started
    finally:
        serving.stop_server(started)
        if request.session.testsfailed:
            print(f"\n----- iik serve log ({started.log_path}) -----\n{started.log()}")


@pytest.fixture(scope="module")
def http(server):
    with httpx.Client(base_url=server.url, timeout=60) as client:
        yield client


def choose(page, model_id: str) -> None:
    """Choose a model in the page and wait until its first answer is drawn and its clips listed."""
    solves = page.evaluate("window.iikViewer.stats.solves")
    page.select_option("#model", model_id)
    page.wait_for_function(
        f"""(() => {{ const s = window.iikViewer.state;
             return s.model && s.model.id === {model_id!r} && s.clips && s.clips.model === {model_id!r}
                    && window.iikViewer.stats.solves > {solves} && s.answer; }})()""")
    page.wait_for_function(IDLE)


def test_only_the_trained_models_are_served(http):
    assert sorted(m["id"] for m in http.get("/v1/models").json()["models"]) == sorted(TRAINED)


def test_the_first_target_is_within_reach(browser_page, http):
    page = open_viewer(browser_page, "mine/arm")
    for model_id in TRAINED:
        if page.evaluate("window.iikViewer.state.model.id") != model_id:
            choose(page, model_id)
        answer = page.evaluate("window.iikViewer.state.answer")
        target = page.evaluate("window.iikViewer.view.targetPosition()")
        length = http.get(f"/v1/models/{model_id}").json()["limb_length"]
        # The target is the end effector of a posture inside the regions (for the neck, the one
        # nearest a point it cannot reach: the edge of its reach, where the unrefined expected
        # posture of the few neurons near it is far off); the page shows what the server answers.
        assert answer["refined"] is False and answer["error"] <= length, (model_id, answer["error"])
        same_positions(page.evaluate("window.iikViewer.drawnLimb()")[-1], answer["end_effector"])
        expected = http.post(f"/v1/models/{model_id}/solve", json={"target": target}).json()
        assert expected["reachable"] == answer["reachable"] and expected["neuron"] == answer["neuron"]
        refined = http.post(f"/v1/models/{model_id}/solve", json={"target": target, "refine": True}).json()
        assert refined["reachable"] is True, (model_id, refined["error"])  # within reach
        same_positions(page.evaluate("window.iikViewer.drawnLimb()"), expected["positions"])
        assert page.locator("#n-reachable").inner_text().startswith("yes" if answer["reachable"] else "no")
        # Where the reach grid misses the edge of the reach (the neck), the status says what the
        # unrefined answer says (plain and refined reach still disagree there).
        assert ("out of reach" in page.locator("#status").inner_text()) == (not answer["reachable"])
    # That point itself is out of the neck's reach: a first target put there would be too.
    length = http.get("/v1/models/mine/neck").json()["limb_length"]
    below = http.post("/v1/models/mine/neck/solve", json={"target": [v * length for v in BELOW]}).json()
    assert below["reachable"] is False
    browser_page.assert_clean()


def clip_names(page) -> list[str]:
    return page.locator("#clip option").evaluate_all("options => options.map(o => o.value)")


def test_the_clip_list_offers_the_clips_of_the_models_chain(browser_page, http):
    page = open_viewer(browser_page, "mine/arm")
    page.wait_for_function("window.iikViewer.state.clips && window.iikViewer.state.clips.model === 'mine/arm'")
    listed = [c["name"] for c in http.get("/viewer/clips").json()["clips"]]
    deepmimic = sorted(p.stem for p in DEEPMIMIC.glob("*.bvh"))
    # The DeepMimic clips (and the copy of one) have the arm; the CMU clip has not.
    assert clip_names(page) == [*deepmimic, "swapped"]
    assert "131_03" in listed and "131_03" not in clip_names(page)
    assert page.locator("#play").is_enabled()
    assert f"{len(deepmimic) + 1} of the {len(listed)} listed fit" in page.locator("#clip-info").inner_text()

    # An offered clip plays: the captured arm drawn is the clip route's frame. Looped, so that
    # it is still playing when it is stopped.
    page.check("#loop")
    page.select_option("#clip", "walk")
    page.click("#play")
    page.wait_for_function("window.iikViewer.state.clip && window.iikViewer.state.clip.shown >= 2")
    now = page.evaluate("(() => { const v = window.iikViewer; return { shown: v.state.clip.shown, captured: v.drawnCaptured() }; })()")
    clip = http.get("/viewer/clips/walk", params={"model": "mine/arm"}).json()
    same_positions(now["captured"], clip["positions"][now["shown"]])
    page.click("#stop")

    # A skeleton no listed clip has: nothing is offered, and the page says why.
    choose(page, "own/arm")
    info = page.locator("#clip-info")
    assert page.locator("#play").is_disabled() and page.locator("#clip").is_disabled()
    assert clip_names(page) == [""]
    assert "No listed clip fits own/arm" in info.inner_text()
    assert f"none of the {len(listed)} listed clips has its chain own_right_shoulder → own_right_elbow" in info.inner_text()
    assert "warn" in info.get_attribute("class")

    # Back on a model the clips fit: offered again.
    choose(page, "mine/arm")
    assert clip_names(page) == [*deepmimic, "swapped"] and page.locator("#play").is_enabled()
    assert "warn" not in (info.get_attribute("class") or "")
    browser_page.assert_clean()


def test_a_clip_replaced_after_it_was_listed(browser_page, custom_root):
    swapped = custom_root / "swapped.bvh"
    original = swapped.read_text()
    page = open_viewer(browser_page, "mine/arm")
    page.wait_for_function("window.iikViewer.state.clips && window.iikViewer.state.clips.model === 'mine/arm'")
    page.select_option("#clip", "swapped")
    try:
        # Now of the own skeleton: playing it on the arm is refused, in the status line.
        swapped.write_text(renamed(original))
        page.click("#play")
        page.wait_for_function("document.getElementById('status').classList.contains('error')")
        status = page.locator("#status").inner_text()
        assert "clip swapped cannot drive mine/arm" in status and "right_shoulder" in status, status
        assert "Traceback" not in status and str(custom_root) not in status
        assert page.evaluate("window.iikViewer.state.clip") is None
        # The lists are made again from the file as it is now.
        choose(page, "own/arm")
        assert clip_names(page) == ["swapped"] and page.locator("#play").is_enabled()
        choose(page, "mine/arm")
        assert "swapped" not in clip_names(page)
    finally:
        swapped.write_text(original)
    choose(page, "own/arm")
    assert clip_names(page) == [""]
    # A refused clip is the server's 422, which the browser reports as a failed resource.
    browser_page.errors = [e for e in browser_page.errors if "status of 422" not in e]
    browser_page.assert_clean()
