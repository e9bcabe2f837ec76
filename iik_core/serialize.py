"""Solutions as the contract's JSON objects (plain dicts and lists; no web types).

:func:`batch_to_dicts` converts whole arrays with one ``tolist()`` each and zips them, so a
batch of thousands of answers costs no per-target numpy calls.
"""
from __future__ import annotations

from .skeleton import Limb
from .solver import BatchSolution, Solution


def solution_to_dict(limb: Limb, solution: Solution) -> dict:
    return _assemble(
        limb,
        solution.dofs.tolist(),
        solution.positions.tolist(),
        solution.quaternions.tolist(),
        float(solution.error),
        bool(solution.reachable),
        solution.neuron,
        solution.refined,
        int(solution.iterations),
        solution.orientation.tolist(),
        solution.orientation_error_deg,
        solution.tracked,
        float(solution.limit_excess_deg),
    )


def batch_to_dicts(limb: Limb, batch: BatchSolution) -> list[dict]:
    # Column by column: each joint's rotations and quaternions come out of numpy in one
    # tolist() for the whole batch, so the per-row work is only building the dicts.
    joint_columns = [
        [
            {"name": name, "channels": list(channels), "rotation_deg": rotation, "quaternion_wxyz": quat}
            for rotation, quat in zip(batch.dofs[:, s].tolist(), batch.quaternions[:, j].tolist())
        ]
        for j, (name, channels, s) in enumerate(zip(limb.joint_names, limb.channels, limb.dof_slices))
    ]
    refined, tracked = batch.refined, batch.tracked
    n = len(batch)
    orientations = [None] * n if batch.orientations is None else batch.orientations.tolist()
    orientation_errors = [None] * n if batch.orientation_errors is None else \
        [None if e != e else e for e in batch.orientation_errors.tolist()]  # NaN: none asked
    neurons = [None if n < 0 else n for n in batch.neurons.tolist()]
    excesses = [0.0] * n if batch.limit_excesses is None else batch.limit_excesses.tolist()
    return [
        {"dofs": dofs, "joints": list(joints), "positions": positions, "end_effector": positions[-1],
         "error": error, "reachable": reachable, "neuron": neuron, "refined": refined, "iterations": iterations,
         "end_effector_orientation_wxyz": orientation, "orientation_error_deg": orientation_error,
         "tracked": tracked, "limit_excess_deg": limit_excess}
        for dofs, joints, positions, error, reachable, neuron, iterations, orientation, orientation_error,
        limit_excess in zip(
            batch.dofs.tolist(), zip(*joint_columns), batch.positions.tolist(), batch.errors.tolist(),
            batch.reachable.tolist(), neurons, batch.iterations.tolist(), orientations,
            orientation_errors, excesses)
    ]


def _assemble(limb, dofs, positions, quats, error, reachable, neuron, refined, iterations, orientation,
              orientation_error, tracked, limit_excess=0.0) -> dict:
    joints = [
        {"name": name, "channels": list(channels), "rotation_deg": dofs[s.start : s.stop], "quaternion_wxyz": quat}
        for name, channels, s, quat in zip(limb.joint_names, limb.channels, limb.dof_slices, quats)
    ]
    return {
        "dofs": dofs,
        "joints": joints,
        "positions": positions,
        "end_effector": positions[-1],
        "error": error,
        "reachable": reachable,
        "neuron": None if neuron is None else int(neuron),
        "refined": refined,
        "iterations": iterations,
        "end_effector_orientation_wxyz": orientation,
        "orientation_error_deg": None if orientation_error is None else float(orientation_error),
        "tracked": bool(tracked),
        "limit_excess_deg": limit_excess,
    }


def model_summary(model) -> dict:
    """The contract's ModelSummary."""
    limb = model.limb
    return {
        "id": model.model_id,
        "skeleton": model.skeleton,
        "limb": model.limb_name,
        "joints": list(limb.joint_names),
        "end_effector_joint": limb.end_effector_label,
        "dof": limb.dof,
        "neurons": model.posture_map.n_neurons,
        "limb_length": limb.limb_length,
    }


def model_detail(model) -> dict:
    """ModelSummary plus channels, DOF ranges, joint limits, training information and limb space."""
    limb = model.limb
    return {
        **model_summary(model),
        "channels": [list(c) for c in limb.channels],
        "dof_ranges": model.ranges.as_list(),
        "joint_limits": model.limits.detail(model.space, limb.joint_names, limb.channels),
        "training": model.training_info(),
        "space": limb_space(model),
    }


def limb_space(model) -> dict:
    """What limb space is for this model: its origin and frame, the chain's rest positions, and
    the units and axes of the data as given at training (null where not given; BVH is
    right-handed)."""
    import numpy as np

    limb, source = model.limb, model.source
    return {
        "origin": f"the first joint, {limb.joint_names[0]}",
        "frame": f"the frame of {limb.joint_names[0]}'s parent joint, in the capture data's axes",
        "rest_positions": limb.forward(np.zeros(limb.dof)).tolist(),
        "limb_length": limb.limb_length,
        "units": source.units,
        "metres_per_unit": source.metres_per_unit,
        "up": source.up,
        "forward": source.forward,
        "right": source.right,
        "handedness": "right",
        "data": source.data,
    }


def limit_warning(limb: Limb, joint: int, excess_deg: float) -> str:
    """The warning of an answer that soft limits let leave a joint's region (see
    :mod:`.solver`'s notes on limits)."""
    return (f"{limb.joint_names[joint]} lies {excess_deg:.1f}° outside the rotations it takes in the training data: "
            "no posture inside the joint regions meets the target, so the answer meets it just beyond them "
            '(limits "soft"; "strict" keeps every joint inside and misses the target)')
