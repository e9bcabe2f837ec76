"""Every field of a loaded model checked before it is served: types, shapes and ranges.

:func:`iik_core.model_file.load_model` proves a file whole (its checksum) and builds the model;
it does not prove what was saved sane. A crafted file could once stop the whole server at start
(``fk_quaternions`` of the wrong shape failed in the warm-up) or load with a workspace cell of
NaN, below zero or 1e-300. So the registry (service/registry.py) runs :func:`check_model` on
each model it loads, and a model that fails it is skipped with one line naming the field, the
value's problem and the file, as a file that cannot be read is. The checks follow the shapes
documented in ``iik_core/model.py``; optional arrays a newer format adds are not required.
"""
from __future__ import annotations

import math

import numpy as np

# A workspace grid finer than this share of the limb length, or with more cells than this,
# is no grid a trainer makes (the shipped ones: about 1/40 and 230,000 cells).
MIN_CELL_SHARE = 1e-4
MAX_CELLS = 1 << 27
UNIT_TOLERANCE = 1e-6


class ModelCheckError(ValueError):
    """A loaded model with a field that cannot be served; the message names it."""


def check_model(model) -> None:
    """Raise :class:`ModelCheckError` for the first field of ``model`` that is not sane."""
    limb = model.limb
    joints = limb.n_joints
    _text(model.skeleton, "skeleton")
    _text(model.limb_name, "limb")
    _positive(limb.limb_length, "limb_length")
    _array(limb.offsets, "offsets", (joints, 3))
    _array(limb.end_offset, "end_offset", (3,))
    weights = model.posture_map.weights
    _array(weights, "weights", (None, model.space.size))
    neurons = weights.shape[0]
    if neurons < 1:
        raise ModelCheckError("weights: the map has no neuron")
    _graph(model.posture_map.graph_indptr, model.posture_map.graph_indices, neurons)
    table = model.fk_table
    _array(table.positions, "fk_positions", (neurons, joints + 1, 3))
    _array(table.quaternions, "fk_quaternions", (neurons, joints, 4))
    _array(table.orientations, "fk_orientations", (neurons, 4))
    _unit(table.quaternions, "fk_quaternions")
    _unit(table.orientations, "fk_orientations")
    _array(model.ranges.lo, "dof_lo", (limb.dof,))
    _array(model.ranges.hi, "dof_hi", (limb.dof,))
    if np.any(model.ranges.lo > model.ranges.hi):
        raise ModelCheckError("dof_lo: a channel's low end lies above its high end (dof_hi)")
    _workspace(model.workspace, limb.limb_length)
    if model.motion is not None:
        _array(model.motion.joint_step, "motion_joint_step", (joints,))
        if np.any(model.motion.joint_step < 0):
            raise ModelCheckError("motion_joint_step: a step is negative")
        _positive(model.motion.end_effector_step, "motion_steps", allow_zero=True)
        _positive(model.motion.inner_step, "motion_steps", allow_zero=True)
    for index, clip in enumerate(model.clips):
        _text(clip.name, f"clips[{index}].name")
        if not isinstance(clip.frames, int) or isinstance(clip.frames, bool) or clip.frames < 0:
            raise ModelCheckError(f"clips[{index}].frames: {clip.frames!r} is not a frame count")
        _positive(clip.bone_scale, f"clips[{index}].bone_scale")
    if not isinstance(model.audit, dict):
        raise ModelCheckError(f"audit: a {type(model.audit).__name__}, not an object")


def _text(value, field: str) -> None:
    if not isinstance(value, str) or not value:
        raise ModelCheckError(f"{field}: {type(value).__name__} {value!r:.40}, not a non-empty string")


def _positive(value, field: str, allow_zero: bool = False) -> None:
    number = value if isinstance(value, (int, float)) and not isinstance(value, bool) else None
    if number is None or not math.isfinite(number) or number < 0 or (number == 0 and not allow_zero):
        raise ModelCheckError(f"{field}: {value!r:.40} is not a finite positive number")


def _array(array, field: str, shape: tuple) -> None:
    if not isinstance(array, np.ndarray) or array.dtype.kind not in "fiu":
        raise ModelCheckError(f"{field}: not an array of numbers")
    if array.ndim != len(shape) or any(want is not None and got != want for got, want in zip(array.shape, shape)):
        wanted = "(" + ", ".join("n" if want is None else str(want) for want in shape) + ")"
        raise ModelCheckError(f"{field}: shape {tuple(array.shape)}, expected {wanted}")
    if array.dtype.kind == "f" and not np.isfinite(array).all():
        raise ModelCheckError(f"{field}: holds NaN or infinite values")


def _unit(quaternions: np.ndarray, field: str) -> None:
    norms = np.linalg.norm(quaternions, axis=-1)
    if np.any(np.abs(norms - 1.0) > UNIT_TOLERANCE):
        raise ModelCheckError(f"{field}: holds a quaternion that is not of unit norm")


def _graph(indptr: np.ndarray, indices: np.ndarray, neurons: int) -> None:
    _array(indptr, "graph_indptr", (neurons + 1,))
    _array(indices, "graph_indices", (None,))
    if indptr.dtype.kind not in "iu" or indices.dtype.kind not in "iu":
        raise ModelCheckError("graph_indptr: the map's graph must hold integers")
    if indptr[0] != 0 or indptr[-1] != len(indices) or np.any(np.diff(indptr) < 0):
        raise ModelCheckError("graph_indptr: not the row starts of graph_indices")
    if len(indices) and (indices.min() < 0 or indices.max() >= neurons):
        raise ModelCheckError(f"graph_indices: names a neuron outside 0 to {neurons - 1}")


def _workspace(workspace, limb_length: float) -> None:
    cell = workspace.cell
    _positive(cell, "workspace_cell")
    if cell < MIN_CELL_SHARE * limb_length or cell > 10 * limb_length:
        raise ModelCheckError(f"workspace_cell: {cell!r} is out of range for a limb of length {limb_length:.4g}")
    _array(workspace.origin, "workspace_origin", (3,))
    occupied = workspace.occupied
    if occupied.ndim != 3 or occupied.size > MAX_CELLS:
        raise ModelCheckError(f"workspace_shape: {tuple(occupied.shape)} is no workspace grid")
