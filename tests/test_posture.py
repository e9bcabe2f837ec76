"""The posture space: channel values in any encoding in, rotations in between, the encoding
nearest a reference out; distances, means and steps measured as rotations."""
from __future__ import annotations

import itertools

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from iik_core.posture import BALL, HINGE, PostureSpace
from iik_core.rotations import euler_to_matrix

TAIT_BRYAN = ["".join(p) for p in itertools.permutations("XYZ")]


def channels(axes: str) -> tuple[str, ...]:
    return tuple(f"{a}rotation" for a in axes)


def space_of(*joints: str, reference=None) -> PostureSpace:
    return PostureSpace.of(tuple(channels(a) for a in joints), reference)


def other_branch(v: np.ndarray) -> np.ndarray:
    return np.stack([v[..., 0] + 180.0, 180.0 - v[..., 1], v[..., 2] + 180.0], axis=-1)


def brute_force_nearest(angles, reference):
    """Both Tait-Bryan branches times every turn in [-3, 3]^3: the encoding nearest ``reference``."""
    best, best_d = None, np.inf
    for branch in (np.asarray(angles, dtype=float), other_branch(np.asarray(angles, dtype=float))):
        for turns in itertools.product(range(-3, 4), repeat=3):
            v = branch + 360.0 * np.array(turns)
            d = np.sum((v - reference) ** 2)
            if d < best_d:
                best, best_d = v, d
    return best


def test_layout_of_balls_and_hinges():
    space = space_of("ZYX", "X", "", "ZX")
    assert list(space.kinds) == [BALL, HINGE, HINGE, HINGE]
    assert list(space.coord_start) == [0, 4, 5, 5, 7]
    assert list(space.channel_start) == [0, 3, 4, 4, 6]
    assert space.size == 7 and space.dof == 6
    assert [space.kind_name(j) for j in range(4)] == ["ball", "hinge", "hinge", "hinge"]
    with pytest.raises(ValueError, match="6 channel values"):
        space_of("ZYX", "X", "", "ZX", reference=np.zeros(5))


@pytest.mark.parametrize("axes", TAIT_BRYAN)
def test_every_encoding_of_a_rotation_gives_the_same_coordinates(axes):
    rng = np.random.default_rng(TAIT_BRYAN.index(axes))
    space = space_of(axes)
    truth = rng.uniform(-170, 170, (200, 3))
    truth[:, 1] = rng.uniform(-85, 85, 200)
    disguised = other_branch(truth) + 360.0 * rng.integers(-3, 4, (200, 3))
    np.testing.assert_allclose(euler_to_matrix(disguised, axes), euler_to_matrix(truth, axes), atol=1e-12)
    a, b = space.from_channels(truth), space.from_channels(disguised)
    np.testing.assert_allclose(a, b, atol=1e-12)
    assert np.all(a[:, 0] >= 0) and np.allclose(np.linalg.norm(a, axis=1), 1.0)
    expected = Rotation.from_euler(axes, truth, degrees=True).as_quat(scalar_first=True)
    np.testing.assert_allclose(a, expected * np.sign(expected[:, :1]), atol=1e-12)
    # Another Euler order of the same rotations: the same coordinates again.
    other = TAIT_BRYAN[(TAIT_BRYAN.index(axes) + 1) % 6]
    converted = Rotation.from_euler(axes, truth, degrees=True).as_euler(other, degrees=True)
    np.testing.assert_allclose(space_of(other).from_channels(converted), a, atol=1e-12)


@pytest.mark.parametrize("axes", TAIT_BRYAN)
def test_channels_out_are_the_encoding_nearest_the_reference(axes):
    rng = np.random.default_rng(11)
    space = space_of(axes)
    reference = rng.uniform(-170, 170, (50, 3))
    reference[:, 1] = rng.uniform(-80, 80, 50)
    truth = reference + rng.uniform(-5, 5, (50, 3))
    disguised = other_branch(truth) + np.array([-720.0, 360.0, 360.0])
    got = space.to_channels(space.from_channels(disguised), near=reference)
    np.testing.assert_allclose(got, truth, atol=1e-9)
    # Against an exhaustive search, from encodings far out.
    wild = rng.uniform(-500, 500, (50, 3))
    got = space.to_channels(space.from_channels(wild), near=reference)
    np.testing.assert_allclose(euler_to_matrix(got, axes), euler_to_matrix(wild, axes), atol=1e-12)
    for g, w, r in zip(got, wild, reference):
        best = brute_force_nearest(w, r)
        assert np.sum((g - r) ** 2) <= np.sum((best - r) ** 2) + 1e-9


def test_channels_out_across_the_wrap_and_the_branch():
    space = space_of("ZYX")
    near = np.array([179.0, 10.0, 20.0])
    np.testing.assert_allclose(space.to_channels(space.from_channels(np.array([-179.0, 10.0, 20.0])), near),
                               [181.0, 10.0, 20.0], atol=1e-9)
    np.testing.assert_allclose(space.to_channels(space.from_channels(np.array([190.0, 160.0, 210.0])),
                                                 np.array([10.0, 20.0, 30.0])), [10.0, 20.0, 30.0], atol=1e-9)


@pytest.mark.parametrize("axes", ["Z", "X", "ZX", "YZ"])
def test_hinges_only_shift_by_turns(axes):
    rng = np.random.default_rng(13)
    space = space_of(axes)
    n = len(axes)
    truth = rng.uniform(-170, 170, (40, n))
    shifted = truth + 360.0 * rng.integers(-3, 4, (40, n))
    coords = space.from_channels(shifted)
    assert np.all((coords >= -180) & (coords < 180))
    np.testing.assert_allclose(space.to_channels(coords, near=truth + rng.uniform(-20, 20, (40, n))), truth,
                               atol=1e-9)
    if n == 2:  # a two-channel joint has no second branch: (a + 180, 180 - b) is another rotation
        pair = np.array([100.0, 170.0])
        np.testing.assert_allclose(space.to_channels(space.from_channels(pair), np.array([-70.0, 10.0])),
                                   [100.0, 170.0 - 360.0 * 0], atol=1e-9)


def test_the_default_representative_is_nearest_the_reference():
    reference = np.array([200.0, 10.0, -30.0, 400.0])
    space = space_of("ZYX", "X", reference=reference)
    dofs = np.array([[21.0, 168.0, 149.0, 45.0]])  # the ball in the other branch, the hinge a turn off
    out = space.to_channels(space.from_channels(dofs))
    np.testing.assert_allclose(euler_to_matrix(out[0, :3], "ZYX"), euler_to_matrix(dofs[0, :3], "ZYX"), atol=1e-12)
    np.testing.assert_allclose(out[0], [201.0, 12.0, -31.0, 405.0], atol=1e-9)


@pytest.mark.parametrize("axes", ["ZXY", "Y"])
def test_joint_angles_are_rotation_angles(axes):
    rng = np.random.default_rng(5)
    space = space_of(axes)
    a = rng.uniform(-180, 180, (300, len(axes)))
    b = rng.uniform(-180, 180, (300, len(axes)))
    got = space.joint_angles(space.from_channels(a), space.from_channels(b))[:, 0]
    ra, rb = Rotation.from_euler(axes, a, degrees=True), Rotation.from_euler(axes, b, degrees=True)
    np.testing.assert_allclose(got, np.degrees((ra.inv() * rb).magnitude()), atol=1e-9)
    # Small angles are exact (no arccos of a dot product near one).
    tiny = space.from_channels(a + 1e-7)
    assert np.all(space.joint_angles(space.from_channels(a), tiny) > 0)
    assert np.all(space.joint_angles(space.from_channels(a), tiny) < 1e-6)


def test_distance_combines_joints_and_ignores_the_encoding():
    space = space_of("ZYX", "X")
    rng = np.random.default_rng(3)
    a = rng.uniform(-90, 90, (100, 4))
    b = a + rng.uniform(-10, 10, (100, 4))
    ca, cb = space.from_channels(a), space.from_channels(b)
    angles = space.joint_angles(ca, cb)
    np.testing.assert_allclose(space.distance(ca, cb), np.sqrt((angles ** 2).sum(axis=1)), atol=1e-12)
    disguised = np.hstack([other_branch(b[:, :3]) + 360.0, b[:, 3:] - 720.0])
    np.testing.assert_allclose(space.distance(ca, space.from_channels(disguised)), space.distance(ca, cb), atol=1e-9)


def test_the_mean_is_a_rotation_mean():
    space = space_of("XYZ")
    rng = np.random.default_rng(8)
    centre = Rotation.from_euler("XYZ", [30.0, -20.0, 50.0], degrees=True)
    near = centre * Rotation.from_rotvec(np.radians(rng.normal(0, 4, (20, 3))))
    weights = rng.uniform(0.1, 1.0, 20)
    coords = near.as_quat(scalar_first=True)
    coords[::2] *= -1  # the sign of a quaternion must not matter
    got = space.mean(coords, weights)
    expected = near.mean(weights)
    assert np.degrees((Rotation.from_quat(got, scalar_first=True).inv() * expected).magnitude()) < 0.01
    hinge = space_of("Z")
    angles = np.array([[170.0], [-170.0], [178.0]])
    assert hinge.mean(angles)[0] == pytest.approx(179.3333333, abs=1e-6)


def test_steps_turn_along_the_shortest_rotation():
    from iik_core.posture import step_toward, toward

    space = space_of("ZYX", "Y")
    a = space.from_channels(np.array([10.0, 20.0, 30.0, 170.0]))
    b = space.from_channels(np.array([70.0, -10.0, 35.0, -170.0]))
    total = space.joint_angles(a, b)
    half = np.empty(space.size)
    toward(a, b, 0.5, space.kinds, space.coord_start, half)
    np.testing.assert_allclose(space.joint_angles(a, half), total / 2, atol=1e-9)
    np.testing.assert_allclose(space.joint_angles(half, b), total / 2, atol=1e-9)
    assert space.to_channels(half, near=np.array([0, 0, 0, 180.0]))[3] == pytest.approx(180.0)  # not 0
    capped = np.empty(space.size)
    step_toward(a, b, 0.5, np.array([5.0, 100.0]), 2.0, space.kinds, space.coord_start, capped)
    moved = space.joint_angles(a, capped)
    assert moved[0] == pytest.approx(10.0, abs=1e-9)  # capped at 5° × 2
    assert moved[1] == pytest.approx(total[1] / 2, abs=1e-9)  # half the way: under its cap


def test_continuous_channels_never_jump_by_a_turn_or_a_branch():
    space = space_of("ZYX", reference=np.zeros(3))
    rotations = Rotation.from_euler("ZYX", np.c_[np.linspace(0, 1000, 500), np.linspace(-80, 80, 500),
                                                  np.linspace(0, -700, 500)], degrees=True)
    coords = rotations.as_quat(scalar_first=True)
    out = space.continuous(coords)
    assert np.abs(np.diff(out, axis=0)).max() < 5.0
    np.testing.assert_allclose(out[-1], [1000.0, 80.0, -700.0], atol=1e-6)


def test_reference_is_the_data_mean_in_the_principal_branch_whatever_the_encoding():
    space = space_of("ZXY", "X")
    rng = np.random.default_rng(2)
    dofs = np.c_[rng.normal([40, 10, -20], 5, (300, 3)), rng.normal(60, 5, 300)]
    reference = space.reference_of(space.from_channels(dofs))
    assert -90 <= reference[1] <= 90
    np.testing.assert_allclose(reference, [40, 10, -20, 60], atol=1.5)
    disguised = np.c_[other_branch(dofs[:, :3]) - 360.0, dofs[:, 3] + 720.0]
    np.testing.assert_allclose(space.reference_of(space.from_channels(disguised)), reference, atol=1e-9)


def test_the_flat_chart_round_trips():
    space = space_of("ZYX", "X", reference=np.array([30.0, 20.0, 10.0, 90.0]))
    rng = np.random.default_rng(4)
    coords = space.from_channels(rng.uniform(-170, 170, (50, 4)))
    np.testing.assert_allclose(space.distance(space.from_tangent(space.tangent(coords)), coords), 0.0, atol=1e-7)
    near = space.from_channels(np.array([31.0, 20.0, 10.0, 92.0]))
    assert np.linalg.norm(space.tangent(near)) == pytest.approx(float(space.distance(near, space.from_channels(
        space.reference))), rel=1e-2)
