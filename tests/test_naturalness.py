"""The issue's naturalness test on real data.

Train on 131_01 + 131_02 (walks), test on frames of 131_03 (a hop, never seen in training), target =
the true toe position. Both methods put the toe on (or near) the target; the question is where the
knee and ankle end up. IIK answers with postures learned from people, so its inner joints should be
far closer to the real ones than those of CCD started from the rest posture, which finds *a* solution.
"""
from __future__ import annotations

import numpy as np
import pytest

from iik_core.kinematics import Kinematics
from iik_core.refine import refine_ccd

# From the "Figures to reach" (as % of limb length on this held-out clip).
IIK_LOOKUP_INNER_MAX = 7.6
IIK_REFINED_INNER_MAX = 7.0
IIK_REFINED_END_MAX = 0.1


def inner_joint_error(positions, truth, limb_length) -> float:
    """Mean distance of knee and ankle (positions 1 and 2) to the true ones, % of limb length."""
    return 100.0 * float(np.linalg.norm(positions[:, 1:3] - truth[:, 1:3], axis=-1).mean()) / limb_length


@pytest.fixture(scope="module")
def ccd_from_rest(cmu_model, heldout):
    """The paper's CCD with no joint limits, started from the rest posture (all channels zero)."""
    space = cmu_model.space
    free = Kinematics.of(cmu_model.limb, space, cmu_model.limits).unlimited()
    rest = space.from_channels(np.zeros(cmu_model.limb.dof))
    results = [refine_ccd(free, rest, t, cmu_model.default_tolerance, 100, polish=False) for t in heldout.targets]
    return (np.array([r.positions for r in results]), np.array([r.error for r in results]),
            space.to_channels(np.array([r.coords for r in results])))


def outside(model, dofs) -> float:
    return model.limits.outside_share(model.space, model.space.from_channels(dofs))


def test_iik_inner_joints_are_far_more_natural_than_ccd_from_rest(cmu_model, cmu_solver, heldout, ccd_from_rest, ref_fk):
    L = cmu_model.limb.limb_length
    truth = heldout.positions
    assert len(truth) >= 100
    limb = cmu_model.limb
    lookup = cmu_solver.solve_batch(heldout.targets)
    iik_positions = ref_fk(limb.offsets, limb.end_offset, limb.axes, lookup.dofs)  # recomputed from the dofs
    iik = inner_joint_error(iik_positions, truth, L)
    ccd_positions, ccd_errors, _ = ccd_from_rest
    # CCD did its job on the end effector (so the comparison is of postures, not of misses) ...
    assert ccd_errors.mean() <= 1e-3 * L
    ccd = inner_joint_error(ccd_positions, truth, L)
    # ... yet its knee and ankle are where no leg puts them.
    assert iik < 0.6 * ccd, f"IIK inner-joint error {iik:.2f}% vs CCD from rest {ccd:.2f}% of limb length"
    assert iik <= IIK_LOOKUP_INNER_MAX, f"IIK lookup inner-joint error {iik:.2f}% of limb length"
    assert outside(cmu_model, lookup.dofs) == 0.0


def test_iik_with_refine_keeps_the_natural_posture_and_hits_the_target(cmu_model, cmu_solver, heldout, ccd_from_rest):
    L = cmu_model.limb.limb_length
    refined = cmu_solver.solve_batch(heldout.targets, refine=True)
    end = 100.0 * refined.errors.mean() / L
    inner = inner_joint_error(refined.positions, heldout.positions, L)
    ccd = inner_joint_error(ccd_from_rest[0], heldout.positions, L)
    assert end <= IIK_REFINED_END_MAX, f"IIK + refine end-effector error {end:.3f}% of limb length"
    assert inner <= IIK_REFINED_INNER_MAX, f"IIK + refine inner-joint error {inner:.2f}% of limb length"
    assert inner < 0.6 * ccd
    assert outside(cmu_model, refined.dofs) == 0.0


def test_unlimited_ccd_from_rest_leaves_the_range_of_real_postures(cmu_model, ccd_from_rest):
    """The reason CCD looks wrong: a large share of its joints turn where nothing in the captures does."""
    _, _, dofs = ccd_from_rest
    assert outside(cmu_model, dofs) > 0.1
