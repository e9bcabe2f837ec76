"""Solve, batch solve and candidates against brute force over the map; the Solution object."""
from __future__ import annotations

import numpy as np
import pytest

from iik_core.serialize import batch_to_dicts, model_detail, model_summary, solution_to_dict
from iik_core.solver import Solver


@pytest.fixture(scope="module")
def targets(heldout, cmu_model):
    """Held-out toe positions plus random points around the limb (some out of reach)."""
    rng = np.random.default_rng(9)
    L = cmu_model.limb.limb_length
    return np.vstack([heldout.targets, rng.uniform(-1.2 * L, 1.2 * L, (60, 3))])


@pytest.fixture(scope="module")
def fk_ends(cmu_model, ref_fk):
    """Every neuron's end effector, recomputed independently from its weights."""
    limb = cmu_model.limb
    return ref_fk(limb.offsets, limb.end_offset, limb.axes, cmu_model.neuron_dofs)


def test_fk_table_holds_every_neurons_positions_and_quaternions(cmu_model, fk_ends, ref_quaternions):
    table = cmu_model.fk_table
    n = cmu_model.posture_map.n_neurons
    assert table.positions.shape == (n, 4, 3) and table.quaternions.shape == (n, 3, 4)
    np.testing.assert_allclose(table.positions, fk_ends, atol=1e-9)
    np.testing.assert_array_equal(table.end_effectors, table.positions[:, -1])
    for i in range(0, n, 37):
        np.testing.assert_allclose(table.quaternions[i], ref_quaternions(cmu_model.limb.axes, cmu_model.neuron_dofs[i]),
                                   atol=1e-9)


def test_plain_answers_are_expected_postures_inside_the_regions(cmu_model, cmu_solver, targets, fk_ends,
                                                                inside_limits):
    """An unrefined answer is the expected posture of the target (tests/test_expected.py checks
    the estimate itself): inside the joint regions, its end effector where its channels put it,
    and its neuron among the map's nearest to the target."""
    space = cmu_model.space
    for target in targets:
        s = cmu_solver.solve(target)
        distances = np.linalg.norm(fk_ends[:, -1] - target, axis=1)
        assert distances[s.neuron] <= np.sort(distances)[min(32, len(distances) - 1)] + 1e-9
        expected, neuron = cmu_solver.expected(target)
        assert neuron == s.neuron and space.distance(space.from_channels(s.dofs), expected) < 1e-6
        assert inside_limits(cmu_model, s.dofs[None]).all()
        assert s.error == pytest.approx(np.linalg.norm(s.positions[-1] - target), abs=1e-9)
        assert s.refined is False and s.iterations == 0
        np.testing.assert_array_equal(s.end_effector, s.positions[-1])


def test_plain_answers_are_nearer_the_target_than_the_nearest_neuron_on_held_out_motion(cmu_solver, heldout,
                                                                                         fk_ends):
    """The local-linear term puts the estimate's end effector nearer the target than a sample of
    the map would be: the held-out mean error falls below the nearest neuron's."""
    mine = [cmu_solver.solve(t).error for t in heldout.targets]
    nearest = [np.min(np.linalg.norm(fk_ends[:, -1] - t, axis=1)) for t in heldout.targets]
    assert np.mean(mine) < np.mean(nearest)


def test_solution_positions_are_the_forward_kinematics_of_its_dofs(cmu_model, cmu_solver, heldout, ref_fk,
                                                                    ref_quaternions):
    limb = cmu_model.limb
    for target in heldout.targets[::5]:
        for s in (cmu_solver.solve(target), cmu_solver.solve(target, refine=True)):
            np.testing.assert_allclose(s.positions, limb.forward(s.dofs), atol=1e-9)
            np.testing.assert_allclose(s.positions, ref_fk(limb.offsets, limb.end_offset, limb.axes, s.dofs)[0],
                                       atol=1e-9)
            np.testing.assert_allclose(s.quaternions, ref_quaternions(limb.axes, s.dofs), atol=1e-9)
            assert s.error == pytest.approx(np.linalg.norm(s.positions[-1] - target), abs=1e-9)


def test_reachable_flag_of_lookups(cmu_model, cmu_solver, heldout):
    # True toe positions of a real hop: inside the reach of the limb.
    assert all(cmu_solver.solve(t).reachable for t in heldout.targets)
    L = cmu_model.limb.limb_length
    for far in ([0, -1.5 * L, 0], [2 * L, 0, 0], [0, 0, -10 * L], [1e6, 1e6, 1e6]):
        assert cmu_solver.solve(far).reachable is False


def test_nearest_reach_bounds_every_posture_inside_the_limits(cmu_model, fk_ends, ref_fk):
    """No posture inside the joint regions (the map's neurons, random ones) puts the end effector
    nearer the first joint than ``nearest_reach``, and some come close to it."""
    ws, limb, space = cmu_model.workspace, cmu_model.limb, cmu_model.limb.space
    nearest = ws.nearest_reach
    sampled = cmu_model.limits.sample(space, 20_000, np.random.default_rng(3))
    ends = ref_fk(limb.offsets, limb.end_offset, limb.axes, space.to_channels(sampled))[:, -1]
    reaches = np.concatenate([np.linalg.norm(fk_ends[:, -1], axis=1), np.linalg.norm(ends, axis=1)])
    assert reaches.min() >= nearest - 1e-9
    assert reaches.min() < nearest + 4 * ws.cell  # a bound that holds, not one far below every posture
    assert 0 < nearest < 0.5 * limb.limb_length  # a leg folds its toe well inside its length


def test_a_unit_ratio_is_found_for_a_reachable_target_in_another_unit(cmu_model, heldout):
    ws = cmu_model.workspace
    toes = heldout.targets[::40]
    assert all(ws.unit_ratio(t) is None for t in toes)  # inside the grid: nothing to suggest
    assert [ws.unit_ratio(t / 100) for t in toes] == [100.0] * len(toes)  # "metres" sent to the model
    assert [ws.unit_ratio(t * 100) for t in toes] == [0.01] * len(toes)
    # The inch ratios only for a target already out of place (too near or far): a target just out
    # of reach may fit after a small factor by chance.
    inches = toes * 2.54
    found = [ws.unit_ratio(t, out_of_place=True) for t in inches if not ws.contains_one(t)]
    assert found and all(ratio == pytest.approx(1 / 2.54) for ratio in found)
    assert all(ws.unit_ratio(t) is None for t in inches if not ws.contains_one(t))


def test_k_nearest_neurons_are_the_brute_force_k_nearest(cmu_solver, targets, fk_ends):
    index = cmu_solver._index
    for t in targets[::7]:
        distances = np.linalg.norm(fk_ends[:, -1] - t, axis=1)
        for k in (1, 2, 33, 200):
            got_d, got = index.query_k(t, k)
            expected = np.sort(distances)[:k]
            np.testing.assert_allclose(got_d, expected, rtol=1e-9, atol=1e-9)
            np.testing.assert_allclose(distances[got], got_d, rtol=1e-9, atol=1e-9)
            assert len(set(got.tolist())) == k
    assert index.query_k(targets[0], 10 ** 6)[1].shape == (index.n,)  # k beyond the map: all of it
    with pytest.raises(ValueError, match="k must be at least 1"):
        index.query_k(targets[0], 0)


def test_solve_batch_equals_per_target_solve(cmu_solver, targets):
    batch = cmu_solver.solve_batch(targets)
    assert len(batch) == len(targets)
    assert batch.dofs.shape == (len(targets), 9) and batch.positions.shape == (len(targets), 4, 3)
    for i, target in enumerate(targets):
        single = cmu_solver.solve(target)
        item = batch[i]
        assert item.neuron == single.neuron
        assert item.error == pytest.approx(single.error, abs=1e-12)
        assert item.reachable == single.reachable
        np.testing.assert_array_equal(item.dofs, single.dofs)
        np.testing.assert_array_equal(item.positions, single.positions)
        np.testing.assert_array_equal(item.quaternions, single.quaternions)


def test_refined_batch_equals_per_target_refine(cmu_solver, heldout):
    targets = heldout.targets[::8]
    batch = cmu_solver.solve_batch(targets, refine=True)
    assert batch.refined is True
    for i, target in enumerate(targets):
        single = cmu_solver.solve(target, refine=True)
        item = batch[i]
        assert (item.neuron, item.iterations, item.reachable, item.refined) == (
            single.neuron, single.iterations, single.reachable, True)
        np.testing.assert_allclose(item.dofs, single.dofs, atol=1e-12)
        assert item.error == pytest.approx(single.error, abs=1e-12)


def test_empty_batch(cmu_solver):
    batch = cmu_solver.solve_batch(np.zeros((0, 3)))
    assert len(batch) == 0 and batch.dofs.shape == (0, 9)


# --- candidates ---------------------------------------------------------------------


def test_candidates_are_distinct_sorted_and_start_with_the_solution(cmu_model, cmu_solver, heldout, fk_ends):
    separation = 2 * cmu_model.posture_map.params.radius
    radius = cmu_model.default_max_distance
    assert radius == pytest.approx(0.05 * cmu_model.limb.limb_length)
    several = 0
    for target in heldout.targets[::4]:
        found = cmu_solver.candidates(target, max_candidates=8)
        assert 1 <= len(found) <= 8
        errors = [c.error for c in found]
        distances = np.linalg.norm(fk_ends[:, -1] - target, axis=1)
        for c in found:  # each mode answers with its expected posture; neuron is the mode's seed
            assert c.error == pytest.approx(np.linalg.norm(c.positions[-1] - target), abs=1e-9)
            np.testing.assert_allclose(c.positions, cmu_model.limb.forward(c.dofs), atol=1e-9)
            assert c.refined is False
        if len(found) > 1:
            several += 1
            assert all(distances[c.neuron] <= radius + 1e-9 for c in found)
        space = cmu_model.space
        postures = cmu_model.posture_map.weights[[c.neuron for c in found]]
        for a in range(len(found)):
            for b in range(a + 1, len(found)):  # distinct as rotations (each joint's angle), whatever the channels
                assert space.distance(postures[a], postures[b]) > separation
        # Fewer than asked for: every neuron within reach of the target belongs to a family already offered.
        if len(found) < 8:
            near = np.flatnonzero(distances <= radius)
            for n in near:
                assert np.min(space.distance(postures, cmu_model.posture_map.weights[n])) <= separation + 1e-9
    assert several > 0, "no held-out target offered more than one posture family"


def test_candidates_limits_and_options(cmu_model, cmu_solver, heldout):
    target = heldout.targets[10]
    assert len(cmu_solver.candidates(target, max_candidates=1)) == 1
    many = cmu_solver.candidates(target, max_candidates=50, max_distance=0.2 * cmu_model.limb.limb_length,
                                 separation=5.0)
    assert len(many) >= len(cmu_solver.candidates(target, max_candidates=50))
    seeds = cmu_model.posture_map.weights[[c.neuron for c in many]]
    assert all(cmu_model.space.distance(a, b) > 5.0 for i, a in enumerate(seeds) for b in seeds[i + 1:])
    # Nothing within max_distance: the single nearest posture is still offered.
    far = [0.0, 5 * cmu_model.limb.limb_length, 0.0]
    lone = cmu_solver.candidates(far, max_candidates=4)
    assert len(lone) == 1 and lone[0].neuron == cmu_solver.solve(far).neuron and lone[0].reachable is False
    np.testing.assert_array_equal(lone[0].dofs, cmu_solver.solve(far).dofs)
    with pytest.raises(ValueError):
        cmu_solver.candidates(target, max_candidates=0)


# --- bad input ---------------------------------------------------------------------


BAD_TARGETS = [
    [np.nan, 0.0, 0.0],
    [0.0, np.inf, 0.0],
    [0.0, 0.0, -np.inf],
    [1.0, 2.0],
    [1.0, 2.0, 3.0, 4.0],
    [[1.0, 2.0, 3.0]],
    [],
    5.0,
]


@pytest.mark.parametrize("target", BAD_TARGETS, ids=repr)
def test_bad_targets_raise_value_error(cmu_solver, target):
    with pytest.raises(ValueError):
        cmu_solver.solve(target)
    with pytest.raises(ValueError):
        cmu_solver.solve(target, refine=True)
    with pytest.raises(ValueError):
        cmu_solver.candidates(target)


@pytest.mark.parametrize(
    "targets",
    [np.array([[0.0, -10.0, 0.0], [np.nan, 0.0, 0.0]]), np.array([[0.0, np.inf, 0.0]]),
     np.zeros((2, 2)), np.zeros((4, 4)), np.zeros(6), np.zeros((2, 3, 1))],
    ids=["nan", "inf", "2x2", "4x4", "flat-6", "2x3x1"],
)
def test_bad_batches_raise_value_error(cmu_solver, targets):
    with pytest.raises(ValueError):
        cmu_solver.solve_batch(targets)


# --- the contract's JSON ----------------------------------------------------------------


def test_solution_to_dict_follows_the_contract(cmu_model, cmu_solver, heldout, check_solution):
    limb = cmu_model.limb
    for target in heldout.targets[:3]:
        for s in (cmu_solver.solve(target), cmu_solver.solve(target, refine=True)):
            doc = solution_to_dict(limb, s)
            check_solution(doc, limb.joint_names, limb.channels, target)
            assert doc["refined"] is s.refined and doc["neuron"] == s.neuron
            assert doc["positions"] == s.positions.tolist()  # full float precision
    free = solution_to_dict(limb, cmu_solver.refine(heldout.targets[0], np.zeros(9)))
    assert free["neuron"] is None


def test_batch_to_dicts_equals_per_solution_dicts(cmu_model, cmu_solver, heldout):
    batch = cmu_solver.solve_batch(heldout.targets[:5])
    assert batch_to_dicts(cmu_model.limb, batch) == [solution_to_dict(cmu_model.limb, batch[i]) for i in range(5)]


def test_model_summary_and_detail(cmu_model):
    summary = model_summary(cmu_model)
    assert summary == {
        "id": "cmu/right_leg", "skeleton": "cmu", "limb": "right_leg",
        "joints": ["RightHip", "RightKnee", "RightAnkle"], "end_effector_joint": "RightToe", "dof": 9,
        "neurons": cmu_model.posture_map.n_neurons, "limb_length": cmu_model.limb.limb_length,
    }
    detail = model_detail(cmu_model)
    assert detail["channels"] == [["Zrotation", "Yrotation", "Xrotation"]] * 3
    assert detail["dof_ranges"] == [[float(a), float(b)] for a, b in zip(cmu_model.ranges.lo, cmu_model.ranges.hi)]
    clips = detail["training"]["clips"]
    assert [c["name"] for c in clips] == ["131_01.bvh", "131_02.bvh"]
    assert all(len(c["sha256"]) == 64 and c["frames"] > 0 for c in clips)
    assert detail["training"]["parameters"]["radius"] == 10.0


def test_solver_on_a_second_skeleton(dm_model, dm_solver, ref_fk):
    limb = dm_model.limb
    rng = np.random.default_rng(4)
    for target in rng.uniform(-0.8, 0.8, (30, 3)):
        s = dm_solver.solve(target)
        assert s.error == pytest.approx(np.linalg.norm(s.positions[-1] - target), abs=1e-12)
        np.testing.assert_allclose(s.positions, limb.forward(s.dofs), atol=1e-9)
        assert s.quaternions.shape == (3, 4)
    assert isinstance(Solver(dm_model).solve([0, -0.5, 0]).neuron, int)
