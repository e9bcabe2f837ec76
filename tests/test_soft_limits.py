"""Limits as a prior (solver notes, "Limits as a prior"): ``"soft"`` meets targets the regions
keep a strict answer from, by little beyond them; ``"strict"`` is the walls of before."""
from __future__ import annotations

import numpy as np
import pytest

from iik_core.eval.heldout import load_heldout
from iik_core.limits import excess
from iik_core.serialize import limit_warning, solution_to_dict


@pytest.fixture(scope="module")
def arm(cmu_paths):
    """The CMU right arm trained on the walks: the hop's shoulder lies partly outside its regions."""
    from iik_core.model import load_training_data, train_model
    from iik_core.solver import Solver

    data = load_training_data([cmu_paths["131_01"], cmu_paths["131_02"]], ["RightShoulder", "RightElbow"],
                              "RightWrist")
    model = train_model("cmu", "right_arm", data)
    clip = load_heldout(model, [cmu_paths["131_03"]])[0][0]
    return Solver(model), clip


@pytest.fixture(scope="module")
def both(arm):
    solver, clip = arm
    targets = clip.targets[::3]
    strict = [solver.solve(t, refine=True, limits="strict") for t in targets]
    soft = [solver.solve(t, refine=True) for t in targets]
    return targets, strict, soft


def truth_excess(model, coords) -> np.ndarray:
    out = np.empty(model.limb.n_joints)
    return np.array([out.max() if excess(c, *model.space.layout, *model.limits.arrays, out) >= 0 else 0.0
                     for c in coords])


def test_soft_meets_what_strict_misses_by_less_than_the_truth_lies_outside(arm, both):
    solver, clip = arm
    targets, strict, soft = both
    tolerance = solver.model.default_tolerance
    missed = [i for i, a in enumerate(strict) if a.error > tolerance]
    assert missed, "the hop should hold targets the walks' regions keep the arm from"
    assert np.mean([a.error <= tolerance for a in soft]) >= 0.995
    assert all(soft[i].reachable and soft[i].limit_excess_deg > 0.0 for i in missed)
    assert np.mean([a.limit_excess_deg for a in soft]) <= truth_excess(solver.model, clip.coords[::3]).mean()


def test_where_strict_meets_the_target_soft_is_the_same_answer_inside(both):
    _, strict, soft = both
    met = [(a, b) for a, b in zip(strict, soft) if a.reachable]
    assert met
    for a, b in met:
        np.testing.assert_array_equal(a.dofs, b.dofs)
        assert b.limit_excess_deg == 0.0 and b.outside_joint == -1


def test_the_excess_is_the_angle_to_the_region_and_names_the_joint(arm, both):
    solver, _ = arm
    model = solver.model
    _, _, soft = both
    outside = [a for a in soft if a.limit_excess_deg > 0.0]
    assert outside
    for a in outside:
        coords = model.space.from_channels(a.dofs)
        inside = model.limits.project(model.space, coords)
        angles = model.space.joint_angles(coords, inside)
        assert a.limit_excess_deg == pytest.approx(angles.max(), abs=1e-6)
        assert a.outside_joint == int(np.argmax(angles))
        doc = solution_to_dict(model.limb, a)
        assert doc["limit_excess_deg"] == pytest.approx(a.limit_excess_deg)
        name = model.limb.joint_names[a.outside_joint]
        assert name in limit_warning(model.limb, a.outside_joint, a.limit_excess_deg)
        np.testing.assert_allclose(a.positions, model.limb.forward(a.dofs), atol=1e-9)


def test_soft_applies_to_refine_batches_and_tracks(arm, both):
    solver, clip = arm
    targets, strict, soft = both
    i = next(k for k, a in enumerate(strict) if not a.reachable)
    batch = solver.solve_batch(targets[i:i + 4], refine=True)
    assert batch[0].reachable and batch[0].limit_excess_deg == pytest.approx(soft[i].limit_excess_deg)
    assert not solver.solve_batch(targets[i:i + 1], refine=True, limits="strict")[0].reachable
    refined = solver.refine(targets[i], strict[i].dofs)
    assert refined.reachable and refined.limit_excess_deg > 0.0
    assert not solver.refine(targets[i], strict[i].dofs, limits="strict").reachable
    previous = soft[i - 1].dofs
    tracked = solver.solve(targets[i], previous=previous)
    assert tracked.tracked and tracked.reachable
    strict_track = solver.solve(targets[i], previous=previous, limits="strict")
    assert strict_track.limit_excess_deg == 0.0


def test_a_target_beyond_the_limbs_length_is_not_met_either_way(arm):
    solver, _ = arm
    far = np.array([0.0, -1.5 * solver.limb.limb_length, 0.0])
    for limits in ("soft", "strict"):
        answer = solver.solve(far, refine=True, limits=limits)
        assert not answer.reachable and answer.error > 0.4 * solver.limb.limb_length


@pytest.mark.parametrize("bad", ["Soft", "", "none", None, 1])
def test_limits_must_be_soft_or_strict(arm, bad):
    solver, clip = arm
    with pytest.raises(ValueError, match='limits must be "soft" or "strict"'):
        solver.solve(clip.targets[0], refine=True, limits=bad)
    with pytest.raises(ValueError, match="limits"):
        solver.solve_batch(clip.targets[:2], refine=True, limits=bad)


def test_the_command_line_takes_limits_and_prints_the_warning(arm, both, tmp_path):
    """``iik solve --limits``: the same answers as the library, the warning on standard error."""
    import json
    import subprocess
    import sys

    from iik_core.model_file import save_model

    solver, _ = arm
    targets, strict, soft = both
    i = next(k for k, a in enumerate(strict) if not a.reachable and soft[k].reachable)
    save_model(solver.model, tmp_path / "cmu" / "right_arm.iikm")
    base = [sys.executable, "-m", "iik_core.cli", "solve", "cmu/right_arm", *map(repr, targets[i].tolist()),
            "--refine", "--models-dir", str(tmp_path)]
    done = subprocess.run(base, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    answer = json.loads(done.stdout)
    assert answer["reachable"] and answer["limit_excess_deg"] == pytest.approx(soft[i].limit_excess_deg)
    name = solver.limb.joint_names[soft[i].outside_joint]
    assert name in answer["warnings"][0] and name in done.stderr
    walls = subprocess.run(base + ["--limits", "strict"], capture_output=True, text=True, timeout=120)
    assert walls.returncode == 0 and json.loads(walls.stdout)["limit_excess_deg"] == 0.0
    wrong = subprocess.run(base + ["--limits", "hard"], capture_output=True, text=True, timeout=120)
    assert wrong.returncode != 0 and "--limits" in wrong.stderr and "Traceback" not in wrong.stderr
