"""What a target asks for besides its position: an end-effector orientation and a pole hint.

:class:`Goal` is built once per request from the caller's values, checked here (a unit
quaternion, weights in [0, 1], finite points), and read by the solver, the refinement and
tracking. The checks take plain Python for the frequent small inputs: for a 3- or 4-list they
cost a fraction of numpy's per-call overhead, and they run on every single-target request.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from .kinematics import quaternion_frame

UNIT_QUATERNION_SLACK = 1e-3


@dataclass(frozen=True)
class Goal:
    """What one target asks for besides its position (all optional)."""

    quaternion: np.ndarray | None = None  # (4,) wanted end-effector orientation, w x y z
    orientation_weight: float = 1.0
    hint: np.ndarray | None = None  # (3,)
    hint_weight: float = 1.0

    @cached_property
    def frame(self) -> np.ndarray | None:
        """The wanted end-effector frame as a 3×3 matrix (computed when a refinement needs it)."""
        return None if self.quaternion is None else quaternion_frame(self.quaternion)

    @property
    def plain(self) -> bool:
        """Nothing but the position shapes the answer (a weight of 0 asks for nothing)."""
        return (self.quaternion is None or self.orientation_weight == 0.0) and \
            (self.hint is None or self.hint_weight == 0.0)

    @classmethod
    def of(cls, orientation=None, orientation_weight=1.0, hint=None, hint_weight=1.0,
           name: str = "orientation", hint_name: str = "hint") -> "Goal":
        return cls(
            None if orientation is None else unit_quaternion(orientation, name),
            weight(orientation_weight, f"{name}_weight"),
            None if hint is None else vector3(hint, hint_name),
            weight(hint_weight, f"{hint_name}_weight"),
        )


NO_GOAL = Goal()


def orientation_error(goal: Goal, orientation: np.ndarray) -> float | None:
    """Degrees between the wanted and the given end-effector orientation (None: none wanted)."""
    if goal.quaternion is None:
        return None
    (aw, ax, ay, az), (bw, bx, by, bz) = goal.quaternion.tolist(), orientation.tolist()
    # The relative rotation conj(a)·b; atan2 of its parts keeps small angles exact (acos of a
    # dot product near 1 does not).
    w = aw * bw + ax * bx + ay * by + az * bz
    x = aw * bx - ax * bw - ay * bz + az * by
    y = aw * by + ax * bz - ay * bw - az * bx
    z = aw * bz - ax * by + ay * bx - az * bw
    return math.degrees(2.0 * math.atan2(math.sqrt(x * x + y * y + z * z), abs(w)))


def unit_quaternion(value, name: str = "orientation") -> np.ndarray:
    """A checked unit quaternion ``(w, x, y, z)``, renormalised; ValueError naming ``name``."""
    if type(value) is np.ndarray and value.shape == (4,):
        value = value.tolist()
    if type(value) in (list, tuple) and len(value) == 4 and all(type(v) in (float, int) for v in value):
        # Plain Python for the frequent case, as for targets: cheaper than numpy's checks.
        norm = math.sqrt(sum(v * v for v in value))
        if not math.isfinite(norm):
            raise ValueError(f"{name} must hold finite numbers")
        if abs(norm - 1.0) > UNIT_QUATERNION_SLACK:
            raise ValueError(f"{name} must be a unit quaternion (its norm is {norm:.6g})")
        return np.array(value, dtype=np.float64) / norm
    try:
        q = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be 4 numbers [w, x, y, z]") from None
    if q.shape != (4,):
        raise ValueError(f"{name} must be 4 numbers [w, x, y, z], got shape {q.shape}")
    if not np.isfinite(q).all():
        raise ValueError(f"{name} must hold finite numbers")
    norm = float(np.linalg.norm(q))
    if abs(norm - 1.0) > UNIT_QUATERNION_SLACK:
        raise ValueError(f"{name} must be a unit quaternion (its norm is {norm:.6g})")
    return q / norm


def weight(value, name: str) -> float:
    if value == 1.0 and type(value) in (float, int):  # the default: no conversion to make
        return 1.0
    try:
        weight = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number in [0, 1]") from None
    if not (0.0 <= weight <= 1.0):
        raise ValueError(f"{name} must lie in [0, 1], got {weight:g}")
    return weight


def vector3(value, name: str = "a target") -> np.ndarray:
    if type(value) is np.ndarray and value.shape == (3,) and value.dtype == np.float64:
        x, y, z = value.tolist()  # Python floats: cheaper checks than numpy's for three numbers
        if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z)):
            raise ValueError(f"{name} must hold finite numbers")
        return value
    if type(value) in (list, tuple) and len(value) == 3:
        # Plain Python checks: for a 3-list they cost a fraction of numpy's per-call overhead,
        # and this runs on every single-target request.
        try:
            finite = math.isfinite(value[0]) and math.isfinite(value[1]) and math.isfinite(value[2])
        except TypeError:
            raise ValueError(f"{name} must hold 3 numbers") from None
        if not finite:
            raise ValueError(f"{name} must hold finite numbers")
        return np.array(value, dtype=np.float64)
    try:
        target = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must hold 3 numbers") from None
    if target.shape != (3,):
        raise ValueError(f"{name} needs 3 coordinates, got shape {target.shape}")
    if not np.isfinite(target).all():
        raise ValueError(f"{name} must hold finite numbers")
    return target
