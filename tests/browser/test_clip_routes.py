"""``/viewer``, its assets and the clip routes over HTTP, against the real server.

The clip list is the one the browser fixtures set: ``IIK_VIEWER_CLIPS`` names one CMU file
(listed by its stem) and the DeepMimic folder (its files by their path inside it).
"""
from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np

from iik_core.bvh import read_bvh
from iik_core.model_file import load_model
from iik_core.skeleton import Limb

PROJECT = Path(__file__).resolve().parents[2]
STATIC = PROJECT / "service" / "viewer" / "static"


def test_the_page_and_every_asset_are_served(http):
    page = http.get("/viewer")
    assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")
    assert http.get("/viewer/", follow_redirects=True).url.path == "/viewer"
    for path in sorted(p for p in STATIC.rglob("*") if p.is_file()):
        rel = path.relative_to(STATIC).as_posix()
        answer = http.get(f"/viewer/static/{rel}")
        assert answer.status_code == 200, rel
        assert answer.content == path.read_bytes(), rel
        if rel.endswith(".js"):
            assert answer.headers["content-type"].startswith("text/javascript"), rel
    assert (STATIC / "vendor" / "three" / "LICENSE").read_text().startswith("The MIT License")


def test_the_page_loads_nothing_from_elsewhere():
    # Our own files name no outside address (the vendored library is checked in the browser).
    own = [STATIC / "index.html", STATIC / "viewer.css", *sorted((STATIC / "js").glob("*.js"))]
    for path in own:
        found = re.findall(r"(?:https?:)?//[a-z0-9.-]+\.[a-z]{2,}", path.read_text())
        assert not found, f"{path.name} names {found}"


def test_asset_names_are_a_list_not_a_path(http):
    for name in ("../routes/viewer.py", "..%2F..%2Fapp.py", "nothing.js", "../../../../etc/passwd"):
        answer = http.get(f"/viewer/static/{name}")
        assert answer.status_code == 404, name
        assert answer.json()["error"]["code"] in ("not_found",), name


def test_clip_list_follows_the_setting(http, clip_files):
    names = [c["name"] for c in http.get("/viewer/clips").json()["clips"]]
    folder = sorted(p.relative_to(clip_files[1]).with_suffix("").as_posix() for p in clip_files[1].rglob("*.bvh"))
    assert names == ["131_03", *folder]


def test_a_clip_on_a_model_is_the_captured_motion(http, clip_files):
    answer = http.get("/viewer/clips/131_03", params={"model": "cmu/right_leg"})
    assert answer.status_code == 200, answer.text
    body = answer.json()
    motion = read_bvh(clip_files[0])
    model = load_model(PROJECT / "models" / "cmu" / "right_leg.iikm")
    limb = Limb.from_motion(motion, model.limb.joint_names, model.limb.end_effector)
    expected = model.limb.replay(limb, limb.raw_dofs(motion))  # the clip's rotations on the model's bones
    assert body["clip"] == "131_03" and body["model"] == "cmu/right_leg"
    assert body["frames"] == motion.n_frames == len(body["positions"]) == len(body["targets"])
    assert body["frame_time"] == motion.frame_time
    np.testing.assert_allclose(body["positions"], expected, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(body["targets"], expected[:, -1, :], rtol=1e-12, atol=1e-12)
    # The model's actor: the same frames as the clip's own bones give.
    np.testing.assert_allclose(body["positions"], limb.forward(limb.raw_dofs(motion)), atol=1e-9)


def test_a_folder_clip_on_its_own_skeleton(http):
    body = http.get("/viewer/clips/walk", params={"model": "deepmimic/right_leg"}).json()
    assert body["frames"] == 39 and len(body["positions"][0]) == 4


def test_clip_errors_name_the_problem(http):
    cases = {
        ("/viewer/clips/nothing", "cmu/right_leg"): (404, "unknown_clip", "nothing"),
        ("/viewer/clips/../../etc/passwd", "cmu/right_leg"): (404, None, None),
        ("/viewer/clips/%2E%2E%2Fcmu%2F131_01", "cmu/right_leg"): (404, "unknown_clip", "131_01"),
        ("/viewer/clips/131_03", "cmu/no_such_limb"): (404, "unknown_model", "cmu/no_such_limb"),
        ("/viewer/clips/walk", "cmu/right_leg"): (422, "clip_not_playable", "RightHip"),
        ("/viewer/clips/131_03", "deepmimic/right_leg"): (422, "clip_not_playable", "right_hip"),
    }
    for (path, model), (status, code, named) in cases.items():
        answer = http.get(path, params={"model": model})
        assert answer.status_code == status, (path, model, answer.text)
        if code:
            error = answer.json()["error"]
            assert error["code"] == code and named in error["message"], (path, error)
            assert "/shared/" not in error["message"], "an error shows a path on the server"
    missing = http.get("/viewer/clips/131_03")
    assert missing.status_code == 422 and "model" in missing.json()["error"]["message"]


def test_the_clip_setting_is_read_as_documented(tmp_path, clip_files, caplog):
    from service.viewer.clips import DEV_CLIPS, ENV, ClipLibrary

    (tmp_path / "one").mkdir()
    (tmp_path / "one" / "a.bvh").write_text("")
    (tmp_path / "one" / "deeper").mkdir()
    (tmp_path / "one" / "deeper" / "b.bvh").write_text("")
    (tmp_path / "a.bvh").write_text("")  # the same name as one/a: listed once, the first wins
    (tmp_path / "notes.txt").write_text("")
    value = os.pathsep.join([str(tmp_path / "one"), str(tmp_path / "a.bvh"), str(tmp_path / "notes.txt"),
                      str(tmp_path / "missing"), str(clip_files[0])])
    with caplog.at_level("WARNING", logger="iik.service"):
        library = ClipLibrary.from_env({ENV: value})
    assert library.names == ["a", "deeper/b", "131_03"]
    assert library.path("a") == tmp_path / "one" / "a.bvh"
    assert library.path("../one/a") is None
    logged = caplog.text
    assert "notes.txt is neither a folder nor a .bvh file" in logged and "missing" in logged
    assert "clip name a is taken" in logged
    assert ClipLibrary.from_env({ENV: ""}).names == []
    default = ClipLibrary.from_env({})
    assert DEV_CLIPS.is_dir() and "cmu/131_03" in default.names


def test_the_clips_of_a_model_are_those_that_can_drive_it(http, clip_files):
    listed = [c["name"] for c in http.get("/viewer/clips").json()["clips"]]
    deepmimic = sorted(p.relative_to(clip_files[1]).with_suffix("").as_posix() for p in clip_files[1].rglob("*.bvh"))
    for model, expected in {"cmu/right_leg": ["131_03"], "cmu/left_arm": ["131_03"], "deepmimic/right_leg": deepmimic}.items():
        for _ in range(2):  # the second answer comes from what the first one learnt
            body = http.get("/viewer/clips", params={"model": model}).json()
            assert body == {"clips": [{"name": n} for n in expected], "model": model,
                            "left_out": len(listed) - len(expected)}, model
        for name in expected:
            assert http.get(f"/viewer/clips/{name}", params={"model": model}).status_code == 200, (name, model)
        refused = next(n for n in listed if n not in expected)
        assert http.get(f"/viewer/clips/{refused}", params={"model": model}).status_code == 422, (refused, model)
    unknown = http.get("/viewer/clips", params={"model": "cmu/no_such_limb"})
    assert unknown.status_code == 404 and unknown.json()["error"]["code"] == "unknown_model"


def test_a_clips_fit_is_the_rule_playing_applies(tmp_path):
    # Every capture file beside the project against every shipped model: a clip is offered to a
    # model exactly when the whole file can drive it (the list reads only each file's head).
    from iik_core.bvh import BVHError
    from service.viewer.clips import ClipLibrary, _clip_limb, clips_for

    library = ClipLibrary.from_env({"IIK_VIEWER_CLIPS": str(PROJECT.parent / "shared" / "mocap")})
    motions = {name: read_bvh(path) for name, path in library.paths.items()}
    offered_somewhere = set()
    for path in sorted((PROJECT / "models").glob("*/*.iikm")):
        model = load_model(path)
        model_id = f"{path.parent.name}/{path.stem}"
        expected = []
        for name, motion in motions.items():
            try:
                _clip_limb(motion, name, model.limb)
                expected.append(name)
            except BVHError:
                pass
        assert clips_for(library, model_id, model.limb) == expected, model_id
        offered_somewhere.update(expected)
    # Clips of other skeletons are left out; other Euler orders and other actors' bones are offered.
    assert offered_somewhere and "variants/131_02_order" in offered_somewhere
    assert "variants/131_02_tall" in offered_somewhere and "cmu/131_03" in offered_somewhere
    cmu = load_model(PROJECT / "models" / "cmu" / "right_leg.iikm")
    assert not [name for name in clips_for(library, "cmu/right_leg", cmu.limb) if name.startswith("deepmimic/")]


def test_clip_files_that_cannot_be_read_are_offered_to_no_model(tmp_path, clip_files, caplog):
    from service.viewer.clips import ENV, ClipLibrary, clips_for

    walk = (clip_files[1] / "walk.bvh").read_text()
    motion_at = walk.index("MOTION")
    (tmp_path / "walk.bvh").write_text(walk)
    (tmp_path / "empty.bvh").write_text("")
    (tmp_path / "no_motion.bvh").write_text(walk[:motion_at])
    (tmp_path / "no_frames.bvh").write_text(walk[:motion_at] + "MOTION\nFrames: 0\nFrame Time: 0.0333\n")
    (tmp_path / "bad_first_frame.bvh").write_text(walk[:motion_at] + "MOTION\nFrames: 2\nFrame Time: 0.0333\n1 2 x\n")
    (tmp_path / "crlf.bvh").write_bytes(walk.replace("\n", "\r\n").encode())
    model = load_model(PROJECT / "models" / "deepmimic" / "right_leg.iikm")
    library = ClipLibrary.from_env({ENV: str(tmp_path)})
    with caplog.at_level("WARNING", logger="iik.service"):
        offered = clips_for(library, "deepmimic/right_leg", model.limb)
        assert clips_for(library, "deepmimic/right_leg", model.limb) == offered
    # A file with no frame still has the chain; playing it gives a clip of no frame.
    assert offered == ["crlf", "no_frames", "walk"]
    for name in ("empty", "no_motion", "bad_first_frame"):
        assert f"clip {name} (" in caplog.text and "offered to no model" in caplog.text, name
    assert caplog.text.count("clip empty (") == 1, "a file that cannot be read is reported once per version"
    # A replaced file is checked again.
    (tmp_path / "walk.bvh").write_text(walk.replace("right_hip", "hip_r"))
    assert "walk" not in clips_for(library, "deepmimic/right_leg", model.limb)
