"""Refinement: limited CCD (plus polish) reaches reachable targets inside the joint regions, flags the rest."""
from __future__ import annotations

import numpy as np
import pytest

from iik_core.bvh import parse_bvh
from iik_core.kinematics import Kinematics
from iik_core.limits import ARC, EULER_BOX, JointLimits
from iik_core.refine import refine_ccd
from iik_core.rotations import euler_to_matrix
from iik_core.skeleton import Limb

SLACK = 1e-9  # degrees: "inside the table" allows only rounding


def boxed(limb, lo, hi) -> Kinematics:
    """The limb limited by channel boxes: an Euler box per ball joint, an arc per hinge channel."""
    space = limb.space
    kinds, blocks = [], []
    for j, s in enumerate(limb.dof_slices):
        if s.stop - s.start == 3:
            kinds.append(EULER_BOX)
            blocks.append(np.r_[lo[s], hi[s]])
        else:
            kinds.append(ARC)
            blocks.append(np.concatenate([[((a + 180) % 360) - 180, b - a] for a, b in zip(lo[s], hi[s])]))
    return Kinematics.of(limb, space, JointLimits._of(space, kinds, blocks, "test"))


def inside_box(lo, hi, dofs):
    dofs = np.atleast_2d(dofs)
    return np.all((dofs >= lo - SLACK) & (dofs <= hi + SLACK), axis=-1)


# --- held-out CMU targets -------------------------------------------------------------------


@pytest.fixture(scope="module")
def heldout_refined(cmu_solver, heldout):
    return [cmu_solver.solve(t, refine=True) for t in heldout.targets]


def test_refine_reaches_held_out_targets_inside_the_regions(cmu_model, cmu_solver, heldout, heldout_refined, ref_fk,
                                                           inside_limits):
    limb = cmu_model.limb
    tolerance = 1e-4 * limb.limb_length
    assert cmu_model.default_tolerance == pytest.approx(tolerance)
    errors = np.array([s.error for s in heldout_refined])
    dofs = np.array([s.dofs for s in heldout_refined])
    # Errors are what they claim: the distance of the (independently recomputed) end effector to the target.
    positions = ref_fk(limb.offsets, limb.end_offset, limb.axes, dofs)
    np.testing.assert_allclose(positions, np.array([s.positions for s in heldout_refined]), atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(positions[:, -1] - heldout.targets, axis=1), errors, atol=1e-9)
    assert np.mean(errors <= tolerance) >= 0.97, f"reached {np.mean(errors <= tolerance):.1%} of the targets"
    assert errors.mean() <= 1e-3 * limb.limb_length
    assert inside_limits(cmu_model, dofs).all(), "a refined posture left the joint regions"
    for s, target in zip(heldout_refined, heldout.targets):
        assert s.refined is True
        assert s.reachable is bool(s.error <= tolerance)
        assert s.neuron == cmu_solver.solve(target).neuron  # it started from the IIK answer
        assert 0 <= s.iterations <= 100


def test_refine_improves_on_the_lookup(cmu_solver, heldout, heldout_refined):
    looked_up = np.array([cmu_solver.solve(t).error for t in heldout.targets])
    refined = np.array([s.error for s in heldout_refined])
    assert np.all(refined <= looked_up + 1e-12)


def test_papers_limited_ccd_alone_never_leaves_the_regions(cmu_model, cmu_solver, heldout):
    kin = cmu_solver.kinematics
    for target in heldout.targets[::3]:
        start = cmu_model.posture_map.weights[cmu_solver.solve(target).neuron]
        result = refine_ccd(kin, start, target, cmu_model.default_tolerance, 30, polish=False)
        assert cmu_model.limits.contains(cmu_model.space, result.coords).all()
        assert result.error <= np.linalg.norm(cmu_model.fk_table.end_effectors[cmu_solver.solve(target).neuron] - target) + 1e-12


def test_target_already_reached_needs_no_iteration(cmu_model, cmu_solver):
    """Refining a posture that already meets the target leaves it as it is."""
    for neuron in (0, 17, cmu_model.posture_map.n_neurons - 1):
        target = cmu_model.fk_table.end_effectors[neuron]
        s = cmu_solver.refine(target, cmu_model.neuron_dofs[neuron])
        assert s.refined is True and s.iterations == 0 and s.reachable is True
        assert s.error <= 1e-9
        np.testing.assert_allclose(s.dofs, cmu_model.neuron_dofs[neuron], atol=1e-9)
        solved = cmu_solver.solve(target, refine=True)  # from the expected posture: met as well
        assert solved.reachable and solved.error <= cmu_model.default_tolerance


def test_iteration_limit_and_tolerance_are_honoured(cmu_model, cmu_solver, heldout):
    target = heldout.targets[5]
    plain = cmu_solver.solve(target)
    none = cmu_solver.solve(target, refine=True, max_iterations=0)
    assert none.iterations == 0 and none.error == pytest.approx(plain.error)
    np.testing.assert_array_equal(none.dofs, plain.dofs)
    one = cmu_solver.solve(target, refine=True, max_iterations=1)
    assert one.iterations == 1
    loose = cmu_solver.solve(target, refine=True, tolerance=0.05 * cmu_model.limb.limb_length)
    tight = cmu_solver.solve(target, refine=True, tolerance=1e-6 * cmu_model.limb.limb_length, max_iterations=200)
    assert loose.iterations <= tight.iterations
    assert loose.error <= 0.05 * cmu_model.limb.limb_length
    assert tight.error <= loose.error
    with pytest.raises(ValueError):
        cmu_solver.solve(target, refine=True, tolerance=-1.0)
    with pytest.raises(ValueError):
        cmu_solver.solve(target, refine=True, max_iterations=-1)


# --- unreachable targets ------------------------------------------------------------------


@pytest.fixture(scope="module")
def sampled_table_ends(cmu_model):
    """End effectors of many postures drawn inside the joint regions (a brute-force search)."""
    q = cmu_model.limits.sample(cmu_model.space, 100_000, np.random.default_rng(5))
    ends = cmu_model.limb.forward_local(cmu_model.space.local_rotations(q))[:, -1]
    return np.vstack([ends, cmu_model.fk_table.end_effectors])


def test_unreachable_target_stretches_the_limb_toward_it(cmu_model, cmu_solver, sampled_table_ends, inside_limits):
    limb = cmu_model.limb
    L = limb.limb_length
    ends = cmu_model.fk_table.end_effectors
    stretched = ends[np.argmax(np.linalg.norm(ends, axis=1))]
    r0 = np.linalg.norm(stretched)
    u = stretched / r0  # a direction the limb can point in, nearly straight
    target = 3 * L * u
    looked_up = cmu_solver.solve(target)
    assert looked_up.reachable is False
    s = cmu_solver.solve(target, refine=True)
    assert s.reachable is False and s.refined is True
    assert s.error > cmu_model.default_tolerance
    assert inside_limits(cmu_model, s.dofs)
    p = s.end_effector
    along = p @ u
    # On the line from the limb's root toward the target ...
    assert np.linalg.norm(p - along * u) <= 1e-3 * L
    # ... and stretched: at least as far out as the most stretched map posture, and as far as the table allows
    # according to a brute-force search over postures sampled in the table.
    assert along >= r0 - 1e-9
    assert along >= np.max(sampled_table_ends @ u) - 1e-2 * L
    assert np.linalg.norm(p) <= L + 1e-9
    assert s.error == pytest.approx(np.linalg.norm(target - p))
    assert s.error <= np.min(np.linalg.norm(sampled_table_ends - target, axis=1)) + 1e-9


@pytest.mark.parametrize("direction", [(0, -1, 0), (1, 0, 0), (0, 1, 0), (0, 0, -1), (-1, 1, 1)])
def test_unreachable_target_gives_the_closest_posture(cmu_model, cmu_solver, sampled_table_ends, direction,
                                                     inside_limits):
    u = np.array(direction, dtype=float) / np.linalg.norm(direction)
    target = 3 * cmu_model.limb.limb_length * u
    s = cmu_solver.solve(target, refine=True)
    assert s.reachable is False
    assert inside_limits(cmu_model, s.dofs)
    best_sampled = np.min(np.linalg.norm(sampled_table_ends - target, axis=1))
    # A local search from the nearest neuron: out of reach the regions' bounds can hold it in the
    # first family of postures it meets, within 3 % of the limb of the best of the sampled postures.
    assert s.error <= best_sampled + 3e-2 * cmu_model.limb.limb_length
    assert cmu_solver.solve(target).reachable is False


# --- hinge joints ---------------------------------------------------------------------------


def test_hinge_knee_refine_on_deepmimic(dm_model, dm_solver, dm_training, ref_fk, inside_limits):
    limb = dm_model.limb
    assert limb.channels[1] == ("Zrotation",) and limb.dof == 7
    assert dm_model.limits.kinds[1] == ARC
    postures = dm_model.space.to_channels(dm_training.coords[::25])
    truth = ref_fk(limb.offsets, limb.end_offset, limb.axes, postures)
    reached = 0
    for target in truth[:, -1]:
        for s in (dm_solver.solve(target, refine=True), dm_solver.refine(target, np.zeros(limb.dof))):
            assert s.refined is True
            assert inside_limits(dm_model, s.dofs)
            # Every joint's rotation is exactly what its channels say: the knee only turned about its Z axis.
            np.testing.assert_allclose(s.positions, ref_fk(limb.offsets, limb.end_offset, limb.axes, s.dofs)[0],
                                       atol=1e-9)
            assert s.error == pytest.approx(np.linalg.norm(s.positions[-1] - target), abs=1e-12)
        reached += dm_solver.solve(target, refine=True).error <= dm_model.default_tolerance
    # Real postures of the training data: from the IIK answer, refine reaches (nearly) all of them.
    assert reached >= 0.97 * len(postures)


def test_hinge_refine_moves_only_its_channel_to_the_exact_angle(dm_model, dm_training, ref_fk):
    """Every joint but the knee pinned (a box of one point): the knee must turn by exactly the angle that reaches the target."""
    limb = dm_model.limb
    knee = limb.dof_slices[1].start
    q0 = dm_model.space.to_channels(dm_training.coords[len(dm_training.coords) // 3])
    lo, hi = q0.copy(), q0.copy()
    lo[knee], hi[knee] = q0[knee] - 60.0, q0[knee] + 60.0
    kin = boxed(limb, lo, hi)
    start = limb.space.from_channels(q0)
    for turn in (20.0, -35.0):
        goal = q0.copy()
        goal[knee] += turn
        target = ref_fk(limb.offsets, limb.end_offset, limb.axes, goal)[0, -1]
        result = refine_ccd(kin, start, target, 1e-6 * limb.limb_length, 100)
        assert result.error <= 1e-6 * limb.limb_length
        dofs = limb.space.to_channels(result.coords, near=q0)
        assert dofs[knee] == pytest.approx(goal[knee], abs=1e-3)
        others = [c for c in range(limb.space.size) if c != limb.space.coord_start[1]]
        np.testing.assert_allclose(result.coords[others], start[others], atol=1e-8)


TWO_CHANNEL_KNEE = """HIERARCHY
ROOT Pelvis
{
  OFFSET 0 0 0
  CHANNELS 3 Zrotation Yrotation Xrotation
  JOINT Knee
  {
    OFFSET 0 -4 0
    CHANNELS 2 Xrotation Zrotation
    JOINT Ankle
    {
      OFFSET 0 -4 0
      CHANNELS 3 Zrotation Xrotation Yrotation
      End Site
      {
        OFFSET 0 0 1.5
      }
    }
  }
}
MOTION
Frames: 1
Frame Time: 0.1
0 0 0 0 0 0 0 0
"""


def test_two_channel_joint_turns_only_about_its_own_axes(ref_fk):
    limb = Limb.from_motion(parse_bvh(TWO_CHANNEL_KNEE), ["Pelvis", "Knee", "Ankle"], "end-site")
    assert limb.dof == 8 and limb.axes == ("ZYX", "XZ", "ZXY")
    q0 = np.array([10.0, -5.0, 20.0, 30.0, 10.0, 5.0, 10.0, -10.0])
    lo, hi = q0.copy(), q0.copy()
    lo[3:5], hi[3:5] = [0.0, -40.0], [120.0, 40.0]
    kin = boxed(limb, lo, hi)
    goal = q0.copy()
    goal[3:5] += [25.0, -15.0]
    target = ref_fk(limb.offsets, limb.end_offset, limb.axes, goal)[0, -1]
    start = limb.space.from_channels(q0)
    result = refine_ccd(kin, start, target, 1e-6 * limb.limb_length, 200)
    assert result.error <= 1e-6 * limb.limb_length
    np.testing.assert_allclose(result.coords[[0, 1, 2, 3, 6, 7, 8, 9]], start[[0, 1, 2, 3, 6, 7, 8, 9]], atol=1e-8)
    dofs = limb.space.to_channels(result.coords, near=q0)
    assert np.all(dofs[3:5] >= lo[3:5] - SLACK) and np.all(dofs[3:5] <= hi[3:5] + SLACK)
    np.testing.assert_allclose(result.positions, ref_fk(limb.offsets, limb.end_offset, limb.axes, dofs)[0],
                               atol=1e-9)


def test_hinge_stays_in_range_when_the_target_needs_more(dm_model, dm_training):
    """The knee limited to ±5° about its start, the rest pinned, the target beyond: the knee ends on its bound."""
    limb = dm_model.limb
    knee = limb.dof_slices[1].start
    q0 = dm_model.space.to_channels(dm_training.coords[0])
    lo, hi = q0.copy(), q0.copy()
    lo[knee], hi[knee] = q0[knee] - 5.0, q0[knee] + 5.0
    kin = boxed(limb, lo, hi)
    goal = q0.copy()
    goal[knee] += 60.0
    target = limb.forward(goal)[-1]
    result = refine_ccd(kin, limb.space.from_channels(q0), target, 1e-6, 100)
    dofs = limb.space.to_channels(result.coords, near=q0)
    assert lo[knee] - SLACK <= dofs[knee] <= hi[knee] + SLACK
    assert dofs[knee] == pytest.approx(hi[knee], abs=1e-6)  # as close as the range allows
    assert result.error > 1e-6


# --- start postures ---------------------------------------------------------------------


def test_start_outside_the_regions_is_brought_inside(cmu_model, cmu_solver, heldout, inside_limits):
    target = heldout.targets[3]
    for start in (cmu_model.ranges.lo - 30.0, cmu_model.ranges.hi + 30.0, np.full(9, 1000.0)):
        s = cmu_solver.refine(target, start)
        assert inside_limits(cmu_model, s.dofs)
        assert s.neuron is None and s.refined is True
    prepared = cmu_solver.coords_of(cmu_model.ranges.lo - 30.0)
    assert cmu_model.limits.contains(cmu_model.space, prepared).all()


def test_start_in_another_euler_encoding_refines_like_the_posture_itself(cmu_model, cmu_solver):
    """The same posture written with whole turns and the other Tait-Bryan branch refines like the posture itself,
    and the answer's channels are the encoding nearest the reference posture."""
    limb = cmu_model.limb
    q = cmu_model.neuron_dofs[42]
    target = cmu_model.fk_table.end_effectors[42] + 0.01 * limb.limb_length
    disguised = q.copy()
    for s in limb.dof_slices:
        a, b, c = q[s]
        disguised[s] = [a + 180 - 360, 180 - b + 720, c + 180]
    for s, axes in zip(limb.dof_slices, limb.axes):
        np.testing.assert_allclose(euler_to_matrix(disguised[s], axes), euler_to_matrix(q[s], axes), atol=1e-12)
    np.testing.assert_allclose(cmu_solver.coords_of(disguised), cmu_solver.coords_of(q), atol=1e-12)
    plain, other = cmu_solver.refine(target, q), cmu_solver.refine(target, disguised)
    assert plain.error <= cmu_model.default_tolerance
    np.testing.assert_allclose(other.positions, plain.positions, atol=1e-9)
    np.testing.assert_allclose(other.dofs, plain.dofs, atol=1e-6)
    np.testing.assert_allclose(plain.dofs, cmu_model.space.to_channels(cmu_solver.coords_of(plain.dofs)), atol=1e-9)


def test_refine_rejects_bad_input(cmu_solver):
    with pytest.raises(ValueError):
        cmu_solver.refine([0.0, -10.0, 0.0], np.zeros(8))
    with pytest.raises(ValueError):
        cmu_solver.refine([0.0, np.nan, 0.0], np.zeros(9))
    with pytest.raises(ValueError):
        cmu_solver.refine([0.0, -10.0], np.zeros(9))


def test_joint_quaternions_match_the_dofs(cmu_solver, ref_quaternions, heldout):
    limb = cmu_solver.limb
    for dofs in heldout.dofs[::7]:
        np.testing.assert_allclose(limb.space.quaternions(limb.space.from_channels(dofs)),
                                   ref_quaternions(limb.axes, dofs), atol=1e-12)


def test_a_box_straddling_a_half_turn_is_met_in_any_encoding(ref_fk):
    """A box that straddles +180 (Z in [150, 210]): a rotation is inside when any of its encodings is."""
    limb = Limb.from_motion(parse_bvh(TWO_CHANNEL_KNEE), ["Pelvis", "Knee", "Ankle"], "end-site")
    q0 = np.array([185.0, 0.0, 0.0, 40.0, 0.0, 0.0, 0.0, 0.0])
    lo, hi = q0.copy(), q0.copy()
    lo[:3], hi[:3] = [150.0, -10.0, -10.0], [210.0, 10.0, 10.0]
    kin = boxed(limb, lo, hi)
    goal = q0.copy()
    goal[:3] = [195.0, 5.0, -3.0]
    target = ref_fk(limb.offsets, limb.end_offset, limb.axes, goal)[0, -1]
    result = refine_ccd(kin, limb.space.from_channels(q0), target, 1e-6 * limb.limb_length, 200)
    assert result.error <= 1e-6 * limb.limb_length
    dofs = limb.space.to_channels(result.coords, near=q0)
    assert inside_box(lo, hi, dofs).all()
    assert 150.0 <= dofs[0] <= 210.0
    np.testing.assert_allclose(result.positions, ref_fk(limb.offsets, limb.end_offset, limb.axes, dofs)[0],
                               atol=1e-9)
