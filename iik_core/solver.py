"""Answering targets from a trained model: solve, candidates and refine.

* **solve**: the neuron whose precomputed end effector is nearest the target (a KD-tree over
  the FK table, so large maps stay fast), optionally refined onto the target.
* **candidates**: every neuron whose end effector lies within ``max_distance`` of the target,
  grouped into posture families. Best first (by end-effector distance), a neuron starts a new
  family only when its posture differs from every family already chosen by more than
  ``separation`` degrees (Euclidean over all DOFs; default twice the map radius, i.e. the two
  postures' radius-R cells do not touch). Knee-in and knee-out postures differ by tens of
  degrees at the hip and come out as separate candidates; neighbouring neurons of one family
  do not.
* **refine**: limited CCD (see :mod:`.refine`) from a given posture.

``reachable``: for a refined answer, whether the end effector came within the tolerance; for
an unrefined one, whether the target lies in the limb's reach grid (:mod:`.workspace`).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numba

from .model import IKModel
from .nearest import NearestIndex, nearest_in
from .refine import Kinematics, joint_quaternions, prepare_start, refine_ccd
from .workspace import contains_in

DEFAULT_MAX_ITERATIONS = 100


@dataclass(frozen=True)
class Solution:
    dofs: np.ndarray  # (dof,)
    positions: np.ndarray  # (n_joints + 1, 3)
    quaternions: np.ndarray  # (n_joints, 4)
    error: float
    reachable: bool
    neuron: int | None
    refined: bool
    iterations: int

    @property
    def end_effector(self) -> np.ndarray:
        return self.positions[-1]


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

    def __len__(self) -> int:
        return self.dofs.shape[0]

    def __getitem__(self, i: int) -> Solution:
        return Solution(
            self.dofs[i], self.positions[i], self.quaternions[i], float(self.errors[i]),
            bool(self.reachable[i]), int(self.neurons[i]), self.refined, int(self.iterations[i]),
        )


class Solver:
    """Answers limb-space targets from one :class:`~iik_core.model.IKModel`."""

    def __init__(self, model: IKModel) -> None:
        self.model = model
        self.limb = model.limb
        self.kinematics = Kinematics.of(model.limb, model.ranges)
        self._table = model.fk_table
        self._weights = model.posture_map.weights
        self._index = NearestIndex(self._table.end_effectors)
        ws = model.workspace
        # One compiled call answers a single target: search and reach test together.
        self._lookup_args = (*self._index.arrays, self._index.order, ws.origin, ws.cell, ws.occupied)

    # --- solve -------------------------------------------------------------------------
    def solve(
        self, target, refine: bool = False, tolerance: float | None = None, max_iterations: int | None = None
    ) -> Solution:
        target = _vector3(target)
        neuron, distance, reachable = self._lookup(target)
        if refine:
            start = np.clip(self._weights[neuron], self.kinematics.lo, self.kinematics.hi)
            return self._refined(start, target, tolerance, max_iterations, neuron)
        return self._neuron_solution(neuron, distance, reachable)

    def lookup(self, target) -> tuple[int, float, bool]:
        """The unrefined answer in brief: ``(neuron, end-effector distance, reachable)``.

        For callers that keep each neuron's answer ready-made (a service caching its encoded
        JSON, say): the rest of the answer is the neuron's FK-table row.
        """
        return self._lookup(_vector3(target))

    def _lookup(self, target: np.ndarray) -> tuple[int, float, bool]:
        return _lookup_kernel(*self._lookup_args, target)

    def solve_batch(
        self, targets, refine: bool = False, tolerance: float | None = None, max_iterations: int | None = None,
    ) -> BatchSolution:
        targets = np.asarray(targets, dtype=np.float64)
        if targets.ndim != 2 or targets.shape[1] != 3:
            raise ValueError(f"targets must have shape (n, 3), got {targets.shape}")
        if not np.all(np.isfinite(targets)):
            raise ValueError("targets must hold finite numbers")
        distances, neurons = self._index.query_batch(targets)
        if not refine:
            return BatchSolution(
                self._weights[neurons], self._table.positions[neurons], self._table.quaternions[neurons],
                np.asarray(distances, dtype=np.float64), self.model.workspace.contains(targets), neurons,
                False, np.zeros(len(neurons), dtype=np.int64),
            )
        solved = [
            self._refined(np.clip(self._weights[n], self.kinematics.lo, self.kinematics.hi), t,
                          tolerance, max_iterations, int(n))
            for n, t in zip(neurons, targets)
        ]
        n, joints = len(solved), self.limb.n_joints  # explicit shapes: an empty batch stacks too
        return BatchSolution(
            np.array([s.dofs for s in solved]).reshape(n, self.limb.dof),
            np.array([s.positions for s in solved]).reshape(n, joints + 1, 3),
            np.array([s.quaternions for s in solved]).reshape(n, joints, 4),
            np.array([s.error for s in solved], dtype=np.float64),
            np.array([s.reachable for s in solved], dtype=bool),
            neurons, True, np.array([s.iterations for s in solved], dtype=np.int64),
        )

    # --- candidates --------------------------------------------------------------------
    def candidates(
        self, target, max_candidates: int = 8, max_distance: float | None = None, separation: float | None = None
    ) -> list[Solution]:
        target = _vector3(target)
        if max_candidates < 1:
            raise ValueError("max_candidates must be at least 1")
        radius = self.model.default_max_distance if max_distance is None else float(max_distance)
        separation = 2.0 * self.model.posture_map.params.radius if separation is None else float(separation)
        nearest, _, reachable = self._lookup(target)
        near = self._index.query_radius(target, radius)
        if near.size == 0:
            near = np.array([nearest])
        distance = np.linalg.norm(self._table.end_effectors[near] - target, axis=1)
        chosen: list[int] = []  # positions in near, best first
        for i in np.lexsort((near, distance)):
            posture = self._weights[near[i]]
            if all(np.linalg.norm(posture - self._weights[near[c]]) > separation for c in chosen):
                chosen.append(int(i))
                if len(chosen) == max_candidates:
                    break
        return [self._neuron_solution(int(near[i]), float(distance[i]), reachable) for i in chosen]

    # --- refine ------------------------------------------------------------------------
    def refine(self, target, dofs, tolerance: float | None = None, max_iterations: int | None = None) -> Solution:
        target = _vector3(target)
        dofs = np.asarray(dofs, dtype=np.float64)
        if dofs.shape != (self.limb.dof,):
            raise ValueError(f"dofs must hold {self.limb.dof} values, got {dofs.size}")
        start = prepare_start(self.kinematics, self.limb, dofs)
        return self._refined(start, target, tolerance, max_iterations, None)

    # --- helpers -----------------------------------------------------------------------
    def _neuron_solution(self, neuron: int, distance: float, reachable: bool) -> Solution:
        return Solution(
            self._weights[neuron], self._table.positions[neuron], self._table.quaternions[neuron],
            distance, reachable, neuron, False, 0,
        )

    def _refined(self, start, target, tolerance, max_iterations, neuron) -> Solution:
        tolerance = self.model.default_tolerance if tolerance is None else float(tolerance)
        max_iterations = DEFAULT_MAX_ITERATIONS if max_iterations is None else int(max_iterations)
        if tolerance < 0 or max_iterations < 0:
            raise ValueError("tolerance and max_iterations must not be negative")
        result = refine_ccd(self.kinematics, start, target, tolerance, max_iterations)
        return Solution(
            result.dofs, result.positions, joint_quaternions(self.kinematics, result.dofs),
            result.error, result.error <= tolerance, neuron, True, result.iterations,
        )


@numba.njit(cache=True)
def _lookup_kernel(points, dim, split, left, right, start, end, order, origin, cell, occupied, target):
    d2, i = nearest_in(points, dim, split, left, right, start, end, target)
    return order[i], np.sqrt(d2), contains_in(origin, cell, occupied, target)


def _vector3(value) -> np.ndarray:
    if type(value) in (list, tuple) and len(value) == 3:
        # Plain Python checks: for a 3-list they cost a fraction of numpy's per-call overhead,
        # and this runs on every single-target request.
        try:
            finite = math.isfinite(value[0]) and math.isfinite(value[1]) and math.isfinite(value[2])
        except TypeError:
            raise ValueError("a target must hold 3 numbers") from None
        if not finite:
            raise ValueError("a target must hold finite numbers")
        return np.array(value, dtype=np.float64)
    target = np.asarray(value, dtype=np.float64)
    if target.shape != (3,):
        raise ValueError(f"a target needs 3 coordinates, got shape {target.shape}")
    if not np.isfinite(target).all():
        raise ValueError("a target must hold finite numbers")
    return target
