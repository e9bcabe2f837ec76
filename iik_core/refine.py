"""Refinement: pulling a posture exactly onto a target without leaving the joint regions.

Postures are :mod:`.posture` coordinates (a quaternion per ball joint, angles per hinge) and
the regions are :mod:`.limits`' rotation-space regions; no channel value appears here.

:func:`refine_ccd` (position only, the paper's method):

1. **Limited CCD.** For each joint from the last to the first, the angle α between joint→end
   effector and joint→target about the axis of their cross product. If the joint turned by α
   would leave its region, α is halved and tried again, up to ``halvings`` times; after that
   the turn is projected into the region and kept only if it brings the end effector closer,
   else the joint is skipped. A hinge turns only about its own channel axes: each channel
   takes the step that is optimal about its current axis.
2. **Bounded polish.** Against a region's bound CCD stalls (a sweep gains less than
   ``STALL_GAIN``): from then on the damped least squares below finishes the job.

:func:`refine_dls` (damped least squares, with an optional orientation goal and hint) moves every
joint at once by the smallest step that reduces the error, so a posture that starts natural
stays close to where it started. A ball joint's step is a rotation vector in limb space (three
columns of the Jacobian: turns about the limb-space axes), so "smallest" is the actual rotation
each joint makes, whatever its channels; a hinge's step is its channel angles. Each iteration
solves ``Δ = Jᵀ (JJᵀ + μ·d·I)⁻¹ e`` over the joints free to move, turns the joints by ``Δ``,
projects each into its region, and keeps the step only if the error fell; otherwise ``μ`` grows
tenfold and the step is tried again (Levenberg-Marquardt). A joint resting on a bound that the
step would push further out is held on it: the Jacobian's columns lose their component along
the bound's outward normal (:func:`~.limits.boundary_normals`; for a hinge, the channel stops).
``e`` stacks the position error in limb lengths; with an orientation goal, the rotation vector
from the end-effector frame to the goal (radians) times ``√weight``; with a hint, the arc by
which the first inner joint (knee, elbow) must swing about the first joint → target axis to lie
toward the hint, and its distance to the hint. Position has priority: when it cannot be met
together with the rest inside the regions, a second phase polishes the position alone from
the compromise, so the answer reaches the target and the orientation is as close as the
regions then allow.

An iteration is one CCD sweep over the chain or one damped-least-squares step. Everything is
compiled with numba and works on plain arrays, so a refinement costs microseconds.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numba
import numpy as np

from .kinematics import Kinematics, _frame_quaternion, cross, distance, dot, fill1, forward, \
    joint_quaternions_into, rotation_vector, set1, set2, set3, turn_joint
from .limits import ARC, SWING_TWIST, _arc_clip, _arc_inside, boundary_normals, hinge_pressed, joint_inside, \
    project, project_joint
from .posture import BALL, to_channels, wrap180

STALL_GAIN = 0.05  # a CCD sweep that removes less than this share of the error has stalled
POLISH_ROUNDS = 2  # damped-least-squares phases after a CCD stall, each followed by CCD again
POLISH_STALL = 1e-6  # a polish ends after three steps in a row gaining less than this share of the cost
HALVINGS = 6
ORIENTATION_TOLERANCE_DEG = 0.05
ORIENTATION_SCALE = 0.5  # 1 rad of orientation error weighs as much as half a limb length
HINT_SCALE = 1.0  # the hint's arc, in limb lengths, weighs as the position error (the
#                  second phase still puts position first)
HINT_DISTANCE_WEIGHT = 1.0  # the knee's distance to the hint, relative to the hint's distance
MAX_STEP_DEG = 30.0  # no joint turns by more than this in one step
PRESSED_SLACK_DEG = 1e-6  # a joint this close to a bound rests on it
GOAL_STALL = 1e-6  # a compromise with an orientation or hint ends after three steps gaining less than this share
_ORIENTATION_TOLERANCE = float(np.radians(ORIENTATION_TOLERANCE_DEG))
_EYE = np.eye(3)
_ZERO3 = np.zeros(3)


@dataclass(frozen=True)
class RefineResult:
    coords: np.ndarray  # the posture, coordinates
    positions: np.ndarray
    error: float
    iterations: int
    frame: np.ndarray  # the end-effector frame (3, 3)


class Posed(NamedTuple):
    """A refined posture with everything an answer reports, from one compiled call."""

    dofs: np.ndarray  # channel values, the encoding nearest the reference asked for
    coords: np.ndarray
    positions: np.ndarray  # (n_joints + 1, 3)
    quaternions: np.ndarray  # (n_joints, 4) each joint's local rotation, w x y z
    orientation: np.ndarray  # (4,) the end-effector frame as a quaternion, w x y z
    error: float
    iterations: int


def limb_length(kin: Kinematics) -> float:
    return float(np.linalg.norm(kin.offsets[1:], axis=1).sum() + np.linalg.norm(kin.end_offset))


def refine_ccd(kin: Kinematics, start: np.ndarray, target: np.ndarray, tolerance: float, max_iterations: int,
               halvings: int = HALVINGS, polish: bool = True) -> RefineResult:
    """Refine ``start`` (coordinates; projected into the regions first) toward ``target``; see
    the module notes. ``polish=False`` gives the paper's limited CCD alone (to compare methods)."""
    q = np.array(start, dtype=np.float64)
    t = np.asarray(target, dtype=np.float64)
    scratch = _dls_scratch(kin.arrays, 0.0)
    error, iterations = _refine(kin.arrays, q, t, float(tolerance), int(max_iterations), int(halvings), bool(polish),
                                limb_length(kin), scratch)
    return RefineResult(q, scratch[0].copy(), float(error), int(iterations), scratch[4].copy())


def refine_ccd_posed(kin: Kinematics, start: np.ndarray, target: np.ndarray, tolerance: float,
                     max_iterations: int, near: np.ndarray, scale: float) -> Posed:
    """:func:`refine_ccd` from ``start`` with the answer's channels (the encoding nearest
    ``near``), joint quaternions and end-effector orientation computed in the same compiled
    call: the solver's per-target path, where several calls' overhead would cost as much as the
    refinement."""
    q = np.array(start, dtype=np.float64)
    n = kin.offsets.shape[0]
    dofs, quaternions, orientation = np.empty(near.shape[0]), np.empty((n, 4)), np.empty(4)
    positions = np.empty((n + 1, 3))
    error, iterations = _refine_posed(kin.arrays, q, np.asarray(target, dtype=np.float64), float(tolerance),
                                      int(max_iterations), float(scale), near, dofs, positions, quaternions,
                                      orientation)
    return Posed(dofs, q, positions, quaternions, orientation, float(error), int(iterations))


def refine_dls(kin: Kinematics, start: np.ndarray, target: np.ndarray, tolerance: float, max_iterations: int,
               scale: float, orientation: np.ndarray | None = None, orientation_weight: float = 1.0,
               hint: np.ndarray | None = None, hint_weight: float = 1.0, free: np.ndarray | None = None) -> RefineResult:
    """Refine ``start`` (coordinates inside the regions) onto ``target`` and, if given, the
    end-effector orientation ``orientation`` (a 3×3 limb-space rotation matrix), swinging the
    first inner joint toward ``hint`` where that costs neither; see the module notes.

    ``scale`` is the limb length (position errors are measured in it); ``free`` (one flag per
    joint, default all) names the joints that may move.
    """
    q = np.array(start, dtype=np.float64)  # a copy: refined in place
    t = target if type(target) is np.ndarray and target.dtype == np.float64 else np.asarray(target, dtype=np.float64)
    goal = _EYE if orientation is None else np.ascontiguousarray(orientation, dtype=np.float64)
    weight = 0.0 if orientation is None else (ORIENTATION_SCALE * float(orientation_weight)) ** 2
    pole = _ZERO3 if hint is None else np.ascontiguousarray(hint, dtype=np.float64)
    pull = 0.0 if hint is None else (HINT_SCALE * float(hint_weight)) ** 2
    arrays = kin.arrays
    scratch = _dls_scratch(arrays, 0.0)
    free = np.ones(kin.offsets.shape[0], dtype=np.int64) if free is None else np.asarray(free, dtype=np.int64)
    error, iterations = refine_dls_in(arrays, q, t, goal, weight, pole, pull, float(tolerance),
                                      _ORIENTATION_TOLERANCE, int(max_iterations), float(scale), free, scratch)
    return RefineResult(q, scratch[0].copy(), float(error), int(iterations), scratch[4].copy())


# --- limited CCD -------------------------------------------------------------------------------

@numba.njit(cache=True, nogil=True)
def _turn(m, axis, angle_rad):
    """``m @ R_axis(angle)`` in place: only two columns change."""
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    j, k = (axis + 1) % 3, (axis + 2) % 3
    for i in range(3):
        mj, mk = m[i, j], m[i, k]
        m[i, j] = c * mj + s * mk
        m[i, k] = -s * mj + c * mk


@numba.njit(cache=True, nogil=True)
def _ccd_ball(kin, q, j, t, positions, parents, frame, halvings):
    """One CCD step on ball joint ``j``."""
    n = kin[0].shape[0]
    a = positions[n] - positions[j]
    b = t - positions[j]
    na, nb = np.sqrt(dot(a, a)), np.sqrt(dot(b, b))
    if na < 1e-12 or nb < 1e-12:
        return
    axis = cross(a, b)
    length = np.sqrt(dot(axis, axis))
    angle = np.arccos(min(1.0, max(-1.0, dot(a, b) / (na * nb))))
    if length < 1e-15 or angle < 1e-12:
        return
    axis /= length
    first = kin[3][j]
    saved = np.empty(4)
    for c in range(4):
        saved[c] = q[first + c]
    full = angle
    for _ in range(halvings + 1):
        for c in range(4):
            q[first + c] = saved[c]
        turn_joint(kin, q, j, parents[j], axis[0] * angle, axis[1] * angle, axis[2] * angle)
        if joint_inside(q, j, kin[2], kin[3], kin[4], kin[5], kin[7], kin[8], kin[9], 0.0):
            return
        angle *= 0.5
    # Every turn leaves the region: the projection of the smallest one or of the whole turn (a
    # region as narrow as a hinge's keeps only the turn's share about its axis), whichever
    # brings the end effector closer, and only if it does.
    before = distance(positions[n], t)
    best, best_error = saved.copy(), before
    for turn in (2.0 * angle, full):
        for c in range(4):
            q[first + c] = saved[c]
        turn_joint(kin, q, j, parents[j], axis[0] * turn, axis[1] * turn, axis[2] * turn)
        project_joint(q, j, kin[2], kin[3], kin[4], kin[5], kin[7], kin[8], kin[9])
        forward(kin, q, positions, parents, frame)
        error = distance(positions[n], t)
        if error < best_error:
            best_error = error
            for c in range(4):
                best[c] = q[first + c]
    for c in range(4):
        q[first + c] = best[c]
    forward(kin, q, positions, parents, frame)


@numba.njit(cache=True, nogil=True)
def _ccd_hinge(kin, q, j, t, positions, parents, frame, halvings):
    """CCD on a hinge: each channel about its own current axis, within its arc."""
    n = kin[0].shape[0]
    chstart, axes, cstart, lkinds, lstart, ldata = kin[4], kin[5], kin[3], kin[7], kin[8], kin[9]
    first, last = chstart[j], chstart[j + 1]
    arc = lkinds[j] == ARC
    for c in range(last - 1, first - 1, -1):
        m = parents[j].copy()
        for before in range(first, c):
            _turn(m, axes[before], np.radians(q[cstart[j] + before - first]))
        u = np.empty(3)
        for i in range(3):
            u[i] = m[i, axes[c]]
        a = positions[n] - positions[j]
        b = t - positions[j]
        a = a - dot(a, u) * u
        b = b - dot(b, u) * u
        if dot(a, a) < 1e-24 or dot(b, b) < 1e-24:
            continue
        step = np.degrees(np.arctan2(dot(u, cross(a, b)), dot(a, b)))
        k = cstart[j] + c - first
        current = q[k]
        at = lstart[j] + 2 * (c - first)
        accepted = False
        for _ in range(halvings + 1):
            value = wrap180(current + step)
            if not arc or _arc_inside(value, ldata[at], ldata[at + 1], 0.0):
                q[k] = value
                accepted = True
                break
            step *= 0.5
        if not accepted:
            distance_before = distance(positions[n], t)
            q[k] = _arc_clip(wrap180(current + 2.0 * step), ldata[at], ldata[at + 1])
            forward(kin, q, positions, parents, frame)
            if distance(positions[n], t) >= distance_before:
                q[k] = current
        forward(kin, q, positions, parents, frame)


@numba.njit(cache=True, nogil=True)
def _ccd_sweep(kin, q, t, positions, parents, frame, halvings):
    kinds, chstart = kin[2], kin[4]
    for j in range(kinds.shape[0] - 1, -1, -1):
        if kinds[j] == BALL:
            _ccd_ball(kin, q, j, t, positions, parents, frame, halvings)
        elif chstart[j + 1] > chstart[j]:
            _ccd_hinge(kin, q, j, t, positions, parents, frame, halvings)
        forward(kin, q, positions, parents, frame)


@numba.njit(cache=True, nogil=True)
def _refine(kin, q, t, tolerance, max_iterations, halvings, polish, scale, scratch):
    """Limited CCD sweeps until the tolerance, the iteration limit or a stall; after a stall
    (with ``polish``) damped least squares on the position; where that ends short of the
    target, CCD once more from there (its joint-by-joint turns leave a bound that held the
    damped steps) and damped steps again. Each damped phase ends after three steps in a row
    that each gain less than ``POLISH_STALL`` of the cost: out of reach they only slide the
    limb along the nearest postures. ``(error, iterations)``; the posture's positions and end
    frame are left in ``scratch``."""
    positions, parents, frame = scratch[0], scratch[2], scratch[4]
    settings = scratch[-1]
    stall = settings[0]
    settings[0] = max(stall, POLISH_STALL)
    project(q, kin[2], kin[3], kin[4], kin[5], kin[7], kin[8], kin[9])
    forward(kin, q, positions, parents, frame)
    n = kin[0].shape[0]
    error = distance(positions[n], t)
    iterations = 0
    polished = 0
    free = np.ones(n, dtype=np.int64)
    while error > tolerance and iterations < max_iterations:
        iterations += 1
        _ccd_sweep(kin, q, t, positions, parents, frame, halvings)
        new_error = distance(positions[n], t)
        stalled = error - new_error < STALL_GAIN * error
        error = new_error
        if stalled and polish and error > tolerance and iterations < max_iterations:
            iterations += _dls_phase(kin, q, t, _EYE, 0.0, _ZERO3, 0.0, tolerance, _ORIENTATION_TOLERANCE,
                                     max_iterations - iterations, scale, free, scratch)
            polished += 1
            after = distance(positions[n], t)
            if polished == POLISH_ROUNDS or after > error * (1.0 - 1e-9):
                break  # neither gains any more: the target is out of reach
            error = after
    settings[0] = stall
    return distance(positions[n], t), iterations


@numba.njit(cache=True, nogil=True)
def _refine_posed(kin, q, t, tolerance, max_iterations, scale, near, dofs, positions, quaternions, orientation):
    scratch = _dls_scratch(kin, 0.0)
    error, iterations = _refine(kin, q, t, tolerance, max_iterations, HALVINGS, True, scale, scratch)
    set2(positions, scratch[0])
    joint_quaternions_into(kin, q, quaternions)
    set1(orientation, _frame_quaternion(scratch[4]))
    to_channels(q, near, kin[2], kin[3], kin[4], kin[5], dofs)
    return error, iterations


# --- damped least squares ----------------------------------------------------------------------

@numba.njit(cache=True, nogil=True)
def _dls_scratch(kin, stall):
    """What :func:`_dls_phase` works in, allocated once per refinement (a tracked frame refines
    several times): ``positions, trial positions, parents, trial parents, frame, trial frame``,
    the column axes and joints, the Jacobian and its systems, residuals, steps, and the stall
    rule's share (0 for none: see :func:`_dls_phase`)."""
    n = kin[0].shape[0]
    columns = kin[6][-1]
    size = kin[3][-1]
    col_joint = np.empty(columns, dtype=np.int64)
    for j in range(n):
        for c in range(kin[6][j], kin[6][j + 1]):
            col_joint[c] = j
    return (np.empty((n + 1, 3)), np.empty((n + 1, 3)), np.empty((n, 3, 3)), np.empty((n, 3, 3)),
            np.empty((3, 3)), np.empty((3, 3)), np.empty((columns, 3)), col_joint, np.zeros((10, columns)),
            np.zeros((10, 10)), np.zeros((10, 10)), np.zeros(10), np.zeros(10), np.zeros(3), np.zeros(3),
            np.empty(size), np.zeros(columns), np.zeros(columns), np.zeros(10), np.empty((3, 3)),
            np.array([stall]))


@numba.njit(cache=True, nogil=True)
def _column_axes(kin, q, parents, u):
    """Each Jacobian column's limb-space axis: a ball's three are the limb-space axes, a hinge
    channel's is its axis as seen after the joint's channels before it."""
    kinds, cstart, chstart, axes, colstart = kin[2], kin[3], kin[4], kin[5], kin[6]
    for j in range(kinds.shape[0]):
        c0 = colstart[j]
        if kinds[j] == BALL:
            for k in range(3):
                for i in range(3):
                    u[c0 + k, i] = 1.0 if i == k else 0.0
            continue
        m = parents[j].copy()
        for c in range(chstart[j], chstart[j + 1]):
            for i in range(3):
                u[c0 + c - chstart[j], i] = m[i, axes[c]]
            _turn(m, axes[c], np.radians(q[cstart[j] + c - chstart[j]]))


@numba.njit(cache=True, nogil=True)
def _apply_step(kin, q, step, shrink, parents, free, out):
    """``out`` ← ``q`` with every free joint turned by its share of ``step`` (degrees per
    column), then projected into its region."""
    kinds, cstart, colstart = kin[2], kin[3], kin[6]
    for c in range(q.shape[0]):
        out[c] = q[c]
    per_degree = np.pi / 180.0
    for j in range(kinds.shape[0]):
        if free[j] == 0:
            continue
        c0 = colstart[j]
        if kinds[j] == BALL:
            turn_joint(kin, out, j, parents[j], shrink * step[c0] * per_degree, shrink * step[c0 + 1] * per_degree,
                       shrink * step[c0 + 2] * per_degree)
        else:
            for k in range(colstart[j + 1] - c0):
                out[cstart[j] + k] = wrap180(q[cstart[j] + k] + shrink * step[c0 + k])
        project_joint(out, j, kin[2], kin[3], kin[4], kin[5], kin[7], kin[8], kin[9])


@numba.njit(cache=True, nogil=True)
def _hold_pressed(kin, q, parents, jac, gradient, rows, normals):
    """Hold each joint that rests on a bound its step would cross: a hinge channel's column is
    zeroed, a ball's three columns lose their component along each such outward normal."""
    kinds, cstart, colstart, lkinds, lstart, ldata = kin[2], kin[3], kin[6], kin[7], kin[8], kin[9]
    kept = np.empty((3, 3))
    for j in range(kinds.shape[0]):
        c0 = colstart[j]
        if lkinds[j] == ARC:
            for k in range(colstart[j + 1] - c0):
                side = hinge_pressed(q, j, k, kinds, cstart, lkinds, lstart, ldata, PRESSED_SLACK_DEG)
                g = gradient[c0 + k]
                if (side > 0 and g > 0.0) or (side < 0 and g < 0.0):
                    for r in range(rows):
                        jac[r, c0 + k] = 0.0
                    gradient[c0 + k] = 0.0
        elif lkinds[j] == SWING_TWIST:
            count = boundary_normals(q, j, kinds, cstart, lkinds, lstart, ldata, PRESSED_SLACK_DEG, normals)
            held = 0
            for m in range(count):
                # the normal in limb space, made orthogonal to those already held
                v = np.empty(3)
                for i in range(3):
                    v[i] = parents[j, i, 0] * normals[m, 0] + parents[j, i, 1] * normals[m, 1] \
                        + parents[j, i, 2] * normals[m, 2]
                for h in range(held):
                    along = dot(v, kept[h])
                    for i in range(3):
                        v[i] -= along * kept[h, i]
                length = np.sqrt(dot(v, v))
                if length < 1e-9:
                    continue
                v /= length
                g = gradient[c0] * v[0] + gradient[c0 + 1] * v[1] + gradient[c0 + 2] * v[2]
                if g <= 0.0:
                    continue
                for r in range(rows):
                    s = jac[r, c0] * v[0] + jac[r, c0 + 1] * v[1] + jac[r, c0 + 2] * v[2]
                    for i in range(3):
                        jac[r, c0 + i] -= s * v[i]
                for i in range(3):
                    gradient[c0 + i] -= g * v[i]
                    kept[held, i] = v[i]
                held += 1


@numba.njit(cache=True, nogil=True)
def _residual(positions, frame, t, goal, root_weight, hint, hint_root_weight, scale, e, tangent):
    """Stacked error: position (limb lengths), weighted orientation (radians), then the weighted
    hint error: the arc (limb lengths) by which the first inner joint must swing about the
    first joint → target axis to lie in the half-plane toward the hint, and its distance to the
    hint. ``tangent`` receives the direction of that swing. Returns the squared norm."""
    n = positions.shape[0] - 1
    for i in range(3):
        e[i] = (t[i] - positions[n, i]) / scale
    for i in range(3, 10):
        e[i] = 0.0
    fill1(tangent, 0.0)
    if root_weight > 0.0:
        m = np.empty((3, 3))
        for i in range(3):
            for k in range(3):
                m[i, k] = goal[i, 0] * frame[k, 0] + goal[i, 1] * frame[k, 1] + goal[i, 2] * frame[k, 2]
        r = rotation_vector(m)
        for i in range(3):
            e[3 + i] = root_weight * r[i]
    if hint_root_weight > 0.0 and n >= 2:
        axis_norm = np.sqrt(dot(t, t))
        if axis_norm > 1e-12:
            a = t / axis_norm
            k = positions[1] - dot(positions[1], a) * a
            h = hint - dot(hint, a) * a
            k_norm, h_norm = np.sqrt(dot(k, k)), np.sqrt(dot(h, h))
            if k_norm > 1e-12 and h_norm > 1e-12:
                swing = np.arctan2(dot(a, cross(k, h)), dot(k, h))
                direction = cross(a, k) / k_norm
                set1(tangent, direction)
                e[6] = hint_root_weight * swing * k_norm / scale
        # and toward the hint itself, relative to its distance: strong for a hint where the knee
        # can be, fading for a pole far out (as in the solver's cost)
        reach = max(np.sqrt(dot(hint, hint)), 1e-300)
        for i in range(3):
            e[7 + i] = hint_root_weight * HINT_DISTANCE_WEIGHT * (hint[i] - positions[1, i]) / reach
    return dot(e[:3], e[:3]) + dot(e[3:6], e[3:6]) + e[6] * e[6] + dot(e[7:10], e[7:10])


@numba.njit(cache=True, nogil=True)
def _dls_phase(kin, q, t, goal, weight, hint, hint_weight, tolerance, orient_tolerance, max_iterations, scale,
               free, scratch):
    """Levenberg-Marquardt iterations until position and orientation are met or no step helps;
    returns the count. The hint only shapes the steps: it is a preference, not a goal.

    The step ``(JᵀJ + μI)⁻¹ Jᵀe`` is computed as its equal ``Jᵀ (JJᵀ + μI)⁻¹ e``: the system is as
    small as the error (3 rows for a position, 6 with an orientation, 10 with a hint). Joints
    with ``free[j] == 0`` keep their rotation. With a stall share (``scratch``'s last entry),
    three steps in a row that each gain less than that share of the cost end the search: the
    target is out of reach and the steps only slide the limb along the postures nearest it."""
    positions, trial_positions, parents, trial_parents, frame, trial_frame, u, col_joint, jac, gram, system, \
        e, e_new, tangent, tangent_new, trial, gradient, step, y, normals, settings = scratch
    n = kin[0].shape[0]
    colstart, kinds = kin[6], kin[2]
    columns = u.shape[0]
    rows = 10 if hint_weight > 0.0 else (6 if weight > 0.0 else 3)
    root_weight = np.sqrt(weight)
    hint_root_weight = np.sqrt(hint_weight)
    fill1(tangent, 0.0)
    fill1(tangent_new, 0.0)
    forward(kin, q, positions, parents, frame)
    cost = _residual(positions, frame, t, goal, root_weight, hint, hint_root_weight, scale, e, tangent)
    reach = max(np.sqrt(dot(hint, hint)), 1e-300)
    lam = 1e-3
    per_degree = np.pi / 180.0
    iterations = 0
    stall, slow = settings[0], 0
    while iterations < max_iterations:
        position_error = np.sqrt(dot(e[:3], e[:3])) * scale
        met = position_error <= tolerance
        if met and weight > 0.0:
            met = np.sqrt(dot(e[3:6], e[3:6])) / root_weight <= orient_tolerance
        if met and hint_weight > 0.0 and iterations > 0:
            met = abs(e[6]) < 1e-3  # a few more steps toward the hint while they help
        if met:
            break
        iterations += 1
        _column_axes(kin, q, parents, u)
        for c in range(columns):
            pj = col_joint[c]
            if free[pj] == 0:
                for r in range(rows):
                    jac[r, c] = 0.0
                gradient[c] = 0.0
                continue
            l0 = positions[n, 0] - positions[pj, 0]
            l1 = positions[n, 1] - positions[pj, 1]
            l2 = positions[n, 2] - positions[pj, 2]
            jac[0, c] = (u[c, 1] * l2 - u[c, 2] * l1) * per_degree / scale
            jac[1, c] = (u[c, 2] * l0 - u[c, 0] * l2) * per_degree / scale
            jac[2, c] = (u[c, 0] * l1 - u[c, 1] * l0) * per_degree / scale
            if rows > 3:
                for i in range(3):
                    jac[3 + i, c] = root_weight * u[c, i] * per_degree if weight > 0.0 else 0.0
            if rows > 6:
                for i in range(6, 10):
                    jac[i, c] = 0.0
                if pj == 0:  # only the first joint moves the first inner joint
                    k0 = positions[1, 0] - positions[0, 0]
                    k1 = positions[1, 1] - positions[0, 1]
                    k2 = positions[1, 2] - positions[0, 2]
                    s0 = u[c, 1] * k2 - u[c, 2] * k1
                    s1 = u[c, 2] * k0 - u[c, 0] * k2
                    s2 = u[c, 0] * k1 - u[c, 1] * k0
                    jac[6, c] = hint_root_weight * (tangent[0] * s0 + tangent[1] * s1 + tangent[2] * s2) \
                        * per_degree / scale
                    jac[7, c] = hint_root_weight * HINT_DISTANCE_WEIGHT * s0 * per_degree / reach
                    jac[8, c] = hint_root_weight * HINT_DISTANCE_WEIGHT * s1 * per_degree / reach
                    jac[9, c] = hint_root_weight * HINT_DISTANCE_WEIGHT * s2 * per_degree / reach
            g = 0.0
            for r in range(rows):
                g += jac[r, c] * e[r]
            gradient[c] = g
        _hold_pressed(kin, q, parents, jac, gradient, rows, normals)
        trace = 0.0
        for c in range(columns):
            for r in range(rows):
                trace += jac[r, c] * jac[r, c]
        # J Jᵀ by hand: for these sizes a BLAS call costs more than the sums.
        for a in range(rows):
            for b in range(a, rows):
                v = 0.0
                for c in range(columns):
                    v += jac[a, c] * jac[b, c]
                gram[a, b] = v
                gram[b, a] = v
        damping = max(trace / columns, 1e-300)
        improved = False
        for _ in range(12):
            for a in range(rows):
                for b in range(rows):
                    system[a, b] = gram[a, b]
                system[a, a] += lam * damping
                y[a] = e[a]
            _cholesky_solve_into(system, y, rows)
            for c in range(columns):
                v = 0.0
                for r in range(rows):
                    v += jac[r, c] * y[r]
                step[c] = v
            biggest = 0.0
            for j in range(n):
                c0, c1 = colstart[j], colstart[j + 1]
                if kinds[j] == BALL:
                    biggest = max(biggest, np.sqrt(step[c0] ** 2 + step[c0 + 1] ** 2 + step[c0 + 2] ** 2))
                else:
                    for c in range(c0, c1):
                        biggest = max(biggest, abs(step[c]))
            shrink = MAX_STEP_DEG / biggest if biggest > MAX_STEP_DEG else 1.0
            _apply_step(kin, q, step, shrink, parents, free, trial)
            forward(kin, trial, trial_positions, trial_parents, trial_frame)
            new_cost = _residual(trial_positions, trial_frame, t, goal, root_weight, hint, hint_root_weight, scale,
                                 e_new, tangent_new)
            if new_cost < cost:
                gain = cost - new_cost
                set1(q, trial)
                set1(e, e_new)
                set1(tangent, tangent_new)
                set2(positions, trial_positions)
                set3(parents, trial_parents)
                set2(frame, trial_frame)
                cost = new_cost
                lam = max(lam / 3.0, 1e-9)
                improved = gain > 1e-14 * max(cost, 1e-300) or gain > 1e-24
                slow = slow + 1 if stall > 0.0 and gain < stall * (cost + gain) else 0
                if slow >= 3:
                    improved = False
                break
            lam *= 10.0
        if not improved:
            break
    return iterations


@numba.njit(cache=True, nogil=True)
def _cholesky_solve_into(m, x, n):
    """``x ← m⁻¹ x`` over the leading ``n`` rows, for a symmetric positive definite ``m``
    (overwritten)."""
    for j in range(n):
        s = m[j, j]
        for k in range(j):
            s -= m[j, k] * m[j, k]
        d = np.sqrt(max(s, 1e-300))
        m[j, j] = d
        for i in range(j + 1, n):
            s = m[i, j]
            for k in range(j):
                s -= m[i, k] * m[j, k]
            m[i, j] = s / d
    for i in range(n):
        s = x[i]
        for k in range(i):
            s -= m[i, k] * x[k]
        x[i] = s / m[i, i]
    for i in range(n - 1, -1, -1):
        s = x[i]
        for k in range(i + 1, n):
            s -= m[k, i] * x[k]
        x[i] = s / m[i, i]


@numba.njit(cache=True, nogil=True)
def refine_dls_in(kin, q, t, goal, weight, hint, hint_weight, tolerance, orient_tolerance, max_iterations, scale,
                  free, scratch):
    """Damped least squares onto the goals, then (when orientation or hint kept the position
    off) onto the position alone: ``(error, iterations)``; the posture's positions and end
    frame are left in ``scratch[0]`` and ``scratch[4]``."""
    n = kin[0].shape[0]
    goals = weight > 0.0 or hint_weight > 0.0
    everyone = True
    for j in range(n):
        everyone = everyone and free[j] != 0
    start = q.copy()
    # With an orientation or a hint, half the iterations are kept for the position alone (it
    # wins), and the compromise ends once its steps stop gaining (a hint far out is never met).
    settings = scratch[-1]
    stall = settings[0]
    if goals:
        settings[0] = max(stall, GOAL_STALL)
    first = max(1, max_iterations // 2) if goals else max_iterations
    iterations = _dls_phase(kin, q, t, goal, weight, hint, hint_weight, tolerance, orient_tolerance,
                            min(first, max_iterations), scale, free, scratch)
    settings[0] = stall
    positions = scratch[0]
    if goals and distance(positions[n], t) > tolerance and iterations < max_iterations:
        # Position wins: from the compromise, reach the target and let orientation and hint give
        # (half of what is left, the rest for a search from the start should this one fail).
        left = max_iterations - iterations
        settings[0] = max(stall, POLISH_STALL)  # out of reach, its last steps only slide the limb
        iterations += _dls_phase(kin, q, t, goal, 0.0, hint, 0.0, tolerance, orient_tolerance,
                                 max(1, left // 2) if everyone else left, scale, free, scratch)
        settings[0] = stall
        if everyone and distance(positions[n], t) > tolerance and iterations < max_iterations:
            # The position is not met: CCD and damped steps from where the compromise led (out of
            # reach, they find the nearest end far sooner than damped steps sliding there), and
            # from the start (the compromise may have led where a reachable target cannot be met).
            iterations += _refine(kin, q, t, tolerance, (max_iterations - iterations) // 2, HALVINGS, True, scale,
                                  scratch)[1]
            error = distance(positions[n], t)
            if error > tolerance and iterations < max_iterations:
                reached = q.copy()
                set1(q, start)
                iterations += _refine(kin, q, t, tolerance, max_iterations - iterations, HALVINGS, True, scale,
                                      scratch)[1]
                if distance(positions[n], t) >= error:
                    set1(q, reached)
                    _position_of(kin, q, scratch)
    return distance(positions[n], t), iterations


@numba.njit(cache=True, nogil=True)
def _position_of(kin, q, scratch):
    forward(kin, q, scratch[0], scratch[2], scratch[4])
