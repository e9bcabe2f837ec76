"""Answering targets from a trained model: solve, candidates and refine.

* **solve**: the *expected posture* for the target (:mod:`.expected`): a density-weighted,
  local-linear regression over the map neurons whose end effectors lie near the target, the
  posture that is wrong by the least on average where many postures reach the same point; the
  plain answer (``refine=False``) is that estimate, a refined one starts from it.
* **candidates**: the distinct postures near the target, as modes of the map. Every neuron whose
  end effector lies within ``max_distance`` of the target is weighed by its density and by the
  kernel of its distance (:mod:`.expected`); by decreasing weight, a neuron joins the first mode
  whose seed lies within ``separation`` degrees of it (the posture distance of :mod:`.posture`;
  default twice the map radius, i.e. the two postures' radius-R cells do not touch), else it
  seeds a new one. Each mode answers with the expected posture of its own members (``neuron``:
  the mode's seed), and the modes come best first by their summed weight: knee-in and knee-out postures differ by tens of
  degrees at the hip and come out as separate candidates, the commoner first.
* **refine**: limited CCD (see :mod:`.refine`) from a given posture, in any channel encoding.

Answers report channel values (:mod:`.posture`): the encoding nearest the model's reference
posture, or for a tracked answer the one nearest the previous answer's channels. ``neuron`` is
the map neuron of largest weight in the estimate the answer started from.

``reachable``: for a refined answer, whether the end effector came within the tolerance; for
an unrefined one, whether the target lies in the limb's reach grid (:mod:`.workspace`).

**6-DOF targets and hints.** Every operation also takes an ``orientation`` for the end-effector
frame (a unit quaternion ``w, x, y, z``, limb space; the frame is the last chain joint's
rotation) and a ``hint``, a point toward which the first inner joint (knee, elbow) should lie,
each with a weight in [0, 1] (:mod:`.goal`). With either, the neurons are weighed by one
combined cost over the whole map (:func:`~.costs.goal_costs`): end-effector distance in units of
``POSITION_SCALE`` limb lengths, plus the orientation's angle in units of
``ORIENTATION_SCALE_DEG``, plus the hint's angle about the first joint → target axis in units of
``HINT_SCALE_DEG``, each squared and weighted; the estimate's neighbours and kernel follow that
cost. Refinement is then damped least squares (:func:`~iik_core.refine.refine_dls`), which
meets position and orientation together inside the table and moves the estimate as little as
it can, so the knee stays on the hint's side; where both cannot be met, position wins and the
answer reports both errors (``error``, ``orientation_error_deg``).

**Limits as a prior.** Every refined or tracked answer takes ``limits``: ``"strict"`` keeps it
inside the joint regions, so a target that no posture inside reaches is answered with the
closest posture inside, ``reachable`` false. ``"soft"`` (the default) starts the same way and
keeps that answer wherever it meets the target; where it does not, it refines on from there by
damped least squares without the regions (and with the orientation and hint as weighed
before), and takes that answer where it meets the target. A target beyond what the limb can
reach at all is answered as strict answers it: the closest posture inside, not a limb twisted
outside its regions to come a little nearer. Damped steps move the posture as little as meeting the target needs, from a posture
that is inside and as near the target as the regions allow, so the joints leave their regions by
little: the answer reports the largest angle by which a joint lies outside
(``limit_excess_deg``, :func:`~.limits.excess`) and which joint it is (``outside_joint``).

**Tracking.** ``solve(..., previous=dofs)`` answers one frame of a moving target from the
caller's last answer; see :mod:`.tracking`, which reads the map through :attr:`Solver.arrays`.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numba

from . import flat as fx
from .costs import goal_costs
from .expected import NEIGHBOURS, RIDGE, estimate, estimate_for_goal, expected_posture
from .flat import Flat
from .goal import NO_GOAL, Goal, orientation_error, vector3
from .kinematics import Kinematics, _frame_quaternion, forward, joint_quaternions_into, set1
from .limits import excess, project
from .model import IKModel
from .nearest import NearestIndex
from .posture import distance2, from_channels, to_channels
from .refine import HALVINGS, _dls_scratch, _refine, refine_dls
from .tracking import track_step
from .workspace import contains_in

DEFAULT_MAX_ITERATIONS = 100
POSITION_SCALE = 0.05  # limb lengths: the candidates' default radius
SOFT, STRICT = "soft", "strict"  # the joint regions as a prior, or as walls (module notes)


def check_limits(limits) -> None:
    if limits != SOFT and limits != STRICT:
        raise ValueError(f'limits must be "soft" or "strict", got {limits!r}')
ORIENTATION_SCALE_DEG = 10.0
HINT_SCALE_DEG = 20.0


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
    limit_excess_deg: float = 0.0  # the largest angle a joint lies outside its region (soft limits)
    outside_joint: int = -1  # the chain joint it is, -1 when every joint is inside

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
    orientations: np.ndarray | None = None  # (n, 4); every solver answer fills it
    orientation_errors: np.ndarray | None = None  # (n,) degrees, NaN where no orientation was asked
    tracked: bool = False
    limit_excesses: np.ndarray | None = None  # (n,) degrees, None: every answer inside
    outside_joints: np.ndarray | None = None  # (n,) chain joint of the largest excess, -1 inside

    def __len__(self) -> int:
        return self.dofs.shape[0]

    def __getitem__(self, i: int) -> Solution:
        error = np.nan if self.orientation_errors is None else float(self.orientation_errors[i])
        return Solution(
            self.dofs[i], self.positions[i], self.quaternions[i], float(self.errors[i]),
            bool(self.reachable[i]), int(self.neurons[i]), self.refined, int(self.iterations[i]),
            None if self.orientations is None else self.orientations[i], None if np.isnan(error) else error,
            self.tracked, 0.0 if self.limit_excesses is None else float(self.limit_excesses[i]),
            -1 if self.outside_joints is None else int(self.outside_joints[i]),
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
            tracked, np.array([s.limit_excess_deg for s in solutions], dtype=np.float64),
            np.array([s.outside_joint for s in solutions], dtype=np.int64),
        )


class Solver:
    """Answers limb-space targets from one :class:`~iik_core.model.IKModel`."""

    def __init__(self, model: IKModel) -> None:
        self.model = model
        self.limb = model.limb
        self.space = model.space
        self.kinematics = Kinematics.of(model.limb, model.space, model.limits)
        self._unlimited = self.kinematics.unlimited()  # soft limits' last refinement
        self._reference = self.space.reference
        self._index = NearestIndex(model.fk_table.end_effectors)
        self._workspace = (model.workspace.origin, model.workspace.cell, model.workspace.occupied)
        self.flat = _flat(self)
        #: the map's arrays the kernels read (the end effectors, orientations and first inner
        #: joints of goal_costs, the neuron postures and densities), as views of :attr:`flat`
        self.end_effectors = self.flat.float_slot(fx.F_END_EFFECTORS)
        self.orientations = self.flat.float_slot(fx.F_ORIENTATIONS)
        self.inner = self.flat.float_slot(fx.F_INNER)
        self.weights = self.flat.float_slot(fx.F_WEIGHTS)
        self.density = self.flat.float_slot(fx.F_DENSITY)
        self.cost_scales = (POSITION_SCALE * self.limb.limb_length, float(np.radians(ORIENTATION_SCALE_DEG)),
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

    # --- the expected posture ----------------------------------------------------------
    def expected(self, target, goal: Goal = NO_GOAL) -> tuple[np.ndarray, int]:
        """The expected posture for ``target`` (and ``goal``) as coordinates, inside the joint
        regions, and the neuron of largest weight in it (see :mod:`.expected`)."""
        target = vector3(target)
        out = np.empty(self.space.size)
        neuron = _expected(self.flat.floats, self.flat.ints, target, *self._goal_args(goal), out)
        return out, int(neuron)

    # --- solve -------------------------------------------------------------------------
    def solve(
        self, target, refine: bool = False, tolerance: float | None = None, max_iterations: int | None = None,
        *, orientation=None, orientation_weight: float = 1.0, hint=None, hint_weight: float = 1.0, previous=None,
        limits: str = SOFT,
    ) -> Solution:
        target = vector3(target)
        if limits is not SOFT:
            check_limits(limits)
        goal = NO_GOAL if orientation is None and hint is None else \
            Goal.of(orientation, orientation_weight, hint, hint_weight)
        if previous is not None:
            answer = self._track(target, previous, goal, tolerance, max_iterations)  # it checks previous
        elif not refine:
            return self._plain(target) if goal is NO_GOAL else self._solve(target, goal, False, tolerance,
                                                                            max_iterations)
        elif goal is NO_GOAL:
            answer = self._refined_plain(target, tolerance, max_iterations)
        else:
            answer = self._solve(target, goal, True, tolerance, max_iterations)
        return self._soft(answer, target, goal, tolerance, max_iterations, limits)

    def _solve(self, target: np.ndarray, goal: Goal, refine: bool, tolerance, max_iterations) -> Solution:
        if goal.plain:  # an orientation or hint of weight 0: asks for nothing, but its error is reported
            answer = self._refined_plain(target, tolerance, max_iterations) if refine else self._plain(target)
            answer.orientation_error_deg = orientation_error(goal, answer.orientation)
            return answer
        if refine:
            start, neuron = self.expected(target, goal)
            return self._refined(start, target, goal, tolerance, max_iterations, neuron)
        dofs, positions, quaternions, orientation = self._outputs()
        neuron, error, reachable = _goal_answer(self.flat.floats, self.flat.ints, target, *self._goal_args(goal),
                                                dofs, positions, quaternions, orientation)
        return Solution(dofs, positions, quaternions, error, reachable, neuron, False, 0, orientation,
                        orientation_error(goal, orientation))

    def _plain(self, target: np.ndarray) -> Solution:
        """The unrefined answer to a plain target, from one compiled call."""
        dofs, positions, quaternions, orientation = self._outputs()
        neuron, error, reachable = _plain_answer(self.flat.floats, self.flat.ints, target, dofs, positions,
                                                 quaternions, orientation)
        return Solution(dofs, positions, quaternions, error, reachable, neuron, False, 0, orientation, None)

    def _refined_plain(self, target: np.ndarray, tolerance, max_iterations, start: np.ndarray | None = None,
                       neuron: int | None = None) -> Solution:
        """A plain target refined from ``start`` (default: its expected posture), from one
        compiled call."""
        tolerance, max_iterations = self._limits(tolerance, max_iterations)
        n = self.limb.n_joints
        dofs, positions = np.empty(self.limb.dof), np.empty((n + 1, 3))
        quaternions, orientation = np.empty((n, 4)), np.empty(4)
        coords = np.empty(self.space.size) if start is None else np.array(start, dtype=np.float64)
        found, error, iterations = _refined_answer(self.flat.floats, self.flat.ints, target, start is None, coords,
                                                   tolerance, max_iterations, dofs, positions, quaternions,
                                                   orientation)
        return Solution(dofs, positions, quaternions, error, error <= tolerance, found if start is None else neuron,
                        True, iterations, orientation, None)

    def _posed(self, coords: np.ndarray, target: np.ndarray, goal: Goal, neuron: int) -> Solution:
        """An unrefined answer from a posture's coordinates."""
        dofs, positions, quaternions, orientation = self._outputs()
        error, reachable = _posed_answer(self.flat.floats, self.flat.ints, coords, target, dofs, positions,
                                         quaternions, orientation)
        return Solution(dofs, positions, quaternions, error, reachable, neuron, False, 0, orientation,
                        orientation_error(goal, orientation))

    def _outputs(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Fresh arrays for one answer: channels, positions, joint quaternions, orientation."""
        n = self.limb.n_joints
        return np.empty(self.limb.dof), np.empty((n + 1, 3)), np.empty((n, 4)), np.empty(4)

    def reachable(self, target: np.ndarray) -> bool:
        """Whether the target lies in the limb's reach grid (:mod:`.workspace`)."""
        return bool(contains_in(*self._workspace, target))

    def lookup(self, target) -> tuple[int, float, bool]:
        """The nearest neuron in brief: ``(neuron, end-effector distance, reachable)``. Not an
        answer (answers start from the expected posture, :meth:`expected`); for callers that
        inspect the map."""
        target = vector3(target)
        d, i = self._index.query(target)
        return i, d, self.reachable(target)

    def lookup_batch(self, targets: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`lookup` for ``(n, 3)`` finite targets: ``(neurons, distances, reachable)``."""
        distances, neurons = self._index.query_batch(targets)
        return neurons, np.asarray(distances, dtype=np.float64), self.model.workspace.contains(targets)

    def _goal_args(self, goal: Goal) -> tuple:
        """``(goal_q, w_o, hint, w_h)`` as the kernels take them: zero weights for what is not asked."""
        goal_q = _ZERO4 if goal.quaternion is None else goal.quaternion
        hint = _ZERO3 if goal.hint is None else goal.hint
        w_o = 0.0 if goal.quaternion is None else goal.orientation_weight
        w_h = 0.0 if goal.hint is None or self.limb.n_joints < 2 else goal.hint_weight
        return goal_q, w_o, hint, w_h

    def _cost_args(self, target: np.ndarray, goal: Goal) -> tuple:
        return (self.end_effectors, self.orientations, self.inner, target, *self._goal_args(goal), *self.cost_scales)

    def costs(self, target: np.ndarray, goal: Goal) -> np.ndarray:
        """Every neuron's combined cost for ``target`` and ``goal`` (see the module notes)."""
        return goal_costs(*self._cost_args(target, goal))

    def solve_batch(
        self, targets, refine: bool = False, tolerance: float | None = None, max_iterations: int | None = None,
        *, orientations=None, hints=None, orientation_weight: float = 1.0, hint_weight: float = 1.0,
        sequence: bool = False, previous=None, limits: str = SOFT,
    ) -> BatchSolution:
        targets = np.asarray(targets, dtype=np.float64)
        if targets.ndim != 2 or targets.shape[1] != 3:
            raise ValueError(f"targets must have shape (n, 3), got {targets.shape}")
        if not np.all(np.isfinite(targets)):
            raise ValueError("targets must hold finite numbers")
        goals = self._goals(len(targets), orientations, hints, orientation_weight, hint_weight)
        check_limits(limits)
        if sequence or previous is not None:
            return self._sequence(targets, goals, tolerance, max_iterations,
                                  None if previous is None else self.check_dofs(previous, "previous"), limits)
        if goals is None and not refine:
            return self._plain_batch(np.ascontiguousarray(targets))
        goals = goals or [NO_GOAL] * len(targets)
        solved = [self._solve(t, g, refine, tolerance, max_iterations) for t, g in zip(targets, goals)]
        if refine:
            solved = [self._soft(a, t, g, tolerance, max_iterations, limits) for a, t, g in zip(solved, targets, goals)]
        return BatchSolution.stack(solved, self.limb.dof, self.limb.n_joints, refine, False)

    def _plain_batch(self, targets: np.ndarray) -> BatchSolution:
        count, n = len(targets), self.limb.n_joints
        dofs, positions = np.empty((count, self.limb.dof)), np.empty((count, n + 1, 3))
        quaternions, orientations = np.empty((count, n, 4)), np.empty((count, 4))
        neurons, errors, reachable = np.empty(count, dtype=np.int64), np.empty(count), np.empty(count, dtype=bool)
        _plain_answers(self.flat.floats, self.flat.ints, targets, dofs, positions, quaternions, orientations, neurons,
                       errors, reachable)
        return BatchSolution(dofs, positions, quaternions, errors, reachable, neurons, False,
                             np.zeros(count, dtype=np.int64), orientations, np.full(count, np.nan))

    def _sequence(self, targets, goals, tolerance, max_iterations, previous, limits) -> BatchSolution:
        """Consecutive frames of one motion, answered as one track."""
        goals = goals or [NO_GOAL] * len(targets)
        solved = []
        for t, g in zip(targets, goals):
            answer = self._solve(t, g, True, tolerance, max_iterations) if previous is None else \
                self._track(t, previous, g, tolerance, max_iterations)
            answer = self._soft(answer, t, g, tolerance, max_iterations, limits)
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
              max_iterations: int | None = None, limits: str = SOFT) -> Solution:
        """One frame of a track: ``target`` answered from the caller's last answer ``previous``
        (its ``dofs``, in any encoding: an array of them, as a Solution holds, skips the
        conversion). The answer's channels are the encoding nearest ``previous``."""
        target = vector3(target)
        return self._soft(self._track(target, previous, goal, tolerance, max_iterations), target, goal, tolerance,
                          max_iterations, limits)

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
        limits: str = SOFT,
    ) -> list[Solution]:
        """The distinct postures near the target (module notes). Candidates are unrefined map
        postures, inside the regions whatever ``limits`` says (it is checked, for the contract's
        requests that name it)."""
        target = vector3(target)
        check_limits(limits)
        if max_candidates < 1:
            raise ValueError("max_candidates must be at least 1")
        goal = NO_GOAL if orientation is None and hint is None else \
            Goal.of(orientation, orientation_weight, hint, hint_weight)
        radius = self.model.default_max_distance if max_distance is None else float(max_distance)
        separation = 2.0 * self.model.posture_map.params.radius if separation is None else float(separation)
        near = self._index.query_radius(target, radius)
        if near.size == 0:  # nothing within the radius: the one expected posture
            start, neuron = self.expected(target, goal)
            return [self._posed(start, target, goal, neuron)]
        if goal.plain:
            d2 = np.sum((self.end_effectors[near] - target) ** 2, axis=1)
            u = d2 / max(radius * radius, 1e-300)
        else:  # the goal's cost, relative to the radius's position cost
            u = self.costs(target, goal)[near] / max((radius / self.cost_scales[0]) ** 2, 1e-300)
        modes = _modes(self.weights, self.density, near, np.ascontiguousarray(u), separation * separation,
                       max_candidates, *self.space.layout[:2])
        answers = []
        for members in modes:
            rows, weights_u = near[members], np.minimum(u[members], 1.0 - 1e-9)
            coords = np.empty(self.space.size)
            expected_posture(self.weights, self.density, self.end_effectors, rows, weights_u, len(rows), target,
                             radius, RIDGE, *self.space.layout[:2], coords)
            project(coords, *self.space.layout, *self.model.limits.arrays)
            answers.append(self._posed(coords, target, goal, int(rows[0])))  # the mode's seed
        return answers

    # --- refine ------------------------------------------------------------------------
    def refine(
        self, target, dofs, tolerance: float | None = None, max_iterations: int | None = None,
        *, orientation=None, orientation_weight: float = 1.0, hint=None, hint_weight: float = 1.0,
        limits: str = SOFT,
    ) -> Solution:
        target = vector3(target)
        dofs = self.check_dofs(dofs)
        goal = NO_GOAL if orientation is None and hint is None else \
            Goal.of(orientation, orientation_weight, hint, hint_weight)
        answer = self._refined(self.coords_of(dofs), target, goal, tolerance, max_iterations, None)
        return self._soft(answer, target, goal, tolerance, max_iterations, limits, restart=True)

    # --- soft limits -------------------------------------------------------------------
    def _soft(self, answer: Solution, target: np.ndarray, goal: Goal, tolerance, max_iterations,
              limits: str, restart: bool = False) -> Solution:
        """With ``limits="soft"``, an answer the regions kept from the target is refined on
        without them, from where it stands (module notes); else ``answer`` as it is. With
        ``restart`` (a refinement from the caller's posture), the expected posture is tried
        first: a start far from the target can stop on a bound where one inside reaches. The
        iterations spent never pass ``max_iterations``."""
        if limits is SOFT or limits == SOFT:
            tolerance, max_iterations = self._limits(tolerance, max_iterations)
            if answer.tracked:  # a tracked frame counts several searches; the last gets a budget of its own
                max_iterations += answer.iterations
            if answer.error <= tolerance or answer.iterations >= max_iterations:
                return answer
        else:
            check_limits(limits)
            return answer
        spent = answer.iterations
        if restart:
            again = self._solve(target, goal, True, tolerance, max_iterations - spent)
            spent += again.iterations
            if again.error < answer.error:
                again.dofs = self.channels_of(self.coords_of(again.dofs), answer.dofs)
                answer = again
            answer.iterations = spent
            if answer.error <= tolerance or spent >= max_iterations:
                return answer
        start = self.coords_of(answer.dofs)
        result = refine_dls(self._unlimited, start, target, tolerance, max_iterations - spent, self.limb.limb_length,
                            goal.frame, goal.orientation_weight, goal.hint, goal.hint_weight)
        if result.error > tolerance:  # beyond the limb's reach: the closest posture inside, as strict
            return answer
        return self._outside(result, answer, target, goal, tolerance, spent)

    def _outside(self, result, answer: Solution, target: np.ndarray, goal: Goal, tolerance: float,
                 spent: int) -> Solution:
        """The soft answer from a refinement without the regions, in ``answer``'s encoding, with
        its excess beyond them."""
        excesses = np.empty(self.limb.n_joints)
        joint = excess(result.coords, *self.space.layout, *self.model.limits.arrays, excesses)
        error = float(np.linalg.norm(result.positions[-1] - target))
        orientation = _frame_quaternion(result.frame)
        quaternions = np.empty((self.limb.n_joints, 4))
        joint_quaternions_into(self.kinematics.arrays, result.coords, quaternions)
        return Solution(
            self.channels_of(result.coords, answer.dofs), result.positions, quaternions, error, error <= tolerance,
            answer.neuron, True, spent + int(result.iterations), orientation,
            orientation_error(goal, orientation), answer.tracked, float(excesses.max()) if joint >= 0 else 0.0,
            int(joint),
        )

    # --- helpers -----------------------------------------------------------------------
    def _limits(self, tolerance, max_iterations) -> tuple[float, int]:
        tolerance = self.model.default_tolerance if tolerance is None else float(tolerance)
        max_iterations = DEFAULT_MAX_ITERATIONS if max_iterations is None else int(max_iterations)
        if tolerance < 0 or max_iterations < 0:
            raise ValueError("tolerance and max_iterations must not be negative")
        return tolerance, max_iterations

    def _refined(self, start, target, goal: Goal, tolerance, max_iterations, neuron) -> Solution:
        tolerance, max_iterations = self._limits(tolerance, max_iterations)
        if goal.plain:
            return self._refined_plain(target, tolerance, max_iterations, start, neuron)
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


_ZERO3 = np.zeros(3)
_ZERO4 = np.zeros(4)


def _flat(solver: Solver) -> Flat:
    """The solver's arrays in the two buffers of :mod:`.flat`."""
    model, index, kin = solver.model, solver._index, solver.kinematics.arrays
    table, limb = model.fk_table, solver.limb
    density = model.density if model.density is not None else np.ones(model.posture_map.n_neurons)
    points, dim, split, left, right, start, end = index.arrays
    floats = {
        "offsets": kin[0], "end_offset": kin[1], "limit_data": kin[9],
        "end_effectors": table.end_effectors, "orientations": table.orientations,
        "inner": table.positions[:, min(1, limb.n_joints), :], "weights": model.posture_map.weights,
        "density": density, "tree_points": points, "tree_split": split,
        "workspace_origin": model.workspace.origin, "reference": solver.space.reference,
        "joint_step": model.motion_rates.joint_step, "centers": model.limits.centers,
    }
    ints = {
        "kinds": kin[2], "coord_start": kin[3], "channel_start": kin[4], "channel_axis": kin[5],
        "column_start": kin[6], "limit_kinds": kin[7], "limit_start": kin[8], "tree_dim": dim, "tree_left": left,
        "tree_right": right, "tree_start": start, "tree_end": end, "tree_order": index.order,
        "occupied": model.workspace.occupied.astype(np.int64),
    }
    rates = model.motion_rates
    scalars = {
        "limb_length": limb.limb_length, "neighbours": NEIGHBOURS, "ridge": RIDGE,
        "position_scale": POSITION_SCALE * limb.limb_length, "orientation_scale": np.radians(ORIENTATION_SCALE_DEG),
        "hint_scale": np.radians(HINT_SCALE_DEG), "workspace_cell": model.workspace.cell,
        "end_effector_step": rates.end_effector_step, "inner_step": rates.inner_step,
    }
    return Flat(floats, ints, scalars)


@numba.njit(cache=True, nogil=True)
def _expected(fl, it, target, goal_q, w_o, hint, w_h, out):
    """The expected posture (:mod:`.expected`) into ``out``; returns the neuron of largest weight."""
    kin = fx.kinematics(fl, it)
    if w_o > 0.0 or w_h > 0.0:
        return estimate_for_goal(fl, it, kin, target, goal_q, w_o, hint, w_h, out)
    return estimate(fl, it, kin, target, out)


@numba.njit(cache=True, nogil=True)
def _pose(fl, it, kin, coords, positions, frame, dofs, quaternions, orientation):
    """What an answer reports of a posture whose positions and end frame are known: the joint
    quaternions, the end-effector orientation and the channels nearest the reference."""
    joint_quaternions_into(kin, coords, quaternions)
    set1(orientation, _frame_quaternion(frame))
    to_channels(coords, fx.f1(fl, it, fx.F_REFERENCE), kin[2], kin[3], kin[4], kin[5], dofs)


@numba.njit(cache=True, nogil=True)
def _answer_of(fl, it, kin, coords, target, dofs, positions, quaternions, orientation):
    """An unrefined answer assembled from a posture's coordinates: its positions, joint
    quaternions, end-effector orientation and channels (the encoding nearest the reference);
    returns ``(error, reachable)``."""
    n = kin[2].shape[0]
    parents, frame = np.empty((n, 3, 3)), np.empty((3, 3))
    forward(kin, coords, positions, parents, frame)
    _pose(fl, it, kin, coords, positions, frame, dofs, quaternions, orientation)
    error = np.sqrt((positions[n, 0] - target[0]) ** 2 + (positions[n, 1] - target[1]) ** 2
                    + (positions[n, 2] - target[2]) ** 2)
    return error, fx.in_reach_grid(fl, it, target)


@numba.njit(cache=True, nogil=True)
def _plain_answer(fl, it, target, dofs, positions, quaternions, orientation):
    """The unrefined answer to one plain target: its expected posture inside the regions,
    assembled (:func:`_answer_of`); returns ``(neuron, error, reachable)``."""
    kin = fx.kinematics(fl, it)
    coords = np.empty(fx.f2(fl, it, fx.F_WEIGHTS).shape[1])
    neuron = estimate(fl, it, kin, target, coords)
    error, reachable = _answer_of(fl, it, kin, coords, target, dofs, positions, quaternions, orientation)
    return neuron, error, reachable


@numba.njit(cache=True, nogil=True)
def _goal_answer(fl, it, target, goal_q, w_o, hint, w_h, dofs, positions, quaternions, orientation):
    """:func:`_plain_answer` for a target with an orientation or hint."""
    kin = fx.kinematics(fl, it)
    coords = np.empty(fx.f2(fl, it, fx.F_WEIGHTS).shape[1])
    neuron = estimate_for_goal(fl, it, kin, target, goal_q, w_o, hint, w_h, coords)
    error, reachable = _answer_of(fl, it, kin, coords, target, dofs, positions, quaternions, orientation)
    return neuron, error, reachable


@numba.njit(cache=True, nogil=True)
def _posed_answer(fl, it, coords, target, dofs, positions, quaternions, orientation):
    """:func:`_answer_of` from Python."""
    return _answer_of(fl, it, fx.kinematics(fl, it), coords, target, dofs, positions, quaternions, orientation)


@numba.njit(cache=True, nogil=True)
def _plain_answers(fl, it, targets, dofs, positions, quaternions, orientations, neurons, errors, reachable):
    """:func:`_plain_answer` for every row of ``targets``, into the rows of the ``out`` arrays."""
    for i in range(targets.shape[0]):
        neurons[i], errors[i], reachable[i] = _plain_answer(fl, it, targets[i], dofs[i], positions[i],
                                                            quaternions[i], orientations[i])


@numba.njit(cache=True, nogil=True)
def _refined_answer(fl, it, target, from_estimate, coords, tolerance, max_iterations, dofs, positions, quaternions,
                    orientation):
    """A plain target refined by limited CCD (:mod:`.refine`) from ``coords``, or with
    ``estimate`` from its expected posture (written into ``coords``), assembled as
    :func:`_plain_answer`; returns ``(neuron, error, iterations)`` (neuron -1 without
    ``from_estimate``)."""
    kin = fx.kinematics(fl, it)
    neuron = estimate(fl, it, kin, target, coords) if from_estimate else -1
    scratch = _dls_scratch(kin, 0.0)
    error, iterations = _refine(kin, coords, target, tolerance, max_iterations, HALVINGS, True,
                                fx.scalar(fl, it, fx.S_LIMB_LENGTH), scratch)
    for j in range(positions.shape[0]):
        for k in range(3):
            positions[j, k] = scratch[0][j, k]
    _pose(fl, it, kin, coords, positions, scratch[4], dofs, quaternions, orientation)
    return neuron, error, iterations


@numba.njit(cache=True, nogil=True)
def _modes(weights, density, near, u, separation2, limit, kinds, cstart):
    """The candidates' modes (see the module notes): per mode, the positions in ``near`` of its
    members, best mode first. A neuron's weight is its density times ``(1 - u)²``."""
    count = near.shape[0]
    w = np.empty(count)
    for i in range(count):
        a = max(0.0, 1.0 - u[i])
        w[i] = density[near[i]] * max(a * a, 1e-12)  # within the radius every neuron counts a little
    order = np.argsort(-w)
    seeds = np.empty(count, dtype=np.int64)
    label = np.empty(count, dtype=np.int64)
    totals = np.zeros(count)
    modes = 0
    for i in order:
        found = -1
        for m in range(modes):
            if distance2(weights[near[i]], weights[near[seeds[m]]], kinds, cstart) <= separation2:
                found = m
                break
        if found < 0:
            found = modes
            seeds[modes] = i
            modes += 1
        label[i] = found
        totals[found] += w[i]
    ranked = np.argsort(-totals[:modes], kind="mergesort")[:limit]
    out = []
    for m in ranked:
        members = np.empty(count, dtype=np.int64)
        k = 0
        for i in order:  # by decreasing weight: the mode's seed first
            if label[i] == m:
                members[k] = i
                k += 1
        out.append(members[:k])
    return out
