"""Limbs: chain extraction, limb space, FK against hand-computed values, clips of other actors and
encodings, continuous channels."""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from iik_core.bvh import BVHError, parse_bvh, read_bvh
from iik_core.model import load_training_data
from iik_core.rotations import euler_to_matrix
from iik_core.skeleton import END_SITE, Limb

CMU_CHAIN, CMU_END = ["RightHip", "RightKnee", "RightAnkle"], "RightToe"
DM_CHAIN, DM_END = ["right_hip", "right_knee", "right_ankle"], "end-site"

# --- a small constructed skeleton ------------------------------------------------------------
#
#   Hips (root, 6 channels) ─┬─ Hip (ZYX) ── Knee (XZY) ── Foot (Y) ── End Site (0 0 1)
#                            └─ Spine (ZXY) ── End Site
#
# Offsets are axis-aligned and the test angles are quarter turns, so every position is exact.

JOINTS = [
    # name, parent, offset, channels, end site
    ("Hips", None, (0, 0, 0), ("Xposition", "Yposition", "Zposition", "Zrotation", "Yrotation", "Xrotation"), None),
    ("Hip", "Hips", (1, 0, 0), ("Zrotation", "Yrotation", "Xrotation"), None),
    ("Knee", "Hip", (0, -2, 0), ("Xrotation", "Zrotation", "Yrotation"), None),
    ("Foot", "Knee", (0, -3, 0), ("Yrotation",), (0, 0, 1)),
    ("Spine", "Hips", (0, 1, 0), ("Zrotation", "Xrotation", "Yrotation"), (0, 1, 0)),
]


def bvh_text(frames: list[dict], joints=JOINTS, overrides: dict | None = None) -> str:
    """BVH text for ``joints``; ``frames`` map joint name -> channel values (missing: zeros).

    ``overrides`` replaces fields per joint name: ``{"Knee": {"offset": (0, -2.05, 0)}}``.
    """
    overrides = overrides or {}
    spec = []
    for name, parent, offset, channels, end in joints:
        o = overrides.get(name, {})
        spec.append((name, parent, o.get("offset", offset), o.get("channels", channels), o.get("end", end)))
    lines = ["HIERARCHY"]

    def emit(index: int, depth: int) -> None:
        name, parent, offset, channels, end = spec[index]
        pad = "  " * depth
        lines.append(f"{pad}{'ROOT' if parent is None else 'JOINT'} {name}")
        lines.append(pad + "{")
        lines.append(f"{pad}  OFFSET {' '.join(repr(float(v)) for v in offset)}")
        lines.append(f"{pad}  CHANNELS {len(channels)} {' '.join(channels)}".rstrip())
        for child, entry in enumerate(spec):
            if entry[1] == name:
                emit(child, depth + 1)
        if end is not None:
            lines.append(f"{pad}  End Site")
            lines.append(pad + "  {")
            lines.append(f"{pad}    OFFSET {' '.join(repr(float(v)) for v in end)}")
            lines.append(pad + "  }")
        lines.append(pad + "}")

    emit(0, 0)
    lines += ["MOTION", f"Frames: {len(frames)}", "Frame Time: 0.1"]
    order = []  # channel order in the file: depth-first, as emitted

    def visit(index: int) -> None:
        order.append(index)
        for child, entry in enumerate(spec):
            if entry[1] == spec[index][0]:
                visit(child)

    visit(0)
    for frame in frames:
        row = []
        for index in order:
            name, _, _, channels, _ = spec[index]
            values = frame.get(name, [0.0] * len(channels))
            assert len(values) == len(channels)
            row += [repr(float(v)) for v in values]
        lines.append(" ".join(row))
    return "\n".join(lines) + "\n"


# Frame 0: the chain at rest, the root moved and turned (limb space must ignore both).
# Frame 1: Hip Z = 90, Knee X = 90.    Frame 2: Hip X = 90, Knee Z = 90, Foot Y = 90.
FRAMES = [
    {"Hips": [5, 6, 7, 90, 0, 0]},
    {"Hips": [-3, 2, 1, 30, 40, 50], "Hip": [90, 0, 0], "Knee": [90, 0, 0]},
    {"Hips": [0, 0, 0, 0, 0, 0], "Hip": [0, 0, 90], "Knee": [0, 90, 0], "Foot": [90], "Spine": [10, 20, 30]},
]

# Worked out by hand with Rz(90): x->y, y->-x; Rx(90): y->z, z->-y; Ry(90): z->x, x->-z.
#   frame 1: knee = Rz (0,-2,0) = (2,0,0); foot = knee + Rz Rx (0,-3,0) = (2,0,0) + Rz (0,0,-3) = (2,0,-3);
#            end  = foot + Rz Rx (0,0,1) = foot + Rz (0,-1,0) = foot + (1,0,0)
#   frame 2: knee = Rx (0,-2,0) = (0,0,-2); foot = knee + Rx Rz (0,-3,0) = knee + Rx (3,0,0) = (3,0,-2);
#            end  = foot + Rx Rz Ry (0,0,1) = foot + Rx Rz (1,0,0) = foot + Rx (0,1,0) = foot + (0,0,1)
EXPECTED_END_SITE_CHAIN = np.array([
    [[0, 0, 0], [0, -2, 0], [0, -5, 0], [0, -5, 1]],
    [[0, 0, 0], [2, 0, 0], [2, 0, -3], [3, 0, -3]],
    [[0, 0, 0], [0, 0, -2], [3, 0, -2], [3, 0, -1]],
], dtype=float)


@pytest.fixture(scope="module")
def tiny():
    return parse_bvh(bvh_text(FRAMES), path="tiny.bvh")


def test_limb_structure(tiny):
    limb = Limb.from_motion(tiny, ["Hip", "Knee", "Foot"], END_SITE)
    assert limb.joint_names == ("Hip", "Knee", "Foot")
    assert limb.channels == (("Zrotation", "Yrotation", "Xrotation"), ("Xrotation", "Zrotation", "Yrotation"), ("Yrotation",))
    assert limb.axes == ("ZYX", "XZY", "Y")
    assert limb.dof == 7 and limb.n_joints == 3
    assert limb.dof_slices == (slice(0, 3), slice(3, 6), slice(6, 7))
    np.testing.assert_array_equal(limb.offsets, [[0, 0, 0], [0, -2, 0], [0, -3, 0]])
    np.testing.assert_array_equal(limb.end_offset, [0, 0, 1])
    np.testing.assert_allclose(limb.bone_lengths, [2, 3, 1])
    assert limb.limb_length == pytest.approx(6.0)
    assert limb.end_effector_label == "Foot/end-site"
    # The posture vector: the chain's rotation channels only, in file order, joint by joint.
    np.testing.assert_array_equal(limb.raw_dofs(tiny), [[0] * 7, [90, 0, 0, 90, 0, 0, 0], [0, 0, 90, 0, 90, 0, 90]])


def test_forward_kinematics_by_hand(tiny):
    limb = Limb.from_motion(tiny, ["Hip", "Knee", "Foot"], END_SITE)
    got = limb.forward(limb.raw_dofs(tiny))
    assert got.shape == (3, 4, 3)
    np.testing.assert_allclose(got, EXPECTED_END_SITE_CHAIN, atol=1e-12)
    # A single posture works too, and the rest posture is the bones laid end to end.
    np.testing.assert_allclose(limb.forward(np.zeros(7)), EXPECTED_END_SITE_CHAIN[0], atol=1e-15)


def test_end_effector_child_joint_instead_of_end_site(tiny):
    limb = Limb.from_motion(tiny, ["Hip", "Knee"], "Foot")
    assert limb.end_effector == "Foot" and limb.end_effector_label == "Foot"
    np.testing.assert_array_equal(limb.end_offset, [0, -3, 0])
    assert limb.dof == 6 and limb.limb_length == pytest.approx(5.0)
    np.testing.assert_allclose(limb.forward(limb.raw_dofs(tiny)), EXPECTED_END_SITE_CHAIN[:, :3], atol=1e-12)


def global_positions(motion, frame: int) -> dict[str, np.ndarray]:
    """World positions of every joint, with the whole hierarchy (root translation and rotation)."""
    out, frames = {}, {}
    row = motion.frames[frame]
    for i, joint in enumerate(motion.joints):
        values = dict(zip(joint.channels, row[joint.channel_index : joint.channel_index + len(joint.channels)]))
        local_t = np.array([values.get(c, o) for c, o in zip(("Xposition", "Yposition", "Zposition"), joint.offset)])
        rot_channels = [c for c in joint.channels if c.endswith("rotation")]
        local_r = Rotation.from_euler("".join(c[0] for c in rot_channels), [values[c] for c in rot_channels],
                                      degrees=True).as_matrix() if rot_channels else np.eye(3)
        if joint.parent < 0:
            out[joint.name], frames[joint.name] = local_t, local_r
        else:
            parent = motion.joints[joint.parent].name
            out[joint.name] = out[parent] + frames[parent] @ local_t
            frames[joint.name] = frames[parent] @ local_r
    return out, frames


def test_limb_space_is_the_parents_frame_moved_to_the_first_joint(tiny):
    """Independently: world positions with the full hierarchy, brought into the parent's frame."""
    limb = Limb.from_motion(tiny, ["Hip", "Knee"], "Foot")
    fk = limb.forward(limb.raw_dofs(tiny))
    for frame in range(tiny.n_frames):
        world, frames = global_positions(tiny, frame)
        parent = frames["Hips"]
        expected = [parent.T @ (world[name] - world["Hip"]) for name in ("Hip", "Knee", "Foot")]
        np.testing.assert_allclose(fk[frame], expected, atol=1e-12)
    # The root's own turn (frame 0: Hips Z = 90) is not applied: the knee hangs straight down.
    np.testing.assert_allclose(fk[0, 1], [0, -2, 0], atol=1e-15)
    # The first joint's own rotation is applied (frame 1: Hip Z = 90 swings the knee to +x).
    np.testing.assert_allclose(fk[1, 1], [2, 0, 0], atol=1e-12)


def test_joint_with_position_channels_replaces_its_offset():
    joints = [list(j) for j in JOINTS]
    joints[2][3] = ("Xposition", "Yposition", "Zposition", "Xrotation", "Zrotation", "Yrotation")
    frames = [
        {"Knee": [0, -4, 0, 0, 0, 0]},
        {"Hip": [90, 0, 0], "Knee": [0, -4, 0, 90, 0, 0]},
    ]
    motion = parse_bvh(bvh_text(frames, joints=[tuple(j) for j in joints]), path="slide.bvh")
    limb = Limb.from_motion(motion, ["Hip", "Knee"], "Foot")
    assert limb.channels[1] == ("Xrotation", "Zrotation", "Yrotation")  # position channels are no DOF
    assert limb.dof == 6
    np.testing.assert_array_equal(limb.offsets[1], [0, -4, 0])
    assert limb.limb_length == pytest.approx(7.0)
    np.testing.assert_array_equal(limb.raw_dofs(motion), [[0] * 6, [90, 0, 0, 90, 0, 0]])
    # Hip Z = 90: knee at Rz (0,-4,0) = (4,0,0); foot = knee + Rz Rx (0,-3,0) = (4,0,-3).
    np.testing.assert_allclose(limb.forward(limb.raw_dofs(motion))[1], [[0, 0, 0], [4, 0, 0], [4, 0, -3]], atol=1e-12)


def test_joint_without_channels_in_the_chain():
    motion = parse_bvh(bvh_text([{}, {"Hip": [90, 0, 0]}], overrides={"Knee": {"channels": ()}}), path="stiff.bvh")
    limb = Limb.from_motion(motion, ["Hip", "Knee", "Foot"], END_SITE)
    assert limb.dof == 4 and limb.channels[1] == ()
    assert limb.dof_slices == (slice(0, 3), slice(3, 3), slice(3, 4))
    # Rz(90) turns the whole straight leg: knee (2,0,0), foot (5,0,0), end site +z (1 up) unchanged by Rz.
    np.testing.assert_allclose(limb.forward(limb.raw_dofs(motion))[1], [[0, 0, 0], [2, 0, 0], [5, 0, 0], [5, 0, 1]],
                               atol=1e-12)


# --- chain validation --------------------------------------------------------------------


@pytest.mark.parametrize(
    "chain, end, words",
    [
        (["Hip", "Foot"], END_SITE, ["Foot", "Hip", "not a child"]),  # skips the knee
        (["Knee", "Hip"], "Foot", ["Hip", "not a child"]),  # reversed
        (["Hip", "Knee"], "Spine", ["Spine", "not a child"]),  # end effector elsewhere in the tree
        (["Hip", "Shin"], "Foot", ["Shin"]),  # unknown joint
        (["Hip", "Knee"], "Toe", ["Toe"]),  # unknown end effector
        (["Hip", "Knee"], END_SITE, ["Knee", "End Site"]),  # the knee has no End Site
        ([], END_SITE, ["chain"]),
    ],
)
def test_chain_errors_name_the_problem(tiny, chain, end, words):
    with pytest.raises(BVHError) as err:
        Limb.from_motion(tiny, chain, end)
    message = str(err.value)
    assert message.startswith("tiny.bvh: ")
    assert "\n" not in message
    for word in words:
        assert word in message


def test_chain_with_no_rotation_channel_is_refused():
    motion = parse_bvh(bvh_text([{}], overrides={"Hip": {"channels": ()}}), path="rigid.bvh")
    with pytest.raises(BVHError, match="no rotation channel"):
        Limb.from_motion(motion, ["Hip"], "Knee")


def test_unknown_chain_joint_in_a_training_file_names_the_file(tmp_path):
    path = tmp_path / "clip.bvh"
    path.write_text(bvh_text(FRAMES))
    with pytest.raises(BVHError) as err:
        load_training_data([path], ["Hip", "Kne"], "Foot")
    assert str(path) in str(err.value) and "Kne" in str(err.value)


# --- clips of other actors and other encodings -------------------------------------------


def write(tmp_path: Path, name: str, frames=FRAMES, **overrides) -> Path:
    path = tmp_path / name
    path.write_text(bvh_text(frames, overrides=overrides))
    return path


def test_clips_whose_bones_differ_train_together_on_the_first_files_bones(tmp_path):
    first = write(tmp_path, "first.bvh")
    taller = write(tmp_path, "second.bvh", Knee={"offset": (0, -2.4, 0)}, Foot={"offset": (0, -3.6, 0), "end": (0, 0, 1.2)},
                   Hip={"offset": (1.5, 0, 0)})  # the first joint's own OFFSET is not a limb bone
    data = load_training_data([first, taller], ["Hip", "Knee", "Foot"], END_SITE)
    np.testing.assert_array_equal(data.limb.offsets, [[0, 0, 0], [0, -2, 0], [0, -3, 0]])
    assert data.coords.shape == (2 * len(FRAMES), data.limb.space.size)
    assert [c.name for c in data.clips] == ["first.bvh", "second.bvh"]
    assert [c.frames for c in data.clips] == [3, 3]
    assert [c.bone_scale for c in data.clips] == [1.0, pytest.approx(1.2)]
    assert len(data.warnings) == 1 and "second.bvh" in data.warnings[0] and "1.20" in data.warnings[0]
    # The same rotations: the second clip's postures equal the first's.
    np.testing.assert_allclose(data.coords[3:], data.coords[:3], atol=1e-12)
    # The other order takes the other file's bones; --skeleton-from names a file outright.
    data = load_training_data([taller, first], ["Hip", "Knee", "Foot"], END_SITE)
    np.testing.assert_array_equal(data.limb.offsets[1], [0, -2.4, 0])
    assert data.clips[1].bone_scale == pytest.approx(1 / 1.2)
    data = load_training_data([taller], ["Hip", "Knee", "Foot"], END_SITE, skeleton_from=first)
    np.testing.assert_array_equal(data.limb.offsets[1], [0, -2, 0])
    assert data.clips[0].bone_scale == pytest.approx(1.2)


def test_a_small_difference_in_bones_is_accepted_without_a_warning(tmp_path):
    first = write(tmp_path, "first.bvh")
    second = write(tmp_path, "second.bvh", Knee={"offset": (0, -2.1, 0)})
    data = load_training_data([first, second], ["Hip", "Knee", "Foot"], END_SITE)
    assert data.warnings == ()
    assert data.clips[1].bone_scale == pytest.approx(6.1 / 6.0)


def test_another_euler_order_is_converted_to_the_models(tmp_path):
    first = write(tmp_path, "first.bvh")
    ordered = [dict(f) for f in FRAMES]
    for frame in ordered:
        if "Knee" in frame:  # the same rotation, written in ZYX instead of XZY
            xzy = Rotation.from_euler("XZY", frame["Knee"], degrees=True)
            frame["Knee"] = xzy.as_euler("ZYX", degrees=True).tolist()
    second = write(tmp_path, "second.bvh", ordered, Knee={"channels": ("Zrotation", "Yrotation", "Xrotation")})
    data = load_training_data([first, second], ["Hip", "Knee", "Foot"], END_SITE)
    assert data.limb.channels[1] == ("Xrotation", "Zrotation", "Yrotation")  # the model keeps the first file's
    np.testing.assert_allclose(data.coords[3:], data.coords[:3], atol=1e-9)


@pytest.mark.parametrize("overrides, words", [
    ({"Foot": {"channels": ("Xrotation",)}}, ["Foot", "Yrotation", "Xrotation"]),  # a hinge about another axis
    ({"Knee": {"channels": ("Xrotation",)}}, ["Knee", "1 rotation channel", "3"]),  # a ball as a hinge
])
def test_a_joint_of_another_kind_is_refused(tmp_path, overrides, words):
    first = write(tmp_path, "first.bvh")
    frames = [{name: (values[:1] if name in overrides else values) for name, values in f.items()} for f in FRAMES]
    second = write(tmp_path, "second.bvh", frames, **overrides)
    with pytest.raises(BVHError) as err:
        load_training_data([first, second], ["Hip", "Knee", "Foot"], END_SITE)
    message = str(err.value)
    assert str(second) in message
    for word in words:
        assert word in message


def test_replay_puts_another_clips_rotations_on_these_bones(tmp_path):
    first = Limb.from_motion(read_bvh(write(tmp_path, "first.bvh")), ["Hip", "Knee", "Foot"], END_SITE)
    motion = read_bvh(write(tmp_path, "taller.bvh", Knee={"offset": (0, -4, 0)}))
    taller = Limb.from_motion(motion, ["Hip", "Knee", "Foot"], END_SITE)
    np.testing.assert_allclose(first.replay(taller, taller.raw_dofs(motion)), EXPECTED_END_SITE_CHAIN, atol=1e-12)


# --- continuous channels: no ±180° jumps ----------------------------------------------------


def wrap(angle):
    return (np.asarray(angle, dtype=float) + 180.0) % 360.0 - 180.0


def crossing_clip():
    """Hip Z sweeps through ±180, one frame in the other Tait-Bryan branch; Knee X and Foot Y wrap too."""
    hip = np.array([
        [170, 10, 5], [175, 12, 5], [179, 14, 6], [-179, 16, 6], [-175, 18, 7], [-170, 20, 7], [-166, 22, 8],
    ], dtype=float)
    # Frame 4 written as its other branch (a + 180, 180 - b, c + 180), wrapped into [-180, 180).
    a, b, c = hip[4]
    hip[4] = [wrap(a + 180), 180 - b, wrap(c + 180)]
    knee = np.array([[-172, 0, 30], [-176, 1, 30], [179, 2, 31], [175, 3, 31], [171, 4, 32], [168, 5, 32],
                     [165, 6, 33]], dtype=float)
    foot = np.array([[176], [179], [-178], [-175], [-172], [-170], [-168]], dtype=float)
    frames = [{"Hip": h.tolist(), "Knee": k.tolist(), "Foot": f.tolist()} for h, k, f in zip(hip, knee, foot)]
    return parse_bvh(bvh_text(frames), path="crossing.bvh")


def test_continuous_channels_have_no_jump_and_keep_every_rotation():
    motion = crossing_clip()
    limb = Limb.from_motion(motion, ["Hip", "Knee", "Foot"], END_SITE)
    raw = limb.raw_dofs(motion)
    assert np.abs(np.diff(raw, axis=0)).max() > 300  # the raw channels do jump
    space = limb.space.with_reference(raw[0])
    smooth = space.continuous(space.from_channels(raw))
    assert smooth.shape == raw.shape
    assert np.abs(np.diff(smooth, axis=0)).max() <= 5.0 + 1e-9  # the largest true step in the clip is 5 degrees
    for s, axes in zip(limb.dof_slices, limb.axes):
        np.testing.assert_allclose(euler_to_matrix(smooth[:, s], axes), euler_to_matrix(raw[:, s], axes), atol=1e-12)
    np.testing.assert_allclose(limb.forward(smooth), limb.forward(raw), atol=1e-12)
    # The frame in the other branch is brought back to its neighbours' branch: hip Y stays near 18, not 162.
    assert abs(smooth[4, 1] - 18.0) < 1e-9


@pytest.mark.parametrize("which", ["cmu", "deepmimic"])
def test_real_clips_continuous_channels_never_add_jumps_and_keep_the_postures(which, mocap_file, deepmimic_files):
    if which == "cmu":
        paths, chain, end = [mocap_file("cmu", f"131_0{i}.bvh") for i in (1, 2, 3)], CMU_CHAIN, CMU_END
    else:
        paths, chain, end = deepmimic_files, DM_CHAIN, DM_END
    for path in paths:
        motion = read_bvh(path)
        limb = Limb.from_motion(motion, list(chain), end)
        raw = limb.raw_dofs(motion)
        space = limb.space.with_reference(raw[0])
        smooth = space.continuous(space.from_channels(raw))
        assert np.abs(np.diff(smooth, axis=0)).max() <= np.abs(np.diff(raw, axis=0)).max() + 1e-9, path.name
        np.testing.assert_allclose(limb.forward(smooth), limb.forward(raw), atol=1e-9)


# --- the real limbs -------------------------------------------------------------------------


def declared_offsets(path: Path) -> dict[str, np.ndarray]:
    """Every joint's OFFSET, and each End Site's as 'JOINT/end-site', read with regular expressions."""
    text = path.read_text()
    head = re.split(r"^\s*MOTION\s*$", text, flags=re.M)[0]
    out, stack, last = {}, [], None
    for line in head.splitlines():
        words = line.split()
        if not words:
            continue
        if words[0] in ("ROOT", "JOINT"):
            last = words[1]
            stack.append(last)
        elif words[0] == "End":
            last = stack[-1] + "/end-site"
            stack.append(last)
        elif words[0] == "OFFSET":
            out[last] = np.array([float(v) for v in words[1:4]])
        elif words[0] == "}":
            stack.pop()
    return out


def test_cmu_right_leg_limb(mocap_file):
    path = mocap_file("cmu", "131_01.bvh")
    limb = Limb.from_motion(read_bvh(path), list(CMU_CHAIN), CMU_END)
    offsets = declared_offsets(path)
    assert limb.dof == 9 and limb.channels == (("Zrotation", "Yrotation", "Xrotation"),) * 3
    np.testing.assert_allclose(limb.offsets[1:], [offsets["RightKnee"], offsets["RightAnkle"]])
    np.testing.assert_allclose(limb.end_offset, offsets["RightToe"])
    expected = sum(np.linalg.norm(offsets[j]) for j in ("RightKnee", "RightAnkle", "RightToe"))
    assert limb.limb_length == pytest.approx(expected)


def test_deepmimic_right_leg_limb_with_hinge_knee(deepmimic_files):
    path = deepmimic_files[0]
    limb = Limb.from_motion(read_bvh(path), list(DM_CHAIN), DM_END)
    offsets = declared_offsets(path)
    assert limb.dof == 7 and limb.channels[1] == ("Zrotation",)
    assert limb.end_effector_label == "right_ankle/end-site"
    np.testing.assert_allclose(limb.end_offset, offsets["right_ankle/end-site"])
    expected = sum(np.linalg.norm(offsets[j]) for j in ("right_knee", "right_ankle", "right_ankle/end-site"))
    assert limb.limb_length == pytest.approx(expected)
