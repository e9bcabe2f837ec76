"""The expected posture (iik_core.expected) against a reference written here with numpy and
scipy's rotations: the neighbours, the weights, the rotation mean, the local-linear fit; and the
properties answers rely on (inside the regions, continuous, pulled by the data's density)."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from iik_core.expected import NEIGHBOURS, RIDGE, neuron_density
from iik_core.posture import BALL


def reference_estimate(model, target, k=NEIGHBOURS, ridge=RIDGE):
    """The module notes' estimate before projection, as coordinates, and its neighbours."""
    ee = model.fk_table.end_effectors
    weights, density = model.posture_map.weights, model.density
    space = model.space
    d2 = np.sum((ee - target) ** 2, axis=1)
    rows = np.argsort(d2, kind="stable")[:k + 1]
    h2 = d2[rows[-1]]
    u = d2[rows] / h2
    w = density[rows] * np.sqrt(np.clip(1.0 - u, 0.0, None))
    mean = np.empty(space.size)
    tangents = []
    for j in range(space.n_joints):
        a, b = int(space.coord_start[j]), int(space.coord_start[j + 1])
        if space.kinds[j] == BALL:
            q = weights[rows, a:b] * np.sign(weights[rows, a:b] @ weights[rows[0], a:b])[:, None]
            m = (w[:, None] * q).sum(axis=0)
            m /= np.linalg.norm(m) * np.sign(m[0] or 1.0)
            mean[a:b] = m
            turn = Rotation.from_quat(m[[1, 2, 3, 0]]).inv() * Rotation.from_quat(weights[rows, a:b][:, [1, 2, 3, 0]])
            xyzw = turn.as_quat()
            xyzw *= np.where(xyzw[:, 3:] < 0, -1.0, 1.0)
            tangents.append(2.0 * xyzw[:, :3])
        else:
            angles = weights[rows, a:b]
            mean[a:b] = (w[:, None] * angles).sum(axis=0) / w.sum()
            tangents.append((angles - mean[a:b] + 180.0) % 360.0 - 180.0)
    y = np.hstack(tangents)
    x = np.hstack([np.ones((len(rows), 1)), (ee[rows] - target) / np.sqrt(h2)])
    gram = (x * w[:, None]).T @ x + np.diag([0.0, 1.0, 1.0, 1.0]) * ridge * w.sum()
    intercept = np.linalg.solve(gram, (x * w[:, None]).T @ y)[0]
    out, col = mean.copy(), 0
    for j in range(space.n_joints):
        a, b = int(space.coord_start[j]), int(space.coord_start[j + 1])
        if space.kinds[j] == BALL:
            v = 0.5 * intercept[col:col + 3]
            turned = Rotation.from_quat(mean[[a + 1, a + 2, a + 3, a]]) * \
                Rotation.from_quat([*v, np.sqrt(max(0.0, 1.0 - v @ v))])
            xyzw = turned.as_quat()
            out[a:b] = xyzw[[3, 0, 1, 2]] * np.sign(xyzw[3] or 1.0)
            col += 3
        else:
            out[a:b] = (mean[a:b] + intercept[col:col + b - a] + 180.0) % 360.0 - 180.0
            col += b - a
    return out, rows, w


def test_density_counts_the_training_frames_each_neuron_won(cmu_model, cmu_training):
    density = cmu_model.density
    space = cmu_model.space
    weights = cmu_model.posture_map.weights
    n, frames = cmu_model.posture_map.n_neurons, len(cmu_training.coords)
    assert density.shape == (n,) and np.all(density >= 1.0)
    # Every frame is won by one neuron; a neuron that won none still counts one.
    assert frames <= density.sum() <= frames + np.sum(density == 1.0)
    # Brute force on a sample of frames: the winner is the nearest neuron in posture distance.
    sample = cmu_training.coords[::37]
    winners = [int(np.argmin(space.distance(weights, f))) for f in sample]
    expected = np.maximum(np.bincount(winners, minlength=n), 1).astype(float)
    np.testing.assert_array_equal(neuron_density(weights, sample, space.kinds, space.coord_start), expected)


def test_the_plain_answer_is_the_estimate_of_the_module_notes(cmu_model, cmu_solver, heldout):
    """Unprojected, the compiled estimate equals the reference; answers are it projected."""
    space = cmu_model.space
    checked = 0
    for target in heldout.targets[::2]:
        reference, rows, _ = reference_estimate(cmu_model, target)
        inside = cmu_model.limits.contains(space, reference[None])[0].all()
        got, neuron = cmu_solver.expected(target)
        assert neuron in rows.tolist()
        if inside:  # projection leaves a posture inside the regions as it is
            assert space.distance(got, reference) < 1e-6
            checked += 1
        answer = cmu_solver.solve(target)
        assert space.distance(space.from_channels(answer.dofs), got) < 1e-6
    assert checked > 0.8 * len(heldout.targets[::2])


def test_the_densities_weigh_the_neighbours(cmu_model, cmu_solver, heldout):
    """Raising one neighbour's density makes it the neighbour of largest weight and changes the
    estimate as the reference says it must."""
    from iik_core.solver import Solver

    space = cmu_model.space
    target = heldout.targets[60]
    _, rows, _ = reference_estimate(cmu_model, target)
    chosen = rows[len(rows) // 2]
    before, _ = cmu_solver.expected(target)
    heavier_model = dataclasses.replace(cmu_model, density=cmu_model.density.copy())
    heavier_model.density[chosen] *= 50.0
    after, neuron = Solver(heavier_model).expected(target)
    reference, _, _ = reference_estimate(heavier_model, target)
    assert neuron == chosen
    assert space.distance(after, reference) < 1e-6 and space.distance(after, before) > 0.5


def test_the_estimate_moves_continuously_with_the_target(cmu_model, cmu_solver, heldout):
    """Neighbours enter and leave with a weight of zero: a small step of the target gives a small
    change of the estimate, with no jump where the neighbour set changes."""
    space = cmu_model.space
    length = cmu_model.limb.limb_length
    a, b = heldout.targets[70], heldout.targets[71]
    path = a + np.linspace(0.0, 1.0, 400)[:, None] * (b - a)
    estimates = np.array([cmu_solver.expected(t)[0] for t in path])
    steps = space.distance(estimates[:-1], estimates[1:])
    step_length = np.linalg.norm(b - a) / 399 / length
    assert steps.max() < max(2.0, 2000.0 * step_length)  # degrees per step; no swivel flip


def test_a_model_without_densities_counts_every_neuron_once(cmu_model, heldout):
    from iik_core.solver import Solver

    flat = Solver(dataclasses.replace(cmu_model, density=None))
    assert np.all(flat.density == 1.0)
    answer = flat.solve(heldout.targets[10], refine=True)
    assert answer.reachable


def test_tree_neighbours_equal_the_least_position_costs(cmu_solver, heldout):
    """The plain path finds its neighbours in the KD-tree, the goal path by scanning costs; with
    no orientation or hint the two must pick the same neurons in the same order."""
    from iik_core.costs import least_costs

    k = NEIGHBOURS + 1
    for target in heldout.targets[::10]:
        d2 = np.sum((cmu_solver.end_effectors - target) ** 2, axis=1)
        rows, costs = np.empty(k, dtype=np.int64), np.empty(k)
        count = least_costs(cmu_solver.end_effectors, cmu_solver.orientations, cmu_solver.inner, target, np.zeros(4),
                            0.0, np.zeros(3), 0.0, *cmu_solver.cost_scales, rows, costs)
        assert count == k
        np.testing.assert_array_equal(rows, np.argsort(d2, kind="stable")[:k])
        np.testing.assert_allclose(costs, d2[rows] / cmu_solver.cost_scales[0] ** 2, rtol=1e-12)


def test_least_costs_on_a_map_smaller_than_k(cmu_solver):
    from iik_core.costs import least_costs

    ee = np.ascontiguousarray(cmu_solver.end_effectors[:5])
    rows, costs = np.empty(9, dtype=np.int64), np.empty(9)
    count = least_costs(ee, np.ascontiguousarray(cmu_solver.orientations[:5]),
                        np.ascontiguousarray(cmu_solver.inner[:5]), ee[3], np.zeros(4), 0.0, np.zeros(3), 0.0,
                        *cmu_solver.cost_scales, rows, costs)
    assert count == 5 and rows[0] == 3 and costs[0] == 0.0
    assert sorted(rows[:5].tolist()) == [0, 1, 2, 3, 4] and np.all(np.diff(costs[:5]) >= 0)


@pytest.mark.parametrize("limb", ["cmu", "dm"])
def test_refined_answers_meet_reachable_targets(limb, cmu_model, cmu_solver, dm_model, dm_solver, heldout):
    model, solver = (cmu_model, cmu_solver) if limb == "cmu" else (dm_model, dm_solver)
    targets = heldout.targets[::5] if limb == "cmu" else model.fk_table.end_effectors[::40]
    for target in targets:
        answer = solver.solve(target, refine=True)
        assert answer.reachable and answer.error <= model.default_tolerance
        assert model.limits.contains(model.space, model.space.from_channels(answer.dofs)[None]).all()
