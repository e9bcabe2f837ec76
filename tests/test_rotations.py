"""iik_core.rotations against scipy's Rotation and against rotations worked out by hand."""
from __future__ import annotations

import itertools

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from iik_core.rotations import (
    axes_of,
    elementary_rad,
    euler_to_matrix,
    matrix_to_euler,
    matrix_to_quaternion_wxyz,
)

TAIT_BRYAN = ["".join(p) for p in itertools.permutations("XYZ")]
TWO_CHANNELS = ["".join(p) for p in itertools.permutations("XYZ", 2)]


def random_angles(shape, seed=0, low=-180.0, high=180.0):
    return np.random.default_rng(seed).uniform(low, high, size=shape)


def test_there_are_six_tait_bryan_orders():
    assert sorted(TAIT_BRYAN) == ["XYZ", "XZY", "YXZ", "YZX", "ZXY", "ZYX"]


def test_axes_of_channel_names():
    assert axes_of(("Zrotation", "Yrotation", "Xrotation")) == "ZYX"
    assert axes_of(["Xrotation"]) == "X"
    assert axes_of(()) == ""


@pytest.mark.parametrize("axes", TAIT_BRYAN)
def test_euler_to_matrix_matches_scipy_intrinsic(axes):
    angles = random_angles((4, 5, 3), seed=TAIT_BRYAN.index(axes), low=-400.0, high=400.0)
    got = euler_to_matrix(angles, axes)
    assert got.shape == (4, 5, 3, 3)
    expected = Rotation.from_euler(axes, angles.reshape(-1, 3), degrees=True).as_matrix().reshape(4, 5, 3, 3)
    np.testing.assert_allclose(got, expected, atol=1e-12)


@pytest.mark.parametrize("axes", ["X", "Y", "Z"] + TWO_CHANNELS)
def test_euler_to_matrix_one_and_two_channels_match_scipy(axes):
    angles = random_angles((7, len(axes)), seed=len(axes))
    got = euler_to_matrix(angles, axes)
    expected = Rotation.from_euler(axes, angles, degrees=True).as_matrix()
    np.testing.assert_allclose(got, expected, atol=1e-12)


def test_euler_to_matrix_single_posture_and_empty_axes():
    np.testing.assert_allclose(euler_to_matrix(np.array([30.0, -20.0, 10.0]), "ZYX"),
                               Rotation.from_euler("ZYX", [30, -20, 10], degrees=True).as_matrix(), atol=1e-12)
    np.testing.assert_array_equal(euler_to_matrix(np.zeros((3, 0)), ""), np.broadcast_to(np.eye(3), (3, 3, 3)))


def test_quarter_turns_by_hand():
    """Right-handed rotations on column vectors: Rz(90) takes x to y, Rx(90) takes y to z, Ry(90) takes z to x."""
    x, y, z = np.eye(3)
    np.testing.assert_allclose(euler_to_matrix([90.0], "Z") @ x, y, atol=1e-15)
    np.testing.assert_allclose(euler_to_matrix([90.0], "X") @ y, z, atol=1e-15)
    np.testing.assert_allclose(euler_to_matrix([90.0], "Y") @ z, x, atol=1e-15)
    # Intrinsic composition: ZX (90, 90) = Rz @ Rx, so y -> Rx -> z -> Rz -> z, and z -> -y -> x.
    m = euler_to_matrix([90.0, 90.0], "ZX")
    np.testing.assert_allclose(m @ y, z, atol=1e-15)
    np.testing.assert_allclose(m @ z, x, atol=1e-15)
    np.testing.assert_allclose(elementary_rad("Z", np.pi / 2) @ x, y, atol=1e-15)


@pytest.mark.parametrize("axes", TAIT_BRYAN)
def test_matrix_to_euler_round_trip(axes):
    rng = np.random.default_rng(7)
    canonical = np.stack(
        [rng.uniform(-179, 179, 200), rng.uniform(-89, 89, 200), rng.uniform(-179, 179, 200)], axis=-1
    )
    back = matrix_to_euler(euler_to_matrix(canonical, axes), axes)
    np.testing.assert_allclose(back, canonical, atol=1e-9)
    # Any angles: the decomposition rebuilds the same matrix, middle angle in [-90, 90], and equals scipy's.
    wild = random_angles((200, 3), seed=8, low=-720, high=720)
    m = euler_to_matrix(wild, axes)
    angles = matrix_to_euler(m, axes)
    assert np.all(np.abs(angles[:, 1]) <= 90 + 1e-9)
    assert np.all(np.abs(angles) <= 180 + 1e-9)
    np.testing.assert_allclose(euler_to_matrix(angles, axes), m, atol=1e-12)
    scipy_angles = Rotation.from_matrix(m).as_euler(axes, degrees=True)
    np.testing.assert_allclose(euler_to_matrix(scipy_angles, axes), m, atol=1e-12)
    np.testing.assert_allclose(angles, scipy_angles, atol=1e-7)


@pytest.mark.parametrize("axes", ["ZY", "X", "ZZX", "XYX", ""])
def test_matrix_to_euler_needs_three_distinct_axes(axes):
    with pytest.raises(ValueError):
        matrix_to_euler(np.eye(3), axes)


def test_quaternion_by_hand():
    s = np.sqrt(0.5)
    np.testing.assert_allclose(matrix_to_quaternion_wxyz(euler_to_matrix([90.0], "Z")), [s, 0, 0, s], atol=1e-12)
    # 270 degrees about Z is -90: w = cos(135) < 0 is flipped to the w >= 0 representative.
    np.testing.assert_allclose(matrix_to_quaternion_wxyz(euler_to_matrix([270.0], "Z")), [s, 0, 0, -s], atol=1e-12)
    np.testing.assert_allclose(matrix_to_quaternion_wxyz(np.eye(3)), [1, 0, 0, 0], atol=1e-15)
    np.testing.assert_allclose(matrix_to_quaternion_wxyz(euler_to_matrix([-60.0], "X")),
                               [np.cos(np.radians(30)), -np.sin(np.radians(30)), 0, 0], atol=1e-12)


@pytest.mark.parametrize("axes", TAIT_BRYAN)
def test_quaternion_matches_scipy_with_w_nonnegative(axes):
    angles = random_angles((6, 10, 3), seed=21, low=-360, high=360)
    m = euler_to_matrix(angles, axes)
    q = matrix_to_quaternion_wxyz(m)
    assert q.shape == (6, 10, 4)
    assert np.all(q[..., 0] >= 0)
    np.testing.assert_allclose(np.linalg.norm(q, axis=-1), 1.0, atol=1e-12)
    xyzw = Rotation.from_euler(axes, angles.reshape(-1, 3), degrees=True).as_quat()
    expected = np.concatenate([xyzw[:, 3:], xyzw[:, :3]], axis=1)
    expected[expected[:, 0] < 0] *= -1
    np.testing.assert_allclose(q.reshape(-1, 4), expected, atol=1e-12)
    # And the quaternion rebuilds the matrix.
    back = Rotation.from_quat(np.concatenate([q[..., 1:], q[..., :1]], axis=-1).reshape(-1, 4)).as_matrix()
    np.testing.assert_allclose(back.reshape(m.shape), m, atol=1e-12)
