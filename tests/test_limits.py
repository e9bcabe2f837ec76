"""Joint limits in rotation space: regions learned from the data, their containment, projection
and bounds, the share of rotations they admit, and the JSON override file."""
from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from iik_core.limits import ARC, EULER_BOX, SWING_TWIST, DofRanges, JointLimits, RangeFileError, bone_axes
from iik_core.model import train_model
from iik_core.posture import PostureSpace
from iik_core.posture_map import UPMParams
from iik_core.skeleton import Limb

# The CMU right leg's shape: three joints with Z, Y, X channels (9 DOF).
LIMB = Limb(
    joint_names=("RightHip", "RightKnee", "RightAnkle"),
    channels=(("Zrotation", "Yrotation", "Xrotation"),) * 3,
    offsets=np.array([[0, 0, 0], [0, -7, 0], [0, -7, 0]], dtype=float),
    end_offset=np.array([0, 0, 2.0]),
    end_effector="RightToe",
)


def write(tmp_path, document, name="ranges.json"):
    path = tmp_path / name
    path.write_text(document if isinstance(document, str) else json.dumps(document))
    return path


@pytest.fixture(scope="module")
def cone():
    """One ball joint whose data swing up to 30° in every direction and twist ±20° about the bone (-Y)."""
    space = PostureSpace.of((("Zrotation", "Xrotation", "Yrotation"),))
    rng = np.random.default_rng(0)
    direction = rng.uniform(0, 2 * np.pi, 4000)
    tilt = np.radians(30.0) * np.sqrt(rng.uniform(0, 1, 4000))
    swing = Rotation.from_rotvec(np.c_[np.cos(direction) * tilt, np.zeros(4000), np.sin(direction) * tilt])
    twist = Rotation.from_rotvec(np.c_[np.zeros(4000), -np.radians(rng.uniform(-20, 20, 4000)), np.zeros(4000)])
    coords = (swing * twist).as_quat(scalar_first=True)
    limits = JointLimits.learn(space, np.array([[0.0, -1.0, 0.0]]), coords, margin=0.0)
    return space, limits, swing, twist


def test_a_learned_region_holds_its_data_and_little_else(cone):
    space, limits, swing, twist = cone
    assert limits.kinds[0] == SWING_TWIST
    coords = (swing * twist).as_quat(scalar_first=True)
    assert limits.contains(space, coords).all()
    # A swing of 40° or a twist of 30° is outside, whatever the channels say.
    far_swing = Rotation.from_rotvec([np.radians(40.0), 0, 0]).as_quat(scalar_first=True)
    far_twist = Rotation.from_rotvec([0, np.radians(30.0), 0]).as_quat(scalar_first=True)
    assert not limits.contains(space, np.array([far_swing, far_twist])).any()
    # Admitted share of uniform rotations: a 30° cap (1 - cos 30°)/2 of the sphere, times 40° of 360° of twist.
    expected = (1 - np.cos(np.radians(30.0))) / 2 * 40 / 360
    assert limits.random_share(space, 400_000)[0] == pytest.approx(expected, rel=0.1)


def test_projection_moves_a_rotation_onto_the_region_and_leaves_one_inside(cone):
    space, limits, swing, twist = cone
    inside = (swing[:50] * twist[:50]).as_quat(scalar_first=True)
    np.testing.assert_array_equal(limits.project(space, inside), inside)
    rng = np.random.default_rng(1)
    outside = Rotation.random(500, random_state=2).as_quat(scalar_first=True)
    projected = limits.project(space, outside)
    assert limits.contains(space, projected).all()
    # For a swing just outside the cap, the projection is close: the swing is clipped, the twist kept.
    near = (Rotation.from_rotvec([np.radians(33.0), 0, 0]) * Rotation.from_rotvec([0, np.radians(5.0), 0]))
    back = limits.project(space, near.as_quat(scalar_first=True)[None])
    moved = np.degrees((Rotation.from_quat(back[0], scalar_first=True).inv() * near).magnitude())
    assert 2.5 < moved < 4.0, moved
    assert rng is not None


def test_bounds_give_outward_normals(cone):
    from iik_core.limits import boundary_normals, on_boundary

    space, limits, _, _ = cone
    edge = limits.project(space, Rotation.from_rotvec([np.radians(60.0), 0, 0]).as_quat(scalar_first=True)[None])[0]
    normals = np.empty((3, 3))
    count = boundary_normals(edge, 0, space.kinds, space.coord_start, *limits.arrays, 1e-6, normals)
    assert count in (1, 2)  # an edge, or a corner of the polygon
    # Turning further about +X (the way out) increases the swing: the normals point that way.
    for normal in normals[:count]:
        assert normal @ [1.0, 0.0, 0.0] > 0.9
    assert on_boundary(edge, space.kinds, space.coord_start, *limits.arrays, 1e-6)
    centre = Rotation.identity().as_quat(scalar_first=True)
    assert not on_boundary(centre, space.kinds, space.coord_start, *limits.arrays, 1e-6)


def test_hinges_get_arcs_that_may_cross_the_wrap():
    space = PostureSpace.of((("Zrotation",),))
    angles = np.r_[np.linspace(160, 180, 20), np.linspace(-180, -150, 30)][:, None]
    limits = JointLimits.learn(space, np.array([[0.0, 1.0, 0.0]]), space.from_channels(angles), margin=0.0)
    assert limits.kinds[0] == ARC
    inside = limits.contains(space, space.from_channels(np.array([[170.0], [-160.0], [530.0]])))[:, 0]
    assert inside.tolist() == [True, True, True]
    assert not limits.contains(space, space.from_channels(np.array([[0.0]])))[0, 0]
    np.testing.assert_allclose(limits.random_share(space, 100_000)[0], 50 / 360, atol=0.01)
    projected = limits.project(space, space.from_channels(np.array([[150.0], [-140.0]])))
    np.testing.assert_allclose(space.to_channels(projected), [[160.0], [-150.0]], atol=1e-9)


def test_the_margin_widens_every_region(cone):
    space, _, swing, twist = cone
    coords = (swing * twist).as_quat(scalar_first=True)
    tight = JointLimits.learn(space, np.array([[0.0, -1.0, 0.0]]), coords, margin=0.0)
    wide = JointLimits.learn(space, np.array([[0.0, -1.0, 0.0]]), coords, margin=5.0)
    assert wide.random_share(space, 200_000)[0] > 1.3 * tight.random_share(space, 200_000)[0]
    beyond = (Rotation.from_rotvec([np.radians(33.0), 0, 0]) * Rotation.from_rotvec([0, np.radians(23.0), 0]))
    q = beyond.as_quat(scalar_first=True)[None]
    assert not tight.contains(space, q)[0, 0] and wide.contains(space, q)[0, 0]


def test_bone_axes_skip_joints_that_sit_on_their_parent():
    axes = bone_axes(np.array([[0, 0, 0], [0, -5.0, 0], [0, 0, 0]]), np.array([0, 0, 3.0]))
    np.testing.assert_allclose(axes, [[0, -1, 0], [0, 0, 1], [0, 0, 1]])


def test_model_regions_hold_the_training_postures_and_the_map(cmu_training, cmu_model):
    space, limits = cmu_model.space, cmu_model.limits
    assert list(limits.kinds) == [SWING_TWIST] * 3
    assert limits.contains(space, cmu_training.coords).all()
    # Neurons lie within R of real postures, and the regions are widened by R/2: all inside.
    assert limits.contains(space, cmu_model.posture_map.weights).all()
    # The display box is that of the reported encodings.
    reported = space.to_channels(cmu_training.coords)
    np.testing.assert_allclose(cmu_model.ranges.lo, reported.min(axis=0))
    np.testing.assert_allclose(cmu_model.ranges.hi, reported.max(axis=0))


def test_model_regions_admit_few_rotations_and_most_held_out_postures(cmu_model, heldout):
    share = cmu_model.limits.random_share(cmu_model.space, 200_000)
    assert share.max() < 0.03, share  # an Euler box of the same data admits 2 % at the hip
    held = cmu_model.space.from_channels(heldout.dofs)
    assert cmu_model.limits.outside_share(cmu_model.space, held) < 0.05


def test_regions_detail_names_each_joint(cmu_model):
    detail = cmu_model.limits.detail(cmu_model.space, cmu_model.limb.joint_names, cmu_model.limb.channels)
    assert [d["name"] for d in detail] == list(cmu_model.limb.joint_names)
    for d in detail:
        assert d["kind"] == "ball" and d["region"] == "swing-twist"
        assert 3 <= len(d["swing_polygon_deg"]) <= 24
        assert d["twist_deg"]["min"] < d["twist_deg"]["max"]
        assert 0.0 <= d["share_of_rotations"] < 0.05
        assert np.linalg.norm(d["bone_axis"]) == pytest.approx(1.0)


# --- the override file ---------------------------------------------------------------------------

@pytest.fixture(scope="module")
def leg_limits(cmu_model):
    return cmu_model.limits, cmu_model.space, cmu_model.ranges


def override(limits_and_space, path):
    limits, space, display = limits_and_space
    return limits.with_override(path, space, LIMB.joint_names, LIMB.channels, display)


def test_override_per_joint_makes_that_joint_an_euler_box(tmp_path, leg_limits):
    out = override(leg_limits, write(tmp_path, {"joints": {"RightKnee": {"Xrotation": [0, 150]}}}))
    assert out.kinds.tolist() == [SWING_TWIST, EULER_BOX, SWING_TWIST]
    assert out.source == "data+ranges.json"
    detail = out.detail(leg_limits[1], LIMB.joint_names, LIMB.channels)[1]
    assert detail["region"] == "euler-box"
    display = leg_limits[2]
    assert detail["ranges_deg"][2] == [0.0, 150.0]
    assert detail["ranges_deg"][0] == [display.lo[3], display.hi[3]]  # the channels not named keep the data's
    space = leg_limits[1]
    knee = lambda x: space.from_channels(np.r_[0, 0, 0, 0, 0, x, 0, 0, 0])[None]  # noqa: E731
    assert out.contains(space, knee(140.0))[0, 1] and not out.contains(space, knee(160.0))[0, 1]
    # Any encoding of a rotation inside the box is inside: the other branch with a turn added.
    assert out.contains(space, space.from_channels(np.r_[0, 0, 0, 180 - 360, 180, 140 + 180, 0, 0, 0])[None])[0, 1]


def test_override_full_list_boxes_every_joint(tmp_path, leg_limits):
    pairs = [[-10.0 - i, 10.0 + i] for i in range(9)]
    out = override(leg_limits, write(tmp_path, {"dof_ranges": pairs}))
    assert out.kinds.tolist() == [EULER_BOX] * 3
    space = leg_limits[1]
    projected = out.project(space, space.from_channels(np.full(9, 40.0))[None])
    channels = space.to_channels(projected)[0]
    assert np.all(channels <= np.array(pairs)[:, 1] + 1e-6) and np.all(channels >= np.array(pairs)[:, 0] - 1e-6)


@pytest.mark.parametrize(
    "document, words",
    [
        ({"dof_ranges": [[-1, 1]] * 8}, ["dof_ranges", "9"]),  # wrong length
        ({"dof_ranges": [[-1, 1]] * 10}, ["dof_ranges"]),
        ({"dof_ranges": {"a": 1}}, ["dof_ranges"]),
        ({"joints": {"LeftKnee": {"Xrotation": [0, 1]}}}, ["LeftKnee"]),  # unknown joint
        ({"joints": {"RightKnee": {"Wrotation": [0, 1]}}}, ["RightKnee", "Wrotation"]),  # unknown channel
        ({"joints": {"RightKnee": {"Xposition": [0, 1]}}}, ["Xposition"]),  # not a DOF
        ({"joints": {"RightKnee": [0, 1]}}, ["RightKnee"]),
        ({"joints": [1, 2]}, ["joints"]),
        ({"dof_ranges": [[5, 1]] + [[-1, 1]] * 8}, ["dof_ranges[0]", "lo"]),  # lo > hi
        ({"joints": {"RightKnee": {"Xrotation": [150, 0]}}}, ["RightKnee", "Xrotation"]),
        ('{"dof_ranges": [[NaN, 1], [-1, 1], [-1, 1], [-1, 1], [-1, 1], [-1, 1], [-1, 1], [-1, 1], [-1, 1]]}',
         ["dof_ranges[0]"]),  # NaN
        ('{"joints": {"RightHip": {"Zrotation": [-Infinity, 1]}}}', ["RightHip"]),
        ({"joints": {"RightHip": {"Zrotation": [0, 1, 2]}}}, ["RightHip"]),
        ({"joints": {"RightHip": {"Zrotation": ["0", 1]}}}, ["RightHip"]),
        ({"joints": {"RightHip": {"Zrotation": [False, True]}}}, ["RightHip"]),
        ('{"dof_ranges": [[-1, 1]', ["JSON"]),  # not JSON
        ("\xff\xfe not text", []),
        ("[[-1, 1]]", ["object"]),  # JSON, but not an object
        ({"dof_range": [[-1, 1]] * 9}, ["dof_range"]),  # a misspelt field is not silently ignored
    ],
)
def test_bad_override_files_are_named_in_the_error(tmp_path, leg_limits, document, words):
    path = write(tmp_path, document, name="limits-override.json")
    if isinstance(document, str) and document.startswith("\xff"):
        path.write_bytes(b"\xff\xfe\x00not text")
    with pytest.raises(RangeFileError) as err:
        override(leg_limits, path)
    message = str(err.value)
    assert str(path) in message
    assert "\n" not in message
    for word in words:
        assert word in message
    assert isinstance(err.value, ValueError)


def test_missing_override_file_is_named(tmp_path, leg_limits):
    path = tmp_path / "nowhere.json"
    with pytest.raises(RangeFileError, match="nowhere.json"):
        override(leg_limits, path)


def test_training_with_an_override_stores_it(tmp_path, cmu_training):
    path = write(tmp_path, {"joints": {"RightKnee": {"Xrotation": [0, 150]}}}, name="knee.json")
    small = UPMParams(radius=40.0, max_neurons=50)
    model = train_model("cmu", "right_leg", cmu_training, small, range_override=path, progress=False)
    assert model.limits.kinds.tolist() == [SWING_TWIST, EULER_BOX, SWING_TWIST]
    assert model.limits.source == "data+knee.json"
    assert model.training_info()["joint_limits_source"] == "data+knee.json"
    assert model.training_info()["dof_ranges_source"] == "data+knee.json"
    space = model.space
    # Answers stay inside the new region: a refined knee never bends past 150°.
    from iik_core.solver import Solver

    solver = Solver(model)
    for neuron in range(0, model.posture_map.n_neurons, 7):
        answer = solver.solve(model.fk_table.end_effectors[neuron] * 1.01, refine=True)
        assert model.limits.contains(space, space.from_channels(answer.dofs)).all()


def test_display_ranges_are_min_and_max_per_dof():
    postures = np.array([[1.0, -5.0, 7.0], [3.0, 2.0, 7.0], [-2.0, 0.0, 7.5]])
    r = DofRanges.from_data(postures)
    np.testing.assert_array_equal(r.lo, [-2.0, -5.0, 7.0])
    np.testing.assert_array_equal(r.hi, [3.0, 2.0, 7.5])
    assert r.source == "data"
    assert r.as_list() == [[-2.0, 3.0], [-5.0, 2.0], [7.0, 7.5]]
