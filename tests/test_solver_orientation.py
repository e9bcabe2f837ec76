"""6-DOF targets and pole hints in the core: the FK table's end-effector orientation, solve,
candidates and refine with an orientation and/or a hint, position first, input checks."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from iik_core.eval.heldout import load_heldout
from iik_core.goal import Goal
from iik_core.model_file import decode_model, encode_model
from iik_core.kinematics import frame_quaternion
from iik_core.serialize import solution_to_dict


@pytest.fixture(scope="module")
def clip(cmu_model, cmu_paths):
    return load_heldout(cmu_model, [cmu_paths["131_03"]])[0][0]


def true_orientation(model, dofs) -> np.ndarray:
    return frame_quaternion(model.limb.end_frames(dofs))


def angle_deg(q1, q2) -> float:
    return float(np.degrees(2 * np.arccos(min(1.0, abs(float(np.dot(q1, q2)))))))


def test_fk_orientation_is_the_product_of_the_joint_rotations(cmu_model):
    """Hand-computed with scipy: hip (ZYX) · knee (ZYX) · ankle (ZYX), intrinsic."""
    table, weights = cmu_model.fk_table, cmu_model.neuron_dofs
    for n in (0, 7, len(weights) - 1):
        w = weights[n]
        expect = (Rotation.from_euler("ZYX", w[0:3], degrees=True) * Rotation.from_euler("ZYX", w[3:6], degrees=True)
                  * Rotation.from_euler("ZYX", w[6:9], degrees=True)).as_quat()
        expect = np.array([expect[3], *expect[:3]])
        expect = -expect if expect[0] < 0 else expect
        np.testing.assert_allclose(table.orientations[n], expect, atol=1e-12)
    # one hand-checked value: a quarter turn about Z at the hip alone is the quaternion (cos 45°, 0, 0, sin 45°)
    q = frame_quaternion(cmu_model.limb.end_frames(np.array([90.0] + [0.0] * 8)))
    np.testing.assert_allclose(q, [np.sqrt(0.5), 0.0, 0.0, np.sqrt(0.5)], atol=1e-12)


def test_model_files_keep_the_orientations_and_motion_rates(cmu_model):
    again = decode_model(encode_model(cmu_model))
    np.testing.assert_array_equal(again.fk_table.orientations, cmu_model.fk_table.orientations)
    np.testing.assert_array_equal(again.motion.joint_step, cmu_model.motion.joint_step)
    assert again.motion.end_effector_step == cmu_model.motion.end_effector_step


def test_every_solution_carries_its_end_effector_orientation(cmu_solver, cmu_model, clip):
    target = clip.targets[100]
    for answer in (cmu_solver.solve(target), cmu_solver.solve(target, refine=True),
                   cmu_solver.candidates(target)[0], cmu_solver.refine(target, clip.dofs[90])):
        np.testing.assert_allclose(answer.orientation, true_orientation(cmu_model, answer.dofs), atol=1e-9)
        assert answer.orientation_error_deg is None
        doc = solution_to_dict(cmu_model.limb, answer)
        assert doc["end_effector_orientation_wxyz"] == answer.orientation.tolist()
        assert doc["orientation_error_deg"] is None and doc["tracked"] is False


def test_refine_meets_position_and_orientation_inside_the_regions(cmu_solver, cmu_model, clip, inside_limits):
    frames = range(0, len(clip.dofs), 10)
    met = []
    for f in frames:
        wanted = true_orientation(cmu_model, clip.dofs[f])
        answer = cmu_solver.solve(clip.targets[f], refine=True, orientation=wanted)
        assert answer.error <= cmu_model.default_tolerance * (1 + 1e-9)
        assert answer.orientation_error_deg == pytest.approx(angle_deg(answer.orientation, wanted), abs=1e-4)
        assert inside_limits(cmu_model, answer.dofs)
        met.append(answer.orientation_error_deg <= 1.0)
    assert np.mean(met) >= 0.95


def inner_errors(solver, model, held, every: int = 10) -> tuple[float, float]:
    """Mean inner-joint error of refined answers on every ``every``-th held-out frame: position
    only, and with each frame's true end-effector orientation."""
    frames = np.arange(0, len(held.dofs), every)
    truth = held.positions[frames, 1:-1]
    plain = np.array([solver.solve(held.targets[f], refine=True).positions[1:-1] for f in frames])
    oriented = np.array([solver.solve(held.targets[f], refine=True,
                                      orientation=true_orientation(model, held.dofs[f])).positions[1:-1]
                         for f in frames])
    return (float(np.linalg.norm(plain - truth, axis=-1).mean()),
            float(np.linalg.norm(oriented - truth, axis=-1).mean()))


def test_orientation_makes_the_answer_more_natural(cmu_solver, cmu_model, clip):
    plain, oriented = inner_errors(cmu_solver, cmu_model, clip)
    assert oriented <= 0.3 * plain, (oriented, plain)


def test_lookup_searches_position_and_orientation_together(cmu_solver, cmu_model):
    """At a neuron's own end effector, asking for its orientation draws the estimate toward it:
    the neighbours are the neurons of least combined cost, the neuron itself among them, and
    the answer's orientation is nearer the one asked for than the plain answer's."""
    table = cmu_model.fk_table
    for n in (3, 40, 200):
        target, wanted = table.end_effectors[n], table.orientations[n]
        plain, oriented = cmu_solver.solve(target), cmu_solver.solve(target, orientation=wanted)
        costs = cmu_solver.costs(target, Goal.of(wanted))
        assert costs[n] == pytest.approx(0.0, abs=1e-9) and costs[oriented.neuron] <= np.sort(costs)[32]
        assert oriented.orientation_error_deg < angle_deg(plain.orientation, wanted)


def test_position_wins_when_the_orientation_cannot_be_met(cmu_solver, cmu_model, clip, inside_limits):
    target = clip.targets[200]
    upside_down = (Rotation.from_quat([1.0, 0.0, 0.0, 0.0]) *  # half a turn about X: no foot can point there
                   Rotation.from_quat(np.roll(true_orientation(cmu_model, clip.dofs[200]), -1))).as_quat()
    wanted = np.roll(upside_down, 1)
    answer = cmu_solver.solve(target, refine=True, orientation=wanted)
    assert answer.error <= cmu_model.default_tolerance * (1 + 1e-9)
    assert answer.reachable
    assert answer.orientation_error_deg > 30.0  # reported, not hidden
    assert inside_limits(cmu_model, answer.dofs)


def test_a_hint_swings_the_knee_toward_its_side(cmu_solver, cmu_model):
    """A pole target on one side of the hip → target axis swings the knee toward that side, as
    far as the joint regions let it, and the target is still reached."""
    table = cmu_model.fk_table
    toward, count = 0, 0
    for n in range(0, len(table.end_effectors), 11):
        target = table.end_effectors[n]
        axis = target / np.linalg.norm(target)
        plain = cmu_solver.solve(target, refine=True)
        knee = plain.positions[1] - np.dot(plain.positions[1], axis) * axis
        if np.linalg.norm(knee) < 0.05 * cmu_model.limb.limb_length:
            continue  # a straight leg: no side to swing from
        side = np.cross(axis, knee)  # a quarter turn round the axis from where the knee is
        side /= np.linalg.norm(side)
        hinted = cmu_solver.solve(target, refine=True, hint=target * 0.5 + 3.0 * side * cmu_model.limb.limb_length)
        assert hinted.error <= cmu_model.default_tolerance * (1 + 1e-9)
        moved = hinted.positions[1] - np.dot(hinted.positions[1], axis) * axis
        count += 1
        toward += np.dot(moved, side) > np.dot(knee, side) + 1e-6
    assert count >= 20
    assert toward >= 0.9 * count, (toward, count)


def test_the_true_knee_as_hint_makes_the_answer_more_natural(cmu_solver, clip):
    frames = np.arange(0, len(clip.dofs), 10)
    truth = clip.positions[frames, 1:-1]
    plain = np.array([cmu_solver.solve(clip.targets[f], refine=True).positions[1:-1] for f in frames])
    hinted = np.array([cmu_solver.solve(clip.targets[f], refine=True, hint=clip.positions[f, 1]).positions[1:-1]
                       for f in frames])
    error = lambda p: np.linalg.norm(p - truth, axis=-1).mean()  # noqa: E731
    assert error(hinted) <= 0.4 * error(plain), (error(hinted), error(plain))


def test_candidates_rank_by_the_combined_cost(cmu_solver, cmu_model, clip):
    f = 250
    wanted = true_orientation(cmu_model, clip.dofs[f])
    ranked = cmu_solver.candidates(clip.targets[f], max_candidates=8, orientation=wanted)
    errors = [c.orientation_error_deg for c in ranked]
    assert errors[0] == min(errors) or len(ranked) == 1
    plain = cmu_solver.candidates(clip.targets[f], max_candidates=8)
    assert ranked[0].orientation_error_deg <= angle_deg(plain[0].orientation, wanted) + 1e-9


@pytest.mark.parametrize("orientation, message", [
    ([1.0, 1.0, 0.0, 0.0], "unit quaternion"),
    ([1.0, 0.0, 0.0], "4 numbers"),
    ([float("nan"), 0.0, 0.0, 1.0], "finite"),
])
def test_bad_orientations_are_refused_by_name(cmu_solver, clip, orientation, message):
    with pytest.raises(ValueError, match=message):
        cmu_solver.solve(clip.targets[0], orientation=orientation)


def test_a_hint_beside_a_target_out_of_reach_ends_near_its_nearest_end_soon(cmu_solver, cmu_model):
    """Out of reach, the hint's compromise only leads somewhere to start from: CCD and damped steps
    from there find the nearest end about as near as an unhinted refine does, in tens of
    iterations rather than hundreds of damped steps sliding along the nearest postures."""
    L = cmu_model.limb.limb_length
    rng = np.random.default_rng(5)
    targets, hints = rng.uniform(-L, L, (60, 3)), rng.uniform(-L, L, (60, 3))
    pairs = [(cmu_solver.solve(t, True, 0.0, 10_000, hint=h), cmu_solver.solve(t, True, 0.0, 10_000))
             for t, h in zip(targets, hints)]
    far = [(hinted, alone) for hinted, alone in pairs if not alone.reachable]
    assert len(far) >= 40
    gaps = np.array([(hinted.error - alone.error) / L for hinted, alone in far])
    iterations = np.median([hinted.iterations for hinted, _ in far])
    # (A hint can lead to another family of the nearest postures: one target ends 18 % of the
    # limb farther than unhinted, as it did before this rule.)
    assert gaps.mean() < 0.01 and gaps.max() < 0.25
    assert iterations < 150


def test_bad_weights_and_hints_are_refused_by_name(cmu_solver, clip):
    q = [1.0, 0.0, 0.0, 0.0]
    with pytest.raises(ValueError, match="orientation_weight"):
        cmu_solver.solve(clip.targets[0], orientation=q, orientation_weight=1.5)
    with pytest.raises(ValueError, match="hint_weight"):
        cmu_solver.solve(clip.targets[0], hint=[0.0, 0.0, 1.0], hint_weight=-0.1)
    with pytest.raises(ValueError, match="hint"):
        cmu_solver.solve(clip.targets[0], hint=[0.0, 1.0])
    with pytest.raises(ValueError, match=r"orientations\[1\]"):
        cmu_solver.solve_batch(clip.targets[:2], orientations=[q, [2.0, 0.0, 0.0, 0.0]])
    with pytest.raises(ValueError, match="one entry per target"):
        cmu_solver.solve_batch(clip.targets[:2], hints=[[0.0, 0.0, 1.0]])


def test_batch_orientations_with_null_entries(cmu_solver, cmu_model, clip):
    wanted = true_orientation(cmu_model, clip.dofs[10])
    batch = cmu_solver.solve_batch(clip.targets[[10, 11]], refine=True, orientations=[wanted, None])
    assert batch[0].orientation_error_deg is not None and batch[0].orientation_error_deg < 1.0
    assert batch[1].orientation_error_deg is None
    single = cmu_solver.solve(clip.targets[10], refine=True, orientation=wanted)
    np.testing.assert_allclose(batch.dofs[0], single.dofs)


def test_hand_chain_meets_the_hand_orientation(mocap_file):
    """A hand model (shoulder, elbow, wrist, rhand → fingers): the hand's orientation halves the
    inner-joint error at least."""
    from iik_core.model import load_training_data, train_model
    from iik_core.solver import Solver

    paths = [mocap_file("cmu", "131_01.bvh"), mocap_file("cmu", "131_02.bvh")]
    data = load_training_data(paths, ["RightShoulder", "RightElbow", "RightWrist", "rhand"], "RFingers")
    model = train_model("cmu", "right_hand", data, progress=False)
    solver = Solver(model)
    held = load_heldout(model, [mocap_file("cmu", "131_03.bvh")])[0][0]
    plain, oriented = inner_errors(solver, model, held)
    assert oriented <= 0.5 * plain, (oriented, plain)


def test_a_zero_length_end_effector_is_refused(mocap_file):
    from iik_core.bvh import BVHError
    from iik_core.model import load_training_data

    with pytest.raises(BVHError, match="zero offset"):
        load_training_data([mocap_file("cmu", "131_01.bvh")], ["RightShoulder", "RightElbow", "RightWrist"], "rhand")


def test_zero_weights_ask_for_nothing(cmu_solver, cmu_model, clip):
    """Weight 0 gives the position-only answer, and the orientation error is still reported."""
    target = clip.targets[300]
    plain = cmu_solver.solve(target, refine=True)
    wanted = true_orientation(cmu_model, clip.dofs[300])
    weightless = cmu_solver.solve(target, refine=True, orientation=wanted, orientation_weight=0.0,
                                  hint=clip.positions[300, 1], hint_weight=0.0)
    np.testing.assert_array_equal(weightless.dofs, plain.dofs)
    assert weightless.orientation_error_deg == pytest.approx(angle_deg(plain.orientation, wanted), abs=1e-6)
