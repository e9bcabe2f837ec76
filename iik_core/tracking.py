"""Tracking: answering a moving target frame after frame, natural, smooth and exact at once.

A stateless answer (:meth:`~iik_core.solver.Solver.solve` with ``refine``) is natural and exact
but each frame is chosen alone, so consecutive answers can come from neurons far apart in
posture space and the limb pops. Refining from the previous answer is smooth and exact but
drifts: nothing pulls it back to the postures people take. A tracked frame does both:

1. **Re-seed on a jump.** When the target lies farther than ``TELEPORT`` limb lengths from the
   previous answer's end effector (a teleport, a tracker coming back), the frame gets the
   stateless answer: crawling toward it from a posture that no longer applies would be worse.
2. **The natural goal.** The neuron with the least combined cost (end-effector distance, the
   orientation and hint when given, and ``CONTINUITY`` × the squared posture distance to the
   previous answer in units of the map radius), refined exactly onto the target (and
   orientation) by damped least squares. Continuity makes the goal itself stay on one family of
   postures while that family still serves.
3. **A rate-limited step toward it.** From the previous answer, every DOF moves a share
   ``PULL`` of the way to the goal, but by no more than its rate cap: the training motion's
   99th-percentile change per frame (:class:`~iik_core.model.MotionRates`), scaled by how far
   the target moved against the training motion's median end-effector travel per frame (never
   below one frame's worth). The cap is thus the joint speed the motion itself asks for, and it
   does not depend on the caller's frame rate.
4. **Exact again.** Damped least squares from that stepped posture onto the target, inside the
   DOF table. It moves every DOF at once by the smallest step that reaches the target, so a
   correction is spread over the chain rather than taken at the last joint, and near a straight
   knee (a singular posture) the damping keeps a small move of the target a small move of the
   limb.

5. **Walled off.** When the table keeps the stepped posture from the target (a straight knee
   stuck on its bound that must fold, say), the frame is solved from starts ever farther along
   the way to the natural goal (``WAY_OUT``) and takes the first that reaches, else the goal
   itself, else the stateless answer: the smallest change that reaches.
6. **Re-routes spread over frames.** When a DOF sits on a bound of the table, reaching the next
   target can ask the other joints to re-route at once, and the knee or elbow then swings by
   several times the target's own travel. A frame whose inner joints would travel more than
   ``REROUTE`` × ``INNER_TRAVEL`` × the target's travel (or the training motion's 99th
   percentile per frame, whichever is larger) takes only ``INNER_TRAVEL`` × of it, closes what
   it can of the gap with the last joint (which moves no inner joint), and leaves the rest to
   the next frames: the end effector lags there for a frame or two rather than the limb popping.

The answer therefore reaches the target as refine does (step 4), changes no faster than the
motion asks (steps 3 and 4 start from the previous answer and change it minimally), and is
pulled back to the posture map's manifold a little every frame (step 3's goal is a natural
posture). With an orientation, steps 2 and 4 meet it too (position first); with a hint, step 2
prefers goals with the knee or elbow toward it and step 4 keeps it there.

A track holds no state here: the caller (or the service's WebSocket track) passes the previous
answer's DOFs with each frame.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numba
import numpy as np

from .refine import forward_positions, prepare_start, refine_dls

if TYPE_CHECKING:  # the solver imports this module
    from .solver import Goal, Solver

TELEPORT = 0.4  # limb lengths between the previous end effector and the target
CONTINUITY = 3.0  # weight of the posture distance to the previous answer in the goal's cost
PULL = 0.25  # share of the way to the natural goal taken per frame, before the rate cap
INNER_TRAVEL = 1.2  # an inner joint may travel this many times the target's travel in one frame
REROUTE = 1.25  # ... and a frame counts as a re-route only when it asks for this many times more
UNPIN = 0.2  # share of its range a DOF stuck on a bound is moved inward when the table walls a frame off
WAY_OUT = (0.125, 0.25, 0.5)  # shares of the way to the natural goal tried when the table walls a frame off


@dataclass(frozen=True)
class TrackStep:
    dofs: np.ndarray
    positions: np.ndarray
    neuron: int
    iterations: int
    frame: np.ndarray | None = None  # the end-effector frame, when known


def track_step(solver: "Solver", target: np.ndarray, previous: np.ndarray, goal: "Goal",
               tolerance: float, max_iterations: int) -> TrackStep | None:
    """One tracked frame (see the module notes); None when the target jumped (re-seed)."""
    kin, limb, rates = solver.kinematics, solver.limb, solver.model.motion_rates
    length = limb.limb_length

    def onto_target(start: np.ndarray):
        return refine_dls(kin, start, target, tolerance, max_iterations, length, goal.frame,
                          goal.orientation_weight, goal.hint, goal.hint_weight)

    last = prepare_start(kin, limb, previous)
    before = forward_positions(kin, last)
    travel = _distance(target, before[-1])
    if travel > TELEPORT * length:  # step 1
        return None
    neuron = solver.best_neuron(target, goal, last, CONTINUITY)  # step 2
    natural = onto_target(_neuron_start(solver, neuron))
    scale = max(1.0, travel / rates.end_effector_step)  # step 3
    stepped = _step_toward(last, natural.dofs, PULL, rates.dof_step, scale, kin.lo, kin.hi)
    result = onto_target(stepped)  # step 4
    if result.error > tolerance:  # step 5
        fresh = _walled_off(solver, onto_target, last, result.dofs, natural, neuron, target, goal, tolerance)
        if fresh is not None:
            return fresh
    dofs, positions = result.dofs, result.positions
    if _at_bound(dofs, kin.lo, kin.hi):  # step 6
        limit = max(rates.inner_step, INNER_TRAVEL * travel)
        dofs, positions = _limit_inner_travel(kin, last, before, dofs, positions, limit)
        if dofs is not result.dofs:
            dofs, positions = _reach_with_last_joint(kin, dofs, target, goal, tolerance, max_iterations, length)
            return TrackStep(dofs, positions, neuron, result.iterations)
    return TrackStep(dofs, positions, neuron, result.iterations, result.frame)


def _walled_off(solver: "Solver", onto_target, last, stuck, natural, neuron, target, goal,
                tolerance) -> TrackStep | None:
    """The nearest way out when the stepped posture cannot reach: starts ever farther along the
    way to the natural goal (a straight knee stuck on its bound reaches once it has bent a
    little), then the goal itself, then the stateless answer; None when nothing reaches."""
    kin = solver.kinematics
    # First the stuck posture with its DOFs on a bound moved inward (past a straight knee's
    # singular point), then postures on the way to the natural goal.
    starts = [_off_the_bounds(stuck, kin.lo, kin.hi, UNPIN)]
    starts += [last + share * (natural.dofs - last) for share in WAY_OUT]
    for start in starts:
        tried = onto_target(start)
        if tried.error <= tolerance:
            return TrackStep(tried.dofs, tried.positions, neuron, tried.iterations, tried.frame)
    if natural.error <= tolerance:
        return TrackStep(natural.dofs, natural.positions, neuron, natural.iterations, natural.frame)
    neuron = solver.best_neuron(target, goal)
    fresh = onto_target(_neuron_start(solver, neuron))
    if fresh.error <= tolerance:
        return TrackStep(fresh.dofs, fresh.positions, neuron, fresh.iterations, fresh.frame)
    return None


@numba.njit(cache=True)
def _off_the_bounds(q, lo, hi, share):
    """``q`` with every DOF that sits on a bound moved inward by ``share`` of its range."""
    out = q.copy()
    for c in range(q.shape[0]):
        span = hi[c] - lo[c]
        if q[c] >= hi[c] - 1e-6:
            out[c] = hi[c] - share * span
        elif q[c] <= lo[c] + 1e-6:
            out[c] = lo[c] + share * span
    return out


def _neuron_start(solver: "Solver", neuron: int) -> np.ndarray:
    kin = solver.kinematics
    return np.clip(solver.model.posture_map.weights[neuron], kin.lo, kin.hi)


@numba.njit(cache=True)
def _at_bound(q, lo, hi):
    """Whether a DOF with a range of its own sits on a bound of the table."""
    for c in range(q.shape[0]):
        if hi[c] > lo[c] and (q[c] <= lo[c] + 1e-6 or q[c] >= hi[c] - 1e-6):
            return True
    return False


@numba.njit(cache=True)
def _step_toward(last, natural, pull, dof_step, scale, lo, hi):
    """``last`` moved a share ``pull`` toward ``natural``, each DOF by at most ``dof_step × scale``."""
    out = np.empty_like(last)
    for c in range(last.shape[0]):
        cap = dof_step[c] * scale
        out[c] = min(hi[c], max(lo[c], last[c] + min(cap, max(-cap, pull * (natural[c] - last[c])))))
    return out


@numba.njit(cache=True)
def _inner_travel(positions, before):
    """The largest distance an inner joint moved between two postures' positions."""
    most = 0.0
    for j in range(1, positions.shape[0] - 1):
        d = 0.0
        for i in range(3):
            d += (positions[j, i] - before[j, i]) ** 2
        most = max(most, d)
    return np.sqrt(most)


def _distance(a: np.ndarray, b: np.ndarray) -> float:
    return math.sqrt((a[0] - b[0]) ** 2 + (a[1] - b[1]) ** 2 + (a[2] - b[2]) ** 2)


def _limit_inner_travel(kin, last: np.ndarray, before: np.ndarray, dofs: np.ndarray, positions: np.ndarray,
                        limit: float):
    """The posture moved back toward ``last`` until no inner joint travels farther than ``limit``.

    Where the table stops a joint, reaching the next target can ask the others to re-route at
    once: the knee or elbow then swings by several times the end effector's own travel. Such a
    frame takes part of the way now and the rest over the next frames (the end effector lags a
    little there) rather than popping.
    """
    def within(p: np.ndarray) -> bool:
        return _inner_travel(p, before) <= limit

    if kin.offsets.shape[0] < 2 or _inner_travel(positions, before) <= REROUTE * limit:
        return dofs, positions  # an ordinary frame: fast motion, not a re-route
    low, high = 0.0, 1.0  # share of the way from last to dofs: low satisfies the limit
    for _ in range(16):
        mid = 0.5 * (low + high)
        if within(forward_positions(kin, last + mid * (dofs - last))):
            low = mid
        else:
            high = mid
    kept = last + low * (dofs - last)
    return kept, forward_positions(kin, kept)


def _reach_with_last_joint(kin, dofs: np.ndarray, target: np.ndarray, goal: "Goal", tolerance: float,
                           max_iterations: int, length: float):
    """Close what a limited frame left of the gap with the last joint alone, which moves no inner
    joint: its other DOFs are frozen by giving them an empty range."""
    first = int(kin.joint_start[-2])
    lo, hi = dofs.copy(), dofs.copy()
    lo[first:], hi[first:] = kin.lo[first:], kin.hi[first:]
    frozen = dataclasses.replace(kin, lo=lo, hi=hi)
    result = refine_dls(frozen, dofs, target, tolerance, max_iterations, length, goal.frame, goal.orientation_weight, goal.hint, goal.hint_weight)
    return result.dofs, result.positions
