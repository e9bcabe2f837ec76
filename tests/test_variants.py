"""One motion, one model, whatever its encoding or its actor: CMU 131_02 re-encoded (the other
Tait-Bryan branch, other Euler orders) and replayed on a taller actor (``../shared/mocap/variants/``,
written by ``../shared/tools/reencode_bvh.py``), trained with 131_01 and answered on the held-out
hop 131_03; and tracks whose channels wind by whole turns."""
from __future__ import annotations

import numpy as np
import pytest

from iik_core.eval.heldout import load_heldout
from iik_core.eval.methods import evaluate
from iik_core.model import load_training_data, train_model
from iik_core.solver import Solver

CMU_CHAIN, CMU_END = ("RightHip", "RightKnee", "RightAnkle"), "RightToe"
VARIANTS = ("131_02_branch", "131_02_order", "131_02_tall")
STEP = 4  # every 4th frame of 131_03


@pytest.fixture(scope="module")
def variant_models(cmu_paths, mocap_file):
    """A right-leg model per second clip (131_01 + the variant), trained as `iik train` does."""
    out = {}
    for name in VARIANTS:
        data = load_training_data([cmu_paths["131_01"], mocap_file("variants", f"{name}.bvh")], list(CMU_CHAIN),
                                  CMU_END)
        out[name] = train_model("cmu", f"right_leg_{name}", data, progress=False)
    return out


@pytest.fixture(scope="module")
def hop(cmu_model, cmu_paths):
    """Every 4th frame of 131_03 on the model's bones."""
    [clip], _ = load_heldout(cmu_model, [cmu_paths["131_03"]])
    return clip


def _answers(solver: Solver, targets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Joint positions of the refined stateless answers and of a track along ``targets``."""
    refined = np.array([solver.solve(t, True).positions for t in targets])
    tracked, previous = [], None
    for t in targets:
        answer = solver.solve(t, True) if previous is None else solver.track(t, previous)
        previous = answer.dofs
        tracked.append(answer.positions)
    return refined, np.array(tracked)


@pytest.mark.parametrize("name", ["131_02_branch", "131_02_order"])
def test_a_re_encoded_clip_gives_the_same_answers(name, variant_models, cmu_model, hop):
    targets = hop.targets[::STEP]
    length = cmu_model.limb.limb_length
    variant = variant_models[name]
    assert variant.limb.channels == cmu_model.limb.channels  # the order clip converted to the model's order
    assert variant.posture_map.n_neurons == cmu_model.posture_map.n_neurons
    for got, expected in zip(_answers(Solver(variant), targets), _answers(Solver(cmu_model), targets)):
        gaps = np.linalg.norm(got - expected, axis=-1).max(axis=-1) / length
        assert np.mean(gaps <= 1e-4) >= 0.99, (name, float(gaps.max()))


def test_another_actors_clip_trains_and_reports_its_bone_scale(variant_models, cmu_model, hop):
    tall = variant_models["131_02_tall"]
    scales = {clip.name: clip.bone_scale for clip in tall.clips}
    assert scales["131_01.bvh"] == pytest.approx(1.0, abs=1e-6)
    assert scales["131_02_tall.bvh"] == pytest.approx(1.08, abs=0.005)
    assert tall.limb.limb_length == pytest.approx(cmu_model.limb.limb_length)  # the first file's bones
    frames = len(hop.targets) // STEP
    tall_result, _, _ = evaluate(tall, [hop], frames=frames, ikpy_frames=0)
    own_result, _, _ = evaluate(cmu_model, [hop], frames=frames, ikpy_frames=0)
    inner = lambda result: result["iik+refine"]["inner_joint_error_pct"]["mean"]  # noqa: E731
    assert abs(inner(tall_result) - inner(own_result)) <= 0.2


def test_a_held_out_clip_in_the_other_branch_scores_as_the_clip(cmu_model, cmu_paths, mocap_file):
    [clip], _ = load_heldout(cmu_model, [cmu_paths["131_03"]])
    [branch], _ = load_heldout(cmu_model, [mocap_file("variants", "131_03_branch.bvh")])
    np.testing.assert_allclose(branch.positions, clip.positions, atol=1e-6 * cmu_model.limb.limb_length)
    frames = 120
    results = [evaluate(cmu_model, [c], frames=frames, ikpy_frames=0)[0] for c in (clip, branch)]
    for method in ("iik", "iik+refine", "ccd_free", "fabrik"):
        a, b = (r[method]["inner_joint_error_pct"]["mean"] for r in results)
        assert abs(a - b) <= 0.05, method
    assert results[1]["heldout_truth"]["outside_limits_pct"] == pytest.approx(
        results[0]["heldout_truth"]["outside_limits_pct"])


def test_a_track_whose_channels_wind_by_turns_never_jumps(cmu_solver, cmu_model, hop):
    """The caller's previous answer comes back wound by one more whole turn every 20 frames: each
    answer's channels are the encoding nearest it (never a turn away), and its posture is the
    one the unwound track takes."""
    targets = hop.targets[::STEP]
    length = cmu_model.limb.limb_length
    plain, previous = [], None
    for t in targets:
        answer = cmu_solver.solve(t, True) if previous is None else cmu_solver.track(t, previous)
        previous = answer.dofs
        plain.append(answer.positions)
    previous = None
    for i, t in enumerate(targets):
        if previous is None:
            answer = cmu_solver.solve(t, True)
        else:
            wound = previous + 360.0 if i % 20 == 0 else previous
            answer = cmu_solver.track(t, wound)
            assert np.abs(answer.dofs - wound).max() < 30.0, i  # no jump by a turn (or a branch)
        np.testing.assert_allclose(answer.positions, plain[i], atol=1e-6 * length)
        previous = answer.dofs
