"""Tracking (iik_core.tracking through Solver.solve(previous=...)): exact, inside the regions,
continuous, natural; reset, teleport and sequences; noise is not amplified.

The streamed motion is the held-out hop 131_03, never seen by the model (trained on the walks
131_01 + 131_02), fed frame by frame in order.
"""
from __future__ import annotations

import numpy as np
import pytest

from iik_core.eval.heldout import load_heldout
from iik_core.kinematics import forward_positions
from iik_core.posture import toward
from iik_core.refine import refine_dls
from iik_core.tracking import UNREACHED_SLACK

FRAMES = slice(300, 700)  # the hop itself: the fastest part of the clip


@pytest.fixture(scope="module")
def clip(cmu_model, cmu_paths):
    clips, _ = load_heldout(cmu_model, [cmu_paths["131_03"]])
    return clips[0]


def stream(solver, targets, **goal):
    previous, out = None, []
    for i, t in enumerate(targets):
        extra = {k: v[i] for k, v in goal.items()}
        answer = solver.solve(t, refine=True, **extra) if previous is None else \
            solver.solve(t, previous=previous, **extra)
        previous = answer.dofs
        out.append(answer)
    return out


@pytest.fixture(scope="module")
def tracked(cmu_solver, clip):
    return stream(cmu_solver, clip.targets[FRAMES])


@pytest.fixture(scope="module")
def stateless(cmu_solver, clip):
    return [cmu_solver.solve(t, refine=True) for t in clip.targets[FRAMES]]


def test_tracked_answers_reach_the_targets_inside_the_regions(cmu_model, tracked, clip, inside_limits):
    tolerance = cmu_model.default_tolerance
    errors = np.array([a.error for a in tracked])
    assert np.all(errors <= tolerance * (1 + 1e-9)), f"worst {errors.max()} > {tolerance}"
    for a, t in zip(tracked, clip.targets[FRAMES]):
        assert a.reachable and a.refined
        assert np.linalg.norm(a.positions[-1] - t) == pytest.approx(a.error, abs=1e-12)
    dofs = np.array([a.dofs for a in tracked])
    assert inside_limits(cmu_model, dofs).all()
    assert all(a.tracked for a in tracked[1:])
    assert not tracked[0].tracked  # the first frame of a track is the stateless answer


def test_tracking_is_as_smooth_as_the_capture_and_stateless_is_not(cmu_model, tracked, stateless, clip):
    space = cmu_model.space
    capture = space.rotation_changes(clip.dofs[FRAMES]).max()
    ours = space.rotation_changes(np.array([a.dofs for a in tracked])).max()
    alone = space.rotation_changes(np.array([a.dofs for a in stateless])).max()
    assert ours <= 2.0 * capture, (ours, capture)
    assert alone > 2.0 * capture  # the pops tracking removes: if this fails the test shows nothing
    knee = lambda answers: np.linalg.norm(np.diff([a.positions[1] for a in answers], axis=0), axis=1).max()  # noqa: E731
    capture_knee = np.linalg.norm(np.diff(clip.positions[FRAMES, 1], axis=0), axis=1).max()
    assert knee(tracked) <= 2.0 * capture_knee


def test_tracking_stays_natural(tracked, stateless, clip):
    truth = clip.positions[FRAMES]
    inner = lambda answers: np.linalg.norm(np.array([a.positions[1:-1] for a in answers]) - truth[:, 1:-1], axis=-1).mean()  # noqa: E731
    assert inner(tracked) <= inner(stateless)


def test_continuity_along_a_constructed_smooth_path(cmu_solver, cmu_model):
    """A path between two real postures, interpolated in posture space and sampled densely:
    consecutive tracked answers change by little more than the path's own steps."""
    kin, weights, space = cmu_solver.kinematics, cmu_model.posture_map.weights, cmu_model.space
    a, b = weights[0], weights[len(weights) // 2]
    path = np.empty((200, space.size))
    for row, s in zip(path, np.linspace(0.0, 1.0, 200)):
        toward(a, b, s, space.kinds, space.coord_start, row)
    targets = np.array([forward_positions(kin, q)[-1] for q in path])
    answers = stream(cmu_solver, targets)
    assert max(x.error for x in answers) <= cmu_model.default_tolerance * (1 + 1e-9)
    step = space.joint_angles(path[:-1], path[1:]).max()
    changes = space.rotation_changes(np.array([x.dofs for x in answers]))
    assert changes.max() <= 10.0 * step + 2.0, (changes.max(), step)


def test_previous_none_is_the_stateless_answer(cmu_solver, clip):
    target = clip.targets[500]
    fresh = cmu_solver.solve(target, refine=True)
    assert not fresh.tracked
    np.testing.assert_array_equal(cmu_solver.solve(target, refine=True).dofs, fresh.dofs)


def test_a_teleport_re_seeds_with_the_stateless_answer(cmu_solver, cmu_model, clip):
    previous = cmu_solver.solve(clip.targets[0], refine=True).dofs
    ends = cmu_model.fk_table.end_effectors
    far = ends[np.argmax(np.linalg.norm(ends - clip.targets[0], axis=1))]  # a real posture's, far away
    assert np.linalg.norm(far - clip.targets[0]) > 0.4 * cmu_model.limb.limb_length
    jumped = cmu_solver.solve(far, previous=previous)
    fresh = cmu_solver.solve(far, refine=True)
    assert jumped.tracked
    np.testing.assert_allclose(jumped.dofs, fresh.dofs)
    assert jumped.neuron == fresh.neuron


def test_previous_must_match_the_model(cmu_solver, clip):
    with pytest.raises(ValueError, match="previous must hold 9 values"):
        cmu_solver.solve(clip.targets[0], previous=[0.0] * 8)
    with pytest.raises(ValueError, match="previous must hold finite"):
        cmu_solver.solve(clip.targets[0], previous=[float("nan")] * 9)


def test_a_sequence_batch_is_one_track(cmu_solver, clip):
    targets = clip.targets[400:440]
    batch = cmu_solver.solve_batch(targets, sequence=True)
    assert batch.tracked and batch.refined
    one_by_one = stream(cmu_solver, targets)
    np.testing.assert_allclose(batch.dofs, np.array([a.dofs for a in one_by_one]))
    # From a given previous posture the first frame is tracked as well.
    start = one_by_one[-1].dofs
    more = cmu_solver.solve_batch(clip.targets[440:445], previous=start)
    np.testing.assert_allclose(more.dofs[0], cmu_solver.solve(clip.targets[440], previous=start).dofs)


def test_noise_is_not_amplified(cmu_solver, cmu_model, clip):
    """A tracker's jitter of 0.25 % of the limb: the noisy stream's joints change on average at
    most 1.5 x the clean stream's, and it still reaches the noisy targets."""
    targets = clip.targets[FRAMES]
    rng = np.random.default_rng(7)
    noisy = targets + rng.normal(0.0, 0.0025 * cmu_model.limb.limb_length, targets.shape)
    clean = cmu_model.space.rotation_changes(np.array([a.dofs for a in stream(cmu_solver, targets)])).max(axis=1)
    jittered = stream(cmu_solver, noisy)
    shaky = cmu_model.space.rotation_changes(np.array([a.dofs for a in jittered])).max(axis=1)
    assert shaky.mean() <= 1.5 * clean.mean(), (shaky.mean(), clean.mean())
    assert max(a.error for a in jittered) <= cmu_model.default_tolerance * (1 + 1e-9)


def test_near_a_straight_knee_a_small_move_is_a_small_change(cmu_solver, cmu_model):
    """The most extended real posture (the knee nearly straight, a singular configuration):
    a target moved by 0.1 % of the limb changes no joint by more than a couple of degrees."""
    kin = cmu_solver.kinematics
    reach = np.linalg.norm(cmu_model.fk_table.end_effectors, axis=1)
    posture = cmu_model.neuron_dofs[int(np.argmax(reach))]
    end = forward_positions(kin, cmu_model.space.from_channels(posture))[-1]
    length = cmu_model.limb.limb_length
    for direction in np.eye(3):
        answer = cmu_solver.solve(end + 0.001 * length * direction, previous=posture)
        if not answer.reachable:
            continue  # straight out of reach: nothing to follow
        change = cmu_model.space.rotation_changes(np.array([posture, answer.dofs])).max()
        assert change < 3.0, (direction, change)


def test_a_correction_is_spread_over_the_chain(cmu_solver, cmu_model, clip):
    """Moving the target by 1 % of the limb: the tracked answer turns its most-turned joint less
    than the ankle alone would have to turn to make the same correction. The track has followed
    the clip for a while first, so that its answer is settled near the natural goal and the
    frame's change is the correction rather than a step toward that goal."""
    kin, length = cmu_solver.kinematics, cmu_model.limb.limb_length
    posture = cmu_solver.solve(clip.targets[480], refine=True).dofs
    for target in clip.targets[481:501]:
        posture = cmu_solver.solve(target, previous=posture).dofs
    coords = cmu_model.space.from_channels(posture)
    points = forward_positions(kin, coords)
    foot = points[-1] - points[-2]
    sideways = np.cross(foot, [0.0, 1.0, 0.0])  # a move the ankle alone can make: across the foot
    target = points[-1] + 0.01 * length * sideways / np.linalg.norm(sideways)
    spread = cmu_solver.solve(target, previous=posture)
    alone = refine_dls(kin.unlimited(), coords, target, cmu_model.default_tolerance, 100, length,
                       free=np.array([0, 0, 1]))
    assert alone.error <= 0.05 * 0.01 * length  # the ankle alone makes (nearly all of) the correction
    spread_change = cmu_model.space.rotation_changes(np.array([posture, spread.dofs])).max()
    alone_change = cmu_model.space.joint_angles(coords, alone.coords).max()
    assert spread_change < alone_change, (spread_change, alone_change)


def test_tracking_composes_with_orientation(cmu_solver, cmu_model, clip, inside_limits):
    from iik_core.kinematics import frame_quaternion

    frames = clip.dofs[FRAMES][::4]
    targets = clip.targets[FRAMES][::4]
    wanted = [frame_quaternion(f) for f in cmu_model.limb.end_frames(frames)]
    answers = stream(cmu_solver, targets, orientation=wanted)
    assert all(a.error <= cmu_model.default_tolerance * (1 + 1e-9) for a in answers)
    met = np.mean([a.orientation_error_deg <= 1.0 for a in answers])
    assert met >= 0.95
    assert inside_limits(cmu_model, np.array([a.dofs for a in answers])).all()


def test_the_natural_goal_is_the_solvers_expected_posture(cmu_solver, clip):
    """Step 2's goal is the estimate every stateless answer starts from, with and without an
    orientation (tests/test_expected.py checks the estimate itself)."""
    from iik_core import flat as fx
    from iik_core.goal import Goal
    from iik_core.tracking import _PLAIN_ASKED, ASK_ORIENTATION, ASK_ORIENTATION_WEIGHT, _natural_goal

    fl, it = cmu_solver.flat.floats, cmu_solver.flat.ints
    kin = fx.kinematics(fl, it)
    space = cmu_solver.space
    for t in clip.targets[::25]:
        for wanted in (None, cmu_solver.orientations[7]):
            asked = _PLAIN_ASKED.copy()
            if wanted is not None:
                asked[ASK_ORIENTATION_WEIGHT], asked[ASK_ORIENTATION:ASK_ORIENTATION + 4] = 1.0, wanted
            goal = np.empty(space.size)
            neuron = _natural_goal(fl, it, kin, asked, t, goal)
            expected, best = cmu_solver.expected(t, Goal.of(wanted) if wanted is not None else Goal())
            assert neuron == best
            np.testing.assert_allclose(goal, expected, rtol=0, atol=1e-12)


def test_an_out_of_reach_target_ends_the_search_once_steps_stop_gaining(cmu_solver, cmu_model, inside_limits):
    # Beyond the farthest end effector of the map (straight out from the hip): no posture in
    # the table reaches it. The frame tries several starts (module notes, step 5); each search
    # must end once its steps stop gaining rather than slide along the postures nearest the
    # target until the iteration budget is spent (which took 276 to 551 iterations in all
    # here), and the frame must still end as near the target as a stateless answer.
    from iik_core.solver import DEFAULT_MAX_ITERATIONS

    length = cmu_model.limb.limb_length
    ends = cmu_solver.end_effectors
    far = int(np.argmax(np.linalg.norm(ends, axis=1)))
    previous = cmu_model.neuron_dofs[far]
    for beyond in (0.1, 0.2, 0.3):  # limb lengths past that end effector, under the teleport distance
        target = ends[far] * (1.0 + beyond * length / np.linalg.norm(ends[far]))
        answer = cmu_solver.solve(target, previous=previous)
        stateless = cmu_solver.solve(target, refine=True)
        assert answer.tracked and not answer.reachable
        assert answer.iterations < 2 * DEFAULT_MAX_ITERATIONS, (beyond, answer.iterations)
        assert inside_limits(cmu_model, answer.dofs)
        # Local searches both: within the slack the tracker allows its search from the previous answer.
        assert answer.error <= stateless.error + UNREACHED_SLACK * length, (beyond, answer.error, stateless.error)


@pytest.fixture(scope="module")
def arm_solver(cmu_paths):
    from iik_core.model import load_training_data, train_model
    from iik_core.solver import Solver

    data = load_training_data([cmu_paths["131_01"], cmu_paths["131_02"]], ["RightShoulder", "RightElbow"],
                              "RightWrist")
    return Solver(train_model("cmu", "right_arm", data, progress=False))


def test_a_target_moving_out_of_reach_keeps_the_limb_still_and_as_near_as_stateless(arm_solver, inside_limits):
    # A VR hand held past the arm's reach, moving round a small circle: every frame is as near
    # the target as each frame alone gets, and the arm stays in the family of postures it is
    # in rather than being dragged toward each frame's natural goal.
    model, length = arm_solver.model, arm_solver.limb.limb_length
    ends = arm_solver.end_effectors
    far = int(np.argmax(np.linalg.norm(ends, axis=1)))
    axis = ends[far] / np.linalg.norm(ends[far])
    u = np.cross(axis, [0.0, 0.0, 1.0])
    u /= np.linalg.norm(u)
    v = np.cross(axis, u)
    radius = np.linalg.norm(ends[far]) + 0.1 * length
    previous, answers, local, last = model.neuron_dofs[far], [], [], model.neuron_dofs[far]
    for angle in np.linspace(0.0, 2.0 * np.pi, 200):
        target = radius * (axis * np.cos(0.3) + np.sin(0.3) * (u * np.cos(angle) + v * np.sin(angle)))
        answer = arm_solver.solve(target, previous=previous)
        assert not answer.reachable
        assert answer.error <= arm_solver.solve(target, refine=True).error + UNREACHED_SLACK * length
        previous = answer.dofs
        answers.append(answer.dofs)
        last = arm_solver.refine(target, last).dofs  # the plain local search from the last answer
        local.append(last)
    changes = model.space.rotation_changes(np.array(answers)).max(axis=1)
    # No more motion than the local search from the last answer itself makes (1.19 deg a frame
    # here, 1.21 tracked; dragged toward each frame's natural goal, it was 1.66).
    assert changes.mean() <= 1.1 * model.space.rotation_changes(np.array(local)).max(axis=1).mean(), changes.mean()
    assert inside_limits(model, np.array(answers)).all()
