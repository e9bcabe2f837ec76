"""A solver's arrays flattened into two buffers, so that one compiled call takes two arrays.

numba checks and unboxes every argument of a compiled call, about 0.1 µs an array, and a tuple
of arrays costs more than its arrays passed one by one (the tuple is rebuilt element by
element). A solver's hot calls read some thirty arrays (the limb's bones and layout, the joint
regions, the map's postures, end effectors and densities, its KD-tree, the reach grid): passed
as they are, their dispatch alone cost several microseconds of a lookup that computes in a few.
So :class:`Flat` packs them once, at the solver's construction, into one ``float64`` buffer and
one ``int64`` buffer, and the kernels take views of the slots they need by name
(``F_*`` and ``I_*`` name the slots, ``S_*`` the numbers of the scalars' slot).

Layout: the int buffer starts with a table of four numbers per slot, floats' slots first,
``(start, n0, n1, n2)`` (a dimension of 0 means the slot has fewer), then the int slots' data;
the float buffer is the float slots' data. Views are made by :func:`f1`, :func:`f2`, ... with the
slot's known number of dimensions.
"""
from __future__ import annotations

import numba
import numpy as np

from .workspace import contains_in

_FLOAT_SLOTS = ("offsets", "end_offset", "limit_data", "end_effectors", "orientations", "inner", "weights",
                "density", "tree_points", "tree_split", "workspace_origin", "reference", "joint_step", "centers",
                "scalars")
_INT_SLOTS = ("kinds", "coord_start", "channel_start", "channel_axis", "column_start", "limit_kinds", "limit_start",
              "tree_dim", "tree_left", "tree_right", "tree_start", "tree_end", "tree_order", "occupied")
_SCALARS = ("limb_length", "neighbours", "ridge", "position_scale", "orientation_scale", "hint_scale",
            "workspace_cell", "end_effector_step", "inner_step")

# Slot numbers, as module constants: compiled code reads them as constants.
(F_OFFSETS, F_END_OFFSET, F_LIMIT_DATA, F_END_EFFECTORS, F_ORIENTATIONS, F_INNER, F_WEIGHTS, F_DENSITY,
 F_TREE_POINTS, F_TREE_SPLIT, F_WORKSPACE_ORIGIN, F_REFERENCE, F_JOINT_STEP, F_CENTERS, F_SCALARS) = range(15)
(I_KINDS, I_COORD_START, I_CHANNEL_START, I_CHANNEL_AXIS, I_COLUMN_START, I_LIMIT_KINDS, I_LIMIT_START, I_TREE_DIM,
 I_TREE_LEFT, I_TREE_RIGHT, I_TREE_START, I_TREE_END, I_TREE_ORDER, I_OCCUPIED) = range(15, 29)
(S_LIMB_LENGTH, S_NEIGHBOURS, S_RIDGE, S_POSITION_SCALE, S_ORIENTATION_SCALE, S_HINT_SCALE, S_WORKSPACE_CELL,
 S_END_EFFECTOR_STEP, S_INNER_STEP) = range(9)
assert F_SCALARS == len(_FLOAT_SLOTS) - 1 and I_OCCUPIED == len(_FLOAT_SLOTS) + len(_INT_SLOTS) - 1
_TABLE = 4 * (len(_FLOAT_SLOTS) + len(_INT_SLOTS))


class Flat:
    """The two buffers (:attr:`floats`, :attr:`ints`) of one solver's arrays."""

    def __init__(self, floats: dict[str, np.ndarray], ints: dict[str, np.ndarray], scalars: dict[str, float]) -> None:
        if set(floats) != set(_FLOAT_SLOTS) - {"scalars"} or set(ints) != set(_INT_SLOTS) \
                or set(scalars) != set(_SCALARS):
            raise ValueError("a Flat needs every slot of iik_core.flat")
        floats = {**floats, "scalars": np.array([float(scalars[name]) for name in _SCALARS])}
        table = np.zeros(_TABLE, dtype=np.int64)
        float_parts, int_parts = [], []
        at = 0
        for slot, name in enumerate(_FLOAT_SLOTS):
            array = np.ascontiguousarray(floats[name], dtype=np.float64)
            table[4 * slot: 4 * slot + 4] = (at, *_dims(array))
            float_parts.append(array.ravel())
            at += array.size
        at = _TABLE
        for k, name in enumerate(_INT_SLOTS):
            slot = len(_FLOAT_SLOTS) + k
            array = np.ascontiguousarray(ints[name], dtype=np.int64)
            table[4 * slot: 4 * slot + 4] = (at, *_dims(array))
            int_parts.append(array.ravel())
            at += array.size
        self.floats = np.ascontiguousarray(np.concatenate(float_parts))
        self.ints = np.ascontiguousarray(np.concatenate([table, *int_parts]))

    def float_slot(self, slot: int) -> np.ndarray:
        """A float slot as its own array (for tests and for reading back)."""
        start, *dims = self.ints[4 * slot: 4 * slot + 4].tolist()
        shape = tuple(d for d in dims if d > 0) or (0,)
        return self.floats[start: start + int(np.prod(shape))].reshape(shape)


def _dims(array: np.ndarray) -> tuple[int, int, int]:
    if array.ndim > 3:
        raise ValueError("a slot has at most three dimensions")
    dims = list(array.shape) + [0] * (3 - array.ndim)
    if array.ndim and 0 in array.shape:
        dims = [0] * 3  # an empty slot
    return tuple(dims)


@numba.njit(cache=True, nogil=True, inline="always")
def f1(fl, it, slot):
    start, n0 = it[4 * slot], it[4 * slot + 1]
    return fl[start: start + n0]


@numba.njit(cache=True, nogil=True, inline="always")
def f2(fl, it, slot):
    start, n0, n1 = it[4 * slot], it[4 * slot + 1], it[4 * slot + 2]
    return fl[start: start + n0 * n1].reshape((n0, n1))


@numba.njit(cache=True, nogil=True, inline="always")
def i1(fl, it, slot):
    start, n0 = it[4 * slot], it[4 * slot + 1]
    return it[start: start + n0]


@numba.njit(cache=True, nogil=True, inline="always")
def i3(fl, it, slot):
    start, n0, n1, n2 = it[4 * slot], it[4 * slot + 1], it[4 * slot + 2], it[4 * slot + 3]
    return it[start: start + n0 * n1 * n2].reshape((n0, n1, n2))


@numba.njit(cache=True, nogil=True)
def kinematics(fl, it):
    """The ``kin`` tuple of :attr:`~.kinematics.Kinematics.arrays` (views, no copies)."""
    return (f2(fl, it, F_OFFSETS), f1(fl, it, F_END_OFFSET), i1(fl, it, I_KINDS), i1(fl, it, I_COORD_START),
            i1(fl, it, I_CHANNEL_START), i1(fl, it, I_CHANNEL_AXIS), i1(fl, it, I_COLUMN_START),
            i1(fl, it, I_LIMIT_KINDS), i1(fl, it, I_LIMIT_START), f1(fl, it, F_LIMIT_DATA))


@numba.njit(cache=True, nogil=True)
def tree(fl, it):
    """The KD-tree's arrays then its order (see :mod:`.nearest`)."""
    return (f2(fl, it, F_TREE_POINTS), i1(fl, it, I_TREE_DIM), f1(fl, it, F_TREE_SPLIT), i1(fl, it, I_TREE_LEFT),
            i1(fl, it, I_TREE_RIGHT), i1(fl, it, I_TREE_START), i1(fl, it, I_TREE_END), i1(fl, it, I_TREE_ORDER))


@numba.njit(cache=True, nogil=True, inline="always")
def scalar(fl, it, index):
    """Scalar ``index`` (an ``S_*``) of the scalars' slot."""
    return fl[it[4 * F_SCALARS] + index]


@numba.njit(cache=True, nogil=True)
def in_reach_grid(fl, it, point):
    """Whether ``point`` lies in an occupied voxel of the reach grid (:func:`~.workspace.contains_in`)."""
    return contains_in(f1(fl, it, F_WORKSPACE_ORIGIN), scalar(fl, it, S_WORKSPACE_CELL), i3(fl, it, I_OCCUPIED),
                       point) != 0
