"""Answering targets from a trained model: solve, candidates and refine.

* **solve**: the neuron whose precomputed end effector is nearest the target (a KD-tree over
  the FK table, so large maps stay fast), optionally refined onto the target.
* **candidates**: every neuron whose end effector lies within ``max_distance`` of the target,
  grouped into posture families. Best first (by end-effector distance), a neuron starts a new
  family only when its posture differs from every family already chosen by more than
  ``separation`` degrees (the posture distance of :mod:`.posture`: each joint's rotation angle;
  default twice the map radius, i.e. the two postures' radius-R cells do not touch). Knee-in and knee-out postures differ by tens of
  degrees at the hip and come out as separate candidates; neighbouring neurons of one family
  do not.
* **refine**: limited CCD (see :mod:`.refine`) from a given posture, in any channel encoding.

Answers report channel values (:mod:`.posture`): the encoding nearest the model's reference
posture, or for a tracked answer the one nearest the previous answer's channels.

``reachable``: for a refined answer, whether the end effector came within the tolerance; for
an unrefined one, whether the target lies in the limb's reach grid (:mod:`.workspace`).

**6-DOF targets and hints.** Every operation also takes an ``orientation`` for the end-effector
frame (a unit quaternion ``w, x, y, z``, limb space; the frame is the last chain joint's
rotation) and a ``hint``, a point toward which the first inner joint (knee, elbow) should lie,
each with a weight in [0, 1]. With either, the neuron is chosen by one combined cost over the
whole map (:func:`goal_costs`): end-effector distance in units of ``POSITION_SCALE`` limb
lengths, plus the orientation's angle in units of ``ORIENTATION_SCALE_DEG``, plus the hint's
angle about the first joint → target axis in units of ``HINT_SCALE_DEG``, each squared and
weighted. Refinement is then damped least squares (:func:`~iik_core.refine.refine_dls`), which
meets position and orientation together inside the table and moves the chosen posture as little
as it can, so the knee stays on the hint's side; where both cannot be met, position wins and the
answer reports both errors (``error``, ``orientation_error_deg``).

**Tracking.** ``solve(..., previous=dofs)`` answers one frame of a moving target from the
caller's last answer; see :mod:`.tracking`.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np
import numba

from .costs import goal_costs, least_cost
from .kinematics import Kinematics, _frame_quaternion, joint_quaternions_into, quaternion_frame
from .limits import project
from .model import IKModel
from .nearest import NearestIndex, nearest_in
from .posture import distance2, from_channels, to_channels
from .refine import refine_ccd_posed, refine_dls
from .tracking import track_step
from .workspace import contains_in

DEFAULT_MAX_ITERATIONS = 100
POSITION_SCALE = 0.05  # limb lengths: the candidates' default radius
ORIENTATION_SCALE_DEG = 10.0
HINT_SCALE_DEG = 20.0
UNIT_QUATERNION_SLACK = 1e-3
_ZERO3 = np.zeros(3)
_ZERO4 = np.zeros(4)


# Not frozen: a frozen dataclass's __init__ sets each field through object.__setattr__, about
# 2 µs for these eleven against 0.4 µs with slots, and an answer is built for every frame.
@dataclass(slots=True)
class Solution:
    dofs: np.ndarray  # (dof,)
    positions: np.ndarray  # (n_joints + 1, 3)
    quaternions: np.ndarray  # (n_joints, 4)
    error: float
    reachable: bool
    neuron: int | None
    refined: bool
    iterations: int
    orientation: np.ndarray  # (4,) end-effector frame, w x y z, limb space
    orientation_error_deg: float | None = None  # None when no orientation was asked
    tracked: bool = False

    @property
    def end_effector(self) -> np.ndarray:
        return self.positions[-1]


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
            _weight(orientation_weight, f"{name}_weight"),
            None if hint is None else _vector3(hint, hint_name),
            _weight(hint_weight, f"{hint_name}_weight"),
        )


NO_GOAL = Goal()


@dataclass(frozen=True)
class BatchSolution:
    """Many solutions as stacked arrays (first axis: target)."""

    dofs: np.ndarray
    positions: np.ndarray
    quaternions: np.ndarray
    errors: np.ndarray
    reachable: np.ndarray
    neurons: np.ndarray
    refined: bool
    iterations: np.ndarray
    orientations: np.ndarray | None = None  # (n, 4); every solver answer fills it
    orientation_errors: np.ndarray | None = None  # (n,) degrees, NaN where no orientation was asked
    tracked: bool = False

    def __len__(self) -> int:
        return self.dofs.shape[0]

    def __getitem__(self, i: int) -> Solution:
        error = np.nan if self.orientation_errors is None else float(self.orientation_errors[i])
        return Solution(
            self.dofs[i], self.positions[i], self.quaternions[i], float(self.errors[i]),
            bool(self.reachable[i]), int(self.neurons[i]), self.refined, int(self.iterations[i]),
            None if self.orientations is None else self.orientations[i], None if np.isnan(error) else error,
            self.tracked,
        )

    @classmethod
    def stack(cls, solutions: list[Solution], dof: int, joints: int, refined: bool, tracked: bool) -> "BatchSolution":
        n = len(solutions)  # explicit shapes: an empty batch stacks too
        return cls(
            np.array([s.dofs for s in solutions]).reshape(n, dof),
            np.array([s.positions for s in solutions]).reshape(n, joints + 1, 3),
            np.array([s.quaternions for s in solutions]).reshape(n, joints, 4),
            np.array([s.error for s in solutions], dtype=np.float64),
            np.array([s.reachable for s in solutions], dtype=bool),
            np.array([-1 if s.neuron is None else s.neuron for s in solutions], dtype=np.int64),
            refined, np.array([s.iterations for s in solutions], dtype=np.int64),
            np.array([s.orientation for s in solutions]).reshape(n, 4),
            np.array([np.nan if s.orientation_error_deg is None else s.orientation_error_deg for s in solutions],
                     dtype=np.float64),
            tracked,
        )


class Solver:
    """Answers limb-space targets from one :class:`~iik_core.model.IKModel`."""

    def __init__(self, model: IKModel) -> None:
        self.model = model
        self.limb = model.limb
        self.space = model.space
        self.kinematics = Kinematics.of(model.limb, model.space, model.limits)
        self._table = model.fk_table
        self._weights = np.ascontiguousarray(model.posture_map.weights)
        self._neuron_dofs = np.ascontiguousarray(model.neuron_dofs)
        self._reference = self.space.reference
        self._index = NearestIndex(self._table.end_effectors)
        ws = model.workspace
        # One compiled call answers a single target: search and reach test together.
        self._lookup_args = (*self._index.arrays, self._index.order, ws.origin, ws.cell, ws.occupied)
        self._scan_args = (
            np.ascontiguousarray(self._table.end_effectors), np.ascontiguousarray(self._table.orientations),
            np.ascontiguousarray(self._table.positions[:, min(1, self.limb.n_joints), :]),
        )
        self._cost_scales = (POSITION_SCALE * self.limb.limb_length, float(np.radians(ORIENTATION_SCALE_DEG)),
                             float(np.radians(HINT_SCALE_DEG)))

    # --- channels <-> coordinates ------------------------------------------------------
    def coords_of(self, dofs: np.ndarray) -> np.ndarray:
        """One posture's channel values (any encoding, checked) as coordinates inside the
        joint regions."""
        q = np.empty(self.space.size)
        from_channels(dofs, *self.space.layout, q)
        project(q, *self.space.layout, *self.model.limits.arrays)
        return q

    def channels_of(self, coords: np.ndarray, near: np.ndarray | None = None) -> np.ndarray:
        """One posture's channel values: the encoding nearest ``near`` (default the reference)."""
        out = np.empty(self.limb.dof)
        to_channels(coords, self._reference if near is None else near, *self.space.layout, out)
        return out

    # --- solve -------------------------------------------------------------------------
    def solve(
        self, target, refine: bool = False, tolerance: float | None = None, max_iterations: int | None = None,
        *, orientation=None, orientation_weight: float = 1.0, hint=None, hint_weight: float = 1.0, previous=None,
    ) -> Solution:
        target = _vector3(target)
        goal = NO_GOAL if orientation is None and hint is None else \
            Goal.of(orientation, orientation_weight, hint, hint_weight)
        if previous is not None:
            return self._track(target, previous, goal, tolerance, max_iterations)  # it checks previous
        return self._solve(target, goal, refine, tolerance, max_iterations)

    def _solve(self, target: np.ndarray, goal: Goal, refine: bool, tolerance, max_iterations) -> Solution:
        neuron, distance, reachable = self._lookup(target) if goal.plain else self.best(target, goal)
        if refine:  # from the neuron's posture (moved into the regions by the refinement itself)
            return self._refined(self._weights[neuron], target, goal, tolerance, max_iterations, neuron)
        return self._neuron_solution(neuron, distance, reachable, goal)

    def lookup(self, target) -> tuple[int, float, bool]:
        """The unrefined answer in brief: ``(neuron, end-effector distance, reachable)``.

        For callers that keep each neuron's answer ready-made (a service caching its encoded
        JSON, say): the rest of the answer is the neuron's FK-table row and
        :attr:`IKModel.neuron_dofs` row.
        """
        return self._lookup(_vector3(target))

    def _lookup(self, target: np.ndarray) -> tuple[int, float, bool]:
        return _lookup_kernel(*self._lookup_args, target)

    def lookup_batch(self, targets: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`lookup` for ``(n, 3)`` finite targets: ``(neurons, distances, reachable)``."""
        distances, neurons = self._index.query_batch(targets)
        return neurons, np.asarray(distances, dtype=np.float64), self.model.workspace.contains(targets)

    def _cost_args(self, target: np.ndarray, goal: Goal) -> tuple:
        goal_q = _ZERO4 if goal.quaternion is None else goal.quaternion
        hint = _ZERO3 if goal.hint is None else goal.hint
        w_o = 0.0 if goal.quaternion is None else goal.orientation_weight
        w_h = 0.0 if goal.hint is None or self.limb.n_joints < 2 else goal.hint_weight
        return (*self._scan_args, target, goal_q, w_o, hint, w_h, *self._cost_scales)

    def costs(self, target: np.ndarray, goal: Goal) -> np.ndarray:
        """Every neuron's combined cost for ``target`` and ``goal`` (see the module notes)."""
        return goal_costs(*self._cost_args(target, goal))

    def best(self, target: np.ndarray, goal: Goal) -> tuple[int, float, bool]:
        """``(neuron, end-effector distance, reachable)`` for the least combined cost."""
        ws = self.model.workspace
        return best_of(*self._cost_args(target, goal), ws.origin, ws.cell, ws.occupied)

    def best_neuron(self, target: np.ndarray, goal: Goal) -> int:
        return self.best(target, goal)[0]

    def solve_batch(
        self, targets, refine: bool = False, tolerance: float | None = None, max_iterations: int | None = None,
        *, orientations=None, hints=None, orientation_weight: float = 1.0, hint_weight: float = 1.0,
        sequence: bool = False, previous=None,
    ) -> BatchSolution:
        targets = np.asarray(targets, dtype=np.float64)
        if targets.ndim != 2 or targets.shape[1] != 3:
            raise ValueError(f"targets must have shape (n, 3), got {targets.shape}")
        if not np.all(np.isfinite(targets)):
            raise ValueError("targets must hold finite numbers")
        goals = self._goals(len(targets), orientations, hints, orientation_weight, hint_weight)
        if sequence or previous is not None:
            return self._sequence(targets, goals, tolerance, max_iterations,
                                  None if previous is None else self.check_dofs(previous, "previous"))
        if goals is None and not refine:
            neurons, distances, reachable = self.lookup_batch(targets)
            return BatchSolution(
                self._neuron_dofs[neurons], self._table.positions[neurons], self._table.quaternions[neurons],
                distances, reachable, neurons,
                False, np.zeros(len(neurons), dtype=np.int64), self._table.orientations[neurons],
                np.full(len(neurons), np.nan),
            )
        goals = goals or [NO_GOAL] * len(targets)
        solved = [self._solve(t, g, refine, tolerance, max_iterations) for t, g in zip(targets, goals)]
        return BatchSolution.stack(solved, self.limb.dof, self.limb.n_joints, refine, False)

    def _sequence(self, targets, goals, tolerance, max_iterations, previous) -> BatchSolution:
        """Consecutive frames of one motion, answered as one track."""
        goals = goals or [NO_GOAL] * len(targets)
        solved = []
        for t, g in zip(targets, goals):
            answer = self._solve(t, g, True, tolerance, max_iterations) if previous is None else \
                self._track(t, previous, g, tolerance, max_iterations)
            previous = answer.dofs
            solved.append(answer)
        return BatchSolution.stack(solved, self.limb.dof, self.limb.n_joints, True, True)

    def _goals(self, n, orientations, hints, orientation_weight, hint_weight) -> list[Goal] | None:
        if orientations is None and hints is None:
            return None
        for name, values in (("orientations", orientations), ("hints", hints)):
            if values is not None and len(values) != n:
                raise ValueError(f"{name} must hold one entry per target ({n}), got {len(values)}")
        return [
            Goal.of(None if orientations is None else orientations[i], orientation_weight,
                    None if hints is None else hints[i], hint_weight,
                    name=f"orientations[{i}]", hint_name=f"hints[{i}]")
            for i in range(n)
        ]

    # --- tracking ----------------------------------------------------------------------
    def track(self, target, previous, goal: Goal = NO_GOAL, tolerance: float | None = None,
              max_iterations: int | None = None) -> Solution:
        """One frame of a track: ``target`` answered from the caller's last answer ``previous``
        (its ``dofs``, in any encoding: an array of them, as a Solution holds, skips the
        conversion). The answer's channels are the encoding nearest ``previous``."""
        return self._track(_vector3(target), previous, goal, tolerance, max_iterations)

    def _track(self, target: np.ndarray, previous, goal: Goal, tolerance, max_iterations) -> Solution:
        tolerance, max_iterations = self._limits(tolerance, max_iterations)
        if type(previous) is not np.ndarray or previous.dtype != np.float64 or previous.shape != (self.limb.dof,) \
                or not previous.flags.c_contiguous:  # a strided view would compile another kernel
            previous = np.ascontiguousarray(self.check_dofs(previous, "previous"))
        step = track_step(self, target, previous, goal, tolerance, max_iterations)
        if step is None:  # first frame after a jump: the stateless answer, tracked from here on
            answer = self._solve(target, goal, True, tolerance, max_iterations)
            answer.dofs = self.channels_of(self.coords_of(answer.dofs), previous)
            answer.tracked = True
            return answer
        dofs, _, positions, quaternions, orientation, error, neuron, iterations = step
        return Solution(dofs, positions, quaternions, error, error <= tolerance, neuron, True, iterations,
                        orientation, orientation_error(goal, orientation), True)

    def check_dofs(self, dofs, name: str = "dofs") -> np.ndarray:
        dofs = np.asarray(dofs, dtype=np.float64)
        if dofs.shape != (self.limb.dof,):
            raise ValueError(f"{name} must hold {self.limb.dof} values, got {dofs.size}")
        if not np.isfinite(dofs).all():
            raise ValueError(f"{name} must hold finite numbers")
        return dofs

    # --- candidates --------------------------------------------------------------------
    def candidates(
        self, target, max_candidates: int = 8, max_distance: float | None = None, separation: float | None = None,
        *, orientation=None, orientation_weight: float = 1.0, hint=None, hint_weight: float = 1.0,
    ) -> list[Solution]:
        target = _vector3(target)
        if max_candidates < 1:
            raise ValueError("max_candidates must be at least 1")
        goal = NO_GOAL if orientation is None and hint is None else \
            Goal.of(orientation, orientation_weight, hint, hint_weight)
        radius = self.model.default_max_distance if max_distance is None else float(max_distance)
        separation = 2.0 * self.model.posture_map.params.radius if separation is None else float(separation)
        nearest, _, reachable = self._lookup(target)
        near = self._index.query_radius(target, radius)
        if near.size == 0:
            near = np.array([nearest if goal.plain else self.best_neuron(target, goal)])
        distance = np.linalg.norm(self._table.end_effectors[near] - target, axis=1)
        rank = distance if goal.plain else self.costs(target, goal)[near]
        chosen = _distinct(self._weights, near, np.lexsort((near, rank)), separation * separation, max_candidates,
                           *self.space.layout[:2])
        return [self._neuron_solution(int(near[i]), float(distance[i]), reachable, goal) for i in chosen]

    # --- refine ------------------------------------------------------------------------
    def refine(
        self, target, dofs, tolerance: float | None = None, max_iterations: int | None = None,
        *, orientation=None, orientation_weight: float = 1.0, hint=None, hint_weight: float = 1.0,
    ) -> Solution:
        target = _vector3(target)
        dofs = self.check_dofs(dofs)
        goal = NO_GOAL if orientation is None and hint is None else \
            Goal.of(orientation, orientation_weight, hint, hint_weight)
        return self._refined(self.coords_of(dofs), target, goal, tolerance, max_iterations, None)

    # --- helpers -----------------------------------------------------------------------
    def _neuron_solution(self, neuron: int, distance: float, reachable: bool, goal: Goal = NO_GOAL) -> Solution:
        orientation = self._table.orientations[neuron]
        return Solution(
            self._neuron_dofs[neuron], self._table.positions[neuron], self._table.quaternions[neuron],
            distance, reachable, neuron, False, 0, orientation, orientation_error(goal, orientation),
        )

    def _limits(self, tolerance, max_iterations) -> tuple[float, int]:
        tolerance = self.model.default_tolerance if tolerance is None else float(tolerance)
        max_iterations = DEFAULT_MAX_ITERATIONS if max_iterations is None else int(max_iterations)
        if tolerance < 0 or max_iterations < 0:
            raise ValueError("tolerance and max_iterations must not be negative")
        return tolerance, max_iterations

    def _refined(self, start, target, goal: Goal, tolerance, max_iterations, neuron) -> Solution:
        tolerance, max_iterations = self._limits(tolerance, max_iterations)
        if goal.plain:
            dofs, _, positions, quaternions, orientation, error, iterations = refine_ccd_posed(
                self.kinematics, start, target, tolerance, max_iterations, self._reference, self.limb.limb_length)
            return Solution(dofs, positions, quaternions, error, error <= tolerance, neuron, True, iterations,
                            orientation, orientation_error(goal, orientation))
        start = np.array(start, dtype=np.float64)
        project(start, *self.space.layout, *self.model.limits.arrays)
        result = refine_dls(self.kinematics, start, target, tolerance, max_iterations, self.limb.limb_length,
                            goal.frame, goal.orientation_weight, goal.hint, goal.hint_weight)
        return self._assemble(result.coords, result.positions, target, goal, tolerance, neuron, result.iterations,
                              result.frame)

    def _assemble(self, coords, positions, target, goal: Goal, tolerance, neuron, iterations,
                  frame: np.ndarray) -> Solution:
        (px, py, pz), (tx, ty, tz) = positions[-1].tolist(), target.tolist()
        error = math.sqrt((px - tx) ** 2 + (py - ty) ** 2 + (pz - tz) ** 2)
        orientation = _frame_quaternion(frame)
        quaternions = np.empty((self.limb.n_joints, 4))
        joint_quaternions_into(self.kinematics.arrays, coords, quaternions)
        return Solution(
            self.channels_of(coords), positions, quaternions, error, error <= tolerance, neuron, True,
            int(iterations), orientation, orientation_error(goal, orientation),
        )


@numba.njit(cache=True, nogil=True)
def _distinct(weights, near, order, separation2, limit, kinds, cstart):
    """Positions in ``near`` (visited in ``order``, best first) of neurons whose postures differ
    from every one chosen before by more than the separation (squared, degrees²)."""
    chosen = np.empty(min(limit, order.shape[0]), dtype=np.int64)
    count = 0
    for i in order:
        distinct = True
        for c in range(count):
            if distance2(weights[near[i]], weights[near[chosen[c]]], kinds, cstart) <= separation2:
                distinct = False
                break
        if distinct:
            chosen[count] = i
            count += 1
            if count == limit:
                break
    return chosen[:count]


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


def _weight(value, name: str) -> float:
    if value == 1.0 and type(value) in (float, int):  # the default: no conversion to make
        return 1.0
    try:
        weight = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number in [0, 1]") from None
    if not (0.0 <= weight <= 1.0):
        raise ValueError(f"{name} must lie in [0, 1], got {weight:g}")
    return weight


@numba.njit(cache=True, nogil=True)
def _lookup_kernel(points, dim, split, left, right, start, end, order, origin, cell, occupied, target):
    d2, i = nearest_in(points, dim, split, left, right, start, end, target)
    return order[i], np.sqrt(d2), contains_in(origin, cell, occupied, target)


@numba.njit(cache=True, nogil=True)
def best_of(ee, orientations, inner, target, goal_q, w_o, hint, w_h, position_scale, orientation_scale, hint_scale,
            origin, cell, occupied):
    """The least-cost neuron of :func:`goal_costs`, its end-effector distance and the target's
    reach test, in one compiled call."""
    best = least_cost(ee, orientations, inner, target, goal_q, w_o, hint, w_h, position_scale, orientation_scale,
                      hint_scale)
    d = np.sqrt((ee[best, 0] - target[0]) ** 2 + (ee[best, 1] - target[1]) ** 2 + (ee[best, 2] - target[2]) ** 2)
    return best, d, contains_in(origin, cell, occupied, target)


def _vector3(value, name: str = "a target") -> np.ndarray:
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
