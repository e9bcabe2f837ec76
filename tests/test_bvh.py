"""Tests for iik_core.bvh: the real clips beside the project, constructed layouts and every refusal."""

from __future__ import annotations

import hashlib
import re
from pathlib import Path

import numpy as np
import pytest

from iik_core.bvh import BVHError, Joint, Motion, parse_bvh, read_bvh

MOCAP = Path(__file__).resolve().parents[1].parent / "shared" / "mocap"
CMU_FILES = sorted((MOCAP / "cmu").glob("*.bvh"))
DEEPMIMIC_FILES = sorted((MOCAP / "deepmimic").glob("*.bvh"))

# The clips are part of the test set-up: their absence is a failure, not a reason to skip.
assert CMU_FILES, f"CMU clips not found under {MOCAP}"
assert DEEPMIMIC_FILES, f"DeepMimic clips not found under {MOCAP}"



def declared(path: Path) -> dict:
    """What the file says about itself, read with plain regular expressions (independent of the parser)."""
    text = path.read_text()
    head, motion = re.split(r"^\s*MOTION\s*$", text, maxsplit=1, flags=re.M)
    rows = [line.split() for line in motion.splitlines()[3:] if line.strip()]
    return {
        "names": re.findall(r"^\s*(?:ROOT|JOINT)\s+(\S+)", head, flags=re.M),
        "n_channels": sum(int(n) for n in re.findall(r"CHANNELS\s+(\d+)", head)),
        "frames": int(re.search(r"Frames:\s*(\d+)", motion).group(1)),
        "frame_time": float(re.search(r"Frame Time:\s*(\S+)", motion).group(1)),
        "first_row": [float(v) for v in rows[0]],
        "last_row": [float(v) for v in rows[-1]],
    }


# --- real data: CMU ---------------------------------------------------------


@pytest.fixture(scope="module")
def cmu01() -> Motion:
    path = MOCAP / "cmu" / "131_01.bvh"
    return read_bvh(path)


def test_cmu_skeleton_names_and_parents(cmu01: Motion) -> None:
    assert len(cmu01.joints) == 31
    assert [j.name for j in cmu01.joints] == declared(Path(cmu01.path))["names"]
    root = cmu01.joints[0]
    assert (root.name, root.parent) == ("Hips", -1)
    assert all(j.parent >= 0 for j in cmu01.joints[1:])
    assert cmu01.joints[cmu01.joint("RightHip").parent].name == "RHipJoint"
    assert cmu01.joint("RHipJoint").parent == 0
    assert cmu01.joint_index("RightHip") in cmu01.joint("RHipJoint").children
    for i, joint in enumerate(cmu01.joints):
        assert all(cmu01.joints[c].parent == i for c in joint.children)


def test_cmu_channel_orders_differ_per_joint(cmu01: Motion) -> None:
    hips = cmu01.joint("Hips")
    assert hips.channels == ("Xposition", "Yposition", "Zposition", "Zrotation", "Yrotation", "Xrotation")
    assert hips.position_columns.tolist() == [0, 1, 2]
    assert hips.rotation_columns.tolist() == [3, 4, 5]
    assert cmu01.joint("RightHip").channels == ("Zrotation", "Yrotation", "Xrotation")
    shoulder = cmu01.joint("RightShoulder")
    assert shoulder.channels == ("Zrotation", "Xrotation", "Yrotation")
    assert shoulder.rotation_channels == shoulder.channels
    first = shoulder.channel_index
    assert shoulder.rotation_columns.tolist() == [first, first + 1, first + 2]
    assert shoulder.position_columns.size == 0


def test_cmu_channel_columns_are_contiguous_in_file_order(cmu01: Motion) -> None:
    column = 0
    for joint in cmu01.joints:
        assert joint.channel_index == column
        column += len(joint.channels)
    assert column == cmu01.n_channels == 96


def test_cmu_offsets_on_oddly_indented_lines(cmu01: Motion) -> None:
    np.testing.assert_allclose(cmu01.joint("LeftShoulder").offset, [3.05381, 1.47088, -0.01697])
    np.testing.assert_allclose(cmu01.joint("LeftElbow").offset, [0.0, -4.25106, 0.0])
    np.testing.assert_allclose(cmu01.joint("RightHip").offset, [-1.18320, -1.64261, 0.71711])


def test_cmu_end_sites(cmu01: Motion) -> None:
    toe = cmu01.joint("RightToe")
    assert toe.end_site is not None and toe.end_site.shape == (3,)
    np.testing.assert_allclose(toe.end_site, [0.0, 0.0, 1.05076])
    assert toe.children == ()
    assert cmu01.joint("RightHip").end_site is None


@pytest.mark.parametrize("path", CMU_FILES, ids=lambda p: p.name)
def test_cmu_frames_match_the_file_text(path: Path) -> None:
    motion = read_bvh(path)
    header = declared(path)
    assert motion.frames.shape == (header["frames"], header["n_channels"])
    assert (motion.n_frames, motion.n_channels) == motion.frames.shape
    assert motion.frames.dtype == np.float64 and motion.frames.flags.c_contiguous
    np.testing.assert_array_equal(motion.frames[0], header["first_row"])
    np.testing.assert_array_equal(motion.frames[-1], header["last_row"])
    assert motion.frame_time == pytest.approx(0.0083333)
    assert motion.path == str(path)
    assert motion.sha256 == hashlib.sha256(path.read_bytes()).hexdigest()


def test_cmu_first_frame_spot_check(cmu01: Motion) -> None:
    # The first row of 131_01.bvh starts "5.2300 16.9002 -33.8986 -5.4029 9.8098 10.4956 0.0000".
    expected = [5.23, 16.9002, -33.8986, -5.4029, 9.8098, 10.4956, 0.0]
    np.testing.assert_array_equal(cmu01.frames[0, :7], expected)
    assert cmu01.n_frames == 994


# --- real data: DeepMimic ---------------------------------------------------


def test_deepmimic_has_fifteen_clips() -> None:
    assert len(DEEPMIMIC_FILES) == 15


@pytest.mark.parametrize("path", DEEPMIMIC_FILES, ids=lambda p: p.name)
def test_deepmimic_clip(path: Path) -> None:
    motion = read_bvh(path)
    header = declared(path)
    assert [j.name for j in motion.joints] == header["names"]
    assert motion.frames.shape == (header["frames"], header["n_channels"])
    assert motion.frame_time == header["frame_time"]
    np.testing.assert_array_equal(motion.frames[-1], header["last_row"])
    for hinge in ("right_knee", "left_knee", "right_elbow", "left_elbow"):
        assert motion.joint(hinge).channels == ("Zrotation",)
        assert motion.joint(hinge).rotation_columns.size == 1
    ankle = motion.joint("right_ankle")
    assert ankle.end_site is not None and ankle.end_site.shape == (3,)
    assert ankle.parent == motion.joint_index("right_knee")


def test_deepmimic_walk_end_site_value() -> None:
    motion = read_bvh(MOCAP / "deepmimic" / "walk.bvh")
    np.testing.assert_allclose(motion.joint("right_ankle").end_site, [0.1335, -0.0225, 0.0])
    np.testing.assert_allclose(motion.joint("right_elbow").end_site, [0.0, -0.258947, 0.0])


# --- constructed files: layouts that must be accepted -----------------------

# Uppercase/lowercase keywords and channels, tabs, runs of spaces, braces on keyword lines, a whole
# joint on one line, a 0-channel joint, position channels on a non-root joint, scientific notation.
ODD_LAYOUT = (
    "hierarchy\r\n"
    "ROOT  root {\r\n"
    "\tOFFSET\t1.5e0  -2E-1 .25   \r\n"
    "\tCHANNELS 3 XROTATION zrotation Yrotation\r\n"
    "\tJOINT slider{\r\n"
    "\t\toffset 0 1 0\r\n"
    "\t\tCHANNELS 4 Zposition xposition Yrotation Yposition\r\n"
    "\t\tEnd site { OFFSET 0 0 3 }\r\n"
    "\t}\r\n"
    "   JOINT   fixed\r\n"
    "   {\r\n"
    "\r\n"
    "      OFFSET 0 0 -1\r\n"
    "      CHANNELS 0\r\n"
    "      JOINT tip {OFFSET 1 1 1 CHANNELS 2 Yrotation Xrotation }\r\n"
    "   }   \r\n"
    "}\r\n"
    "MOTION\r\n"
    "Frames:   2\r\n"
    "Frame  Time:\t.0083333\r\n"
    "1 2 3   4\t5 6 7 1e-3 -2.5E+2\r\n"
    "\r\n"
    "10 20 30 40 50 60 70 80 90   \r\n"
)


def check_odd_layout(motion: Motion) -> None:
    assert [j.name for j in motion.joints] == ["root", "slider", "fixed", "tip"]
    assert [j.parent for j in motion.joints] == [-1, 0, 0, 2]
    assert [j.children for j in motion.joints] == [(1, 2), (), (3,), ()]
    assert [j.channel_index for j in motion.joints] == [0, 3, 7, 7]
    root, slider, fixed, tip = motion.joints
    assert root.channels == ("Xrotation", "Zrotation", "Yrotation")
    assert slider.channels == ("Zposition", "Xposition", "Yrotation", "Yposition")
    assert fixed.channels == () and tip.channels == ("Yrotation", "Xrotation")
    np.testing.assert_array_equal(root.offset, [1.5, -0.2, 0.25])
    np.testing.assert_array_equal(slider.end_site, [0.0, 0.0, 3.0])
    assert fixed.end_site is None and tip.end_site is None
    assert slider.position_columns.tolist() == [4, 6, 3]
    assert slider.rotation_channels == ("Yrotation",)
    assert slider.rotation_columns.tolist() == [5]
    assert root.position_columns.size == 0 and root.position_columns.dtype.kind == "i"
    assert tip.rotation_columns.tolist() == [7, 8]
    assert fixed.rotation_columns.size == 0
    assert motion.frames.shape == (2, 9)
    np.testing.assert_array_equal(motion.frames[0], [1, 2, 3, 4, 5, 6, 7, 0.001, -250.0])
    np.testing.assert_array_equal(motion.frames[1], np.arange(10, 100, 10))
    np.testing.assert_array_equal(motion.frames[:, slider.position_columns], [[5, 7, 4], [50, 70, 40]])
    assert motion.frame_time == pytest.approx(0.0083333)


@pytest.mark.parametrize(
    "text",
    [
        ODD_LAYOUT,
        ODD_LAYOUT.rstrip(),  # no final newline
        ODD_LAYOUT.replace("\r\n", "\n"),
        ODD_LAYOUT.replace("\r\n", "\r"),  # classic Mac line endings
        ODD_LAYOUT.replace("\r\n", "\n", 7),  # mixed endings, as in the CMU files
        "\ufeff" + ODD_LAYOUT,
        ODD_LAYOUT + "\n\n   \n",
    ],
    ids=["crlf", "no-final-newline", "lf", "cr", "mixed", "bom", "trailing-blank-lines"],
)
def test_odd_layout_is_accepted(text: str) -> None:
    check_odd_layout(parse_bvh(text))


def test_odd_layout_from_file(tmp_path: Path) -> None:
    path = tmp_path / "odd.bvh"
    path.write_bytes(ODD_LAYOUT.encode("ascii"))
    motion = read_bvh(path)
    check_odd_layout(motion)
    assert motion.path == str(path)
    assert motion.sha256 == hashlib.sha256(path.read_bytes()).hexdigest()


SMALL = """HIERARCHY
ROOT Hips
{
  OFFSET 0 0 0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
  JOINT Knee
  {
    OFFSET 0 -1 0
    CHANNELS 1 Xrotation
    End Site
    {
      OFFSET 0 -1 0
    }
  }
}
MOTION
Frames: 2
Frame Time: 0.5
1 2 3 4 5 6 7
8 9 10 11 12 13 14
"""


def test_small_file_values_and_api() -> None:
    motion = parse_bvh(SMALL)
    assert motion.path == "<string>"
    assert motion.sha256 == hashlib.sha256(SMALL.encode("utf-8")).hexdigest()
    assert (motion.n_frames, motion.n_channels, motion.frame_time) == (2, 7, 0.5)
    np.testing.assert_array_equal(motion.frames[:, 6], [7, 14])
    assert motion.joint("Knee") is motion.joints[1]
    assert isinstance(motion.joints[1], Joint)
    assert parse_bvh(SMALL, path="x.bvh", sha256="abc").sha256 == "abc"
    assert "Motion(" in repr(motion)


def test_unknown_joint_lists_known_joints() -> None:
    motion = parse_bvh(SMALL, path="clip.bvh")
    with pytest.raises(BVHError) as info:
        motion.joint_index("Elbow")
    message = str(info.value)
    assert message.startswith("clip.bvh: ") and '"Elbow"' in message
    assert "Hips, Knee" in message and "\n" not in message
    with pytest.raises(BVHError):
        motion.joint("Elbow")


def test_unknown_joint_list_is_truncated(cmu01: Motion) -> None:
    with pytest.raises(BVHError) as info:
        cmu01.joint("Tail")
    message = str(info.value)
    assert "Hips" in message and "31 joints" in message and "RThumb" not in message


def test_zero_frames() -> None:
    motion = parse_bvh(SMALL.replace("Frames: 2", "Frames: 0").split("1 2 3")[0])
    assert motion.frames.shape == (0, 7) and motion.frames.dtype == np.float64
    assert motion.n_frames == 0
    assert parse_bvh(SMALL.replace("Frames: 2", "Frames: 0").split("1 2 3")[0].rstrip()).n_frames == 0


def test_joint_names_with_spaces() -> None:
    motion = parse_bvh(SMALL.replace("JOINT Knee\n  {", "JOINT Left   Knee {"))
    assert motion.joints[1].name == "Left Knee"


def test_latin1_file(tmp_path: Path) -> None:
    path = tmp_path / "latin1.bvh"
    path.write_bytes(SMALL.replace("Knee", "Kn\u00e9e").encode("latin-1"))
    motion = read_bvh(path)
    assert motion.joints[1].name == "Kn\u00e9e"
    assert motion.sha256 == hashlib.sha256(path.read_bytes()).hexdigest()


def test_deep_hierarchy_does_not_recurse() -> None:
    depth = 3000
    opening = "".join(f"JOINT j{i}\n{{\nOFFSET 0 1 0\nCHANNELS 1 Zrotation\n" for i in range(depth))
    text = (
        "HIERARCHY\nROOT r\n{\nOFFSET 0 0 0\nCHANNELS 1 Zrotation\n" + opening + "}\n" * (depth + 1)
        + "MOTION\nFrames: 1\nFrame Time: 1\n" + " ".join(["0"] * (depth + 1)) + "\n"
    )
    motion = parse_bvh(text)
    assert len(motion.joints) == depth + 1 and motion.joints[-1].parent == depth - 1


# --- constructed files: every refusal ---------------------------------------


def rows(*counts: int) -> str:
    return "".join(" ".join(str(v) for v in range(1, n + 1)) + "\n" for n in counts)


def motion_part(frames: str = "2", frame_time: str = "0.5", data: str = rows(7, 7)) -> str:
    return SMALL.split("MOTION")[0] + f"MOTION\nFrames: {frames}\nFrame Time: {frame_time}\n" + data


BAD = {
    # name: (text, fragments the message must contain, line at fault or None)
    "empty": ("", ["empty file"], None),
    "whitespace-only": (" \n\t\r\n  ", ["empty file"], None),
    "missing-hierarchy": (SMALL.replace("HIERARCHY\n", ""), ["missing HIERARCHY", '"ROOT"'], 1),
    "motion-only": ("MOTION\nFrames: 0\nFrame Time: 1\n", ["missing HIERARCHY"], None),
    "missing-motion-keyword": (SMALL.replace("MOTION\n", ""), ["missing MOTION", '"Frames:"'], 16),
    "hierarchy-only": (SMALL.split("MOTION")[0], ["missing MOTION"], None),
    "missing-frames-line": (
        SMALL.replace("Frames: 2\n", ""), ['expected "Frames: <count>"', "Frame Time"], 17
    ),
    "missing-frame-time": (SMALL.replace("Frame Time: 0.5\n", ""), ['expected "Frame Time: <seconds>"'], 18),
    "ends-after-motion": (
        SMALL.split("MOTION")[0] + "MOTION\n", ['expected "Frames: <count>"', "end of the file"], None
    ),
    "truncated-rows": (motion_part("3"), ["truncated", "declares 3 frames", "only 2"], None),
    "truncated-mid-row": (
        motion_part("2", data=rows(7, 3)),
        ["truncated", "only 1 complete", "frame 2 at line 20", "3 of 7 values"],
        None,
    ),
    "truncated-no-rows": (motion_part("2", data=""), ["truncated", "only 0"], None),
    "more-frames-than-declared": (
        motion_part("1"), ["more frames than declared", "declares 1", "2 were found"], None
    ),
    "frames-zero-with-rows": (motion_part("0"), ["more frames than declared"], None),
    "short-row-in-middle": (
        motion_part("3", data=rows(7, 6, 7)), ["frame 2 has 6 values", "expected 7 values"], 20
    ),
    "long-row": (motion_part("2", data=rows(8, 7)), ["frame 1 has 8 values", "expected 7 values"], 19),
    "non-numeric": (motion_part(data="1 2 3 abc 5 6 7\n" + rows(7)), ['not a number: "abc"'], 19),
    "decimal-comma": (motion_part(data=rows(7) + "1 2,5 3 4 5 6 7\n"), ['"2,5"'], 20),
    "underscore-number": (motion_part(data=rows(7) + "1 2 3 4 5 6 1_0\n"), ['"1_0"'], 20),
    "nan": (motion_part(data="1 2 3 4 5 nan 7\n" + rows(7)), ['"nan"', "not finite"], 19),
    "inf": (motion_part(data=rows(7) + "1 2 3 4 5 6 -inf\n"), ['"-inf"', "not finite"], 20),
    "overflow": (motion_part(data=rows(7) + "1 2 3 4 5 6 1e999\n"), ["not finite"], 20),
    "channels-fewer-names": (SMALL.replace("CHANNELS 1 Xrotation", "CHANNELS 2 Xrotation"),
                             ["declares 2 channels but lists 1", '"Knee"'], 9),
    "channels-more-names": (SMALL.replace("CHANNELS 1 Xrotation", "CHANNELS 1 Xrotation Yrotation"),
                            ["declares 1 channel but lists 2"], 9),
    "unknown-channel": (SMALL.replace("CHANNELS 1 Xrotation", "CHANNELS 1 Wrotation"),
                        ['unknown channel name "Wrotation"'], 9),
    "repeated-channel": (SMALL.replace("CHANNELS 1 Xrotation", "CHANNELS 2 Xrotation xrotation"),
                         ["repeats Xrotation"], 9),
    "channel-count-not-integer": (SMALL.replace("CHANNELS 1 Xrotation", "CHANNELS one Xrotation"),
                                  ["non-negative integer count", '"one"'], 9),
    "unclosed-brace": (SMALL.replace("  }\n}\nMOTION", "  }\nMOTION"),
                       ["unbalanced braces", '"Hips" opened at line 2', "MOTION (line 15)"], None),
    "extra-closing-brace": (SMALL.replace("}\nMOTION", "}\n}\nMOTION"), ["unbalanced braces", '"}"'], 16),
    "missing-offset": (SMALL.replace("    OFFSET 0 -1 0\n    CHANNELS", "    CHANNELS"),
                       ['expected OFFSET of joint "Knee"', 'got "CHANNELS"'], 8),
    "misspelt-offset": (SMALL.replace("  OFFSET 0 0 0", "  OFSET 0 0 0"), ["expected OFFSET", '"OFSET"'], 4),
    "offset-two-numbers": (SMALL.replace("OFFSET 0 -1 0\n    CHANNELS", "OFFSET 0 -1\n    CHANNELS"),
                           ["expects 3 numbers", '"CHANNELS"'], 9),
    "offset-not-a-number": (SMALL.replace("OFFSET 0 -1 0\n    CHANNELS", "OFFSET 0 x 0\n    CHANNELS"),
                            ["expects 3 numbers", '"x"'], 8),
    "end-site-without-offset": (
        SMALL.replace("      OFFSET 0 -1 0\n", ""), ["expected OFFSET of End Site"], 12
    ),
    "misspelt-channels": (SMALL.replace("CHANNELS 1 Xrotation", "CHANNELZ 1 Xrotation"),
                          ['expected JOINT, End Site or "}"', '"CHANNELZ"'], 9),
    "end-without-site": (SMALL.replace("End Site", "End Point"), ['expected "End Site"', '"End Point"'], 10),
    "two-end-sites": (SMALL.replace("    }\n  }", "    }\n    End Site { OFFSET 0 0 1 }\n  }"),
                      ["more than one End Site"], 14),
    "joint-without-name": (SMALL.replace("JOINT Knee", "JOINT"), ["joint without a name"], 6),
    "missing-open-brace": (
        SMALL.replace("JOINT Knee\n  {", "JOINT Knee\n"), ['expected "{" after joint "Knee"'], 8
    ),
    "duplicate-joint": (
        SMALL.replace("JOINT Knee", "JOINT Hips"), ['duplicate joint name "Hips"', "line 2"], 6
    ),
    "second-root": (SMALL.replace("}\nMOTION", "}\nROOT Other\n{\n OFFSET 0 0 0\n}\nMOTION"),
                    ["second ROOT", "not supported"], 16),
    "motion-not-on-its-own-line": (
        SMALL.replace("}\nMOTION", "} MOTION"), ["MOTION must stand on a line"], 15
    ),
    "frames-negative": (motion_part("-2"), ["Frames must be a non-negative integer", '"-2"'], 17),
    "frames-fractional": (motion_part("2.5"), ["Frames must be a non-negative integer", '"2.5"'], 17),
    "frames-missing-value": (motion_part(""), ["Frames must be a non-negative integer"], 17),
    "frame-time-zero": (motion_part(frame_time="0"), ["Frame Time must be a positive number", '"0"'], 18),
    "frame-time-negative": (motion_part(frame_time="-0.01"), ["Frame Time must be a positive number"], 18),
    "frame-time-text": (
        motion_part(frame_time="fast"), ["Frame Time must be a positive number", '"fast"'], 18
    ),
    "frame-time-nan": (motion_part(frame_time="nan"), ["Frame Time must be a positive number"], 18),
    "no-channels-but-values": (
        "HIERARCHY\nROOT a\n{\nOFFSET 0 0 0\n}\nMOTION\nFrames: 1\nFrame Time: 1\n1 2\n",
        ["declares no channels"],
        9,
    ),
}


@pytest.mark.parametrize("name", list(BAD))
def test_malformed_file_is_refused(name: str, tmp_path: Path) -> None:
    text, fragments, line = BAD[name]
    path = tmp_path / f"{name}.bvh"
    path.write_text(text, newline="")
    with pytest.raises(BVHError) as info:
        read_bvh(path)
    err = info.value
    message = str(err)
    assert isinstance(err, ValueError)
    assert message.startswith(f"{path}: "), message
    assert "\n" not in message and "\r" not in message
    for fragment in fragments:
        assert fragment in message, message
    assert err.path == str(path) and err.line == line, message
    if line is not None:
        assert f": line {line}: " in message


def test_malformed_string_names_the_given_path() -> None:
    with pytest.raises(BVHError, match=r"^memory\.bvh: line 9: "):
        parse_bvh(BAD["unknown-channel"][0], path="memory.bvh")


def test_missing_file(tmp_path: Path) -> None:
    path = tmp_path / "nope.bvh"
    with pytest.raises(BVHError) as info:
        read_bvh(path)
    assert str(info.value).startswith(f"{path}: cannot read file")
    assert "\n" not in str(info.value)


def test_directory_is_not_a_file(tmp_path: Path) -> None:
    with pytest.raises(BVHError, match="cannot read file"):
        read_bvh(tmp_path)


def test_binary_file(tmp_path: Path) -> None:
    path = tmp_path / "utf16.bvh"
    path.write_bytes(SMALL.encode("utf-16"))
    with pytest.raises(BVHError) as info:
        read_bvh(path)
    assert str(info.value) == f"{path}: not a text file (contains NUL bytes; UTF-16 is not supported)"


def test_long_garbage_token_is_shortened(tmp_path: Path) -> None:
    path = tmp_path / "garbage.bvh"
    path.write_text(motion_part(data="1 2 3 4 5 6 " + "x" * 500 + "\n" + rows(7)))
    with pytest.raises(BVHError) as info:
        read_bvh(path)
    assert len(str(info.value)) < len(str(path)) + 120 and "..." in str(info.value)


def test_an_unknown_joint_lists_the_names_most_like_it_first():
    # A long skeleton whose list is cut: the joint meant must not be among the names left out.
    names = [f"spine_{i:02d}" for i in range(20)] + ["Thigh_R", "Thigh_L", "shin_R"]
    text = "HIERARCHY\nROOT Hips\n{\n  OFFSET 0 0 0\n  CHANNELS 3 Zrotation Yrotation Xrotation\n"
    for name in names:
        text += f"  JOINT {name}\n  {{\n    OFFSET 0 1 0\n    CHANNELS 1 Xrotation\n    End Site\n    {{\n      OFFSET 0 1 0\n    }}\n  }}\n"
    text += "}\nMOTION\nFrames: 1\nFrame Time: 0.1\n" + " ".join(["0"] * (3 + len(names))) + "\n"
    motion = parse_bvh(text, path="long.bvh")
    with pytest.raises(BVHError) as err:
        motion.joint_index("thigh_R")
    message = str(err.value)
    assert message.startswith('long.bvh: unknown joint "thigh_R"; closest: Thigh_R, Thigh_L')
    assert message.index("Thigh_R") < message.index("spine_00")
    with pytest.raises(BVHError) as err:
        motion.joint_index("Elbow")
    assert "closest" not in str(err.value) and "known joints: Hips, spine_00" in str(err.value)
