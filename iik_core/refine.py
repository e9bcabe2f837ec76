"""Refinement: cyclic coordinate descent (CCD) limited by the DOF range table.

:func:`refine_ccd` pulls a posture's end effector onto a target without leaving the table:

1. **Limited CCD** (the paper's rule). For each joint from the last to the first, the angle α
   between joint→end effector and joint→target, about the axis of their cross product. If the
   joint turned by α would leave the table, α is halved and tried again, up to ``halvings``
   times; after that the turn is clamped into the table and kept only if it brings the end
   effector closer, else the joint is skipped. A joint's new local rotation is expressed in the
   Euler branch nearest its current DOFs before the table is checked (one rotation has many
   channel values; only the nearest one is comparable with the table). A joint with fewer than
   three rotation channels (a hinge) turns only about its own axes: each channel takes the
   step that is optimal about its current axis.
2. **Bounded polish.** Against the table, CCD stalls: a sweep then gains almost nothing. From
   that point each iteration is a projected damped-least-squares step on all DOFs at once
   (channels pinned at a bound that the step would push outward are held; the rest move, and
   the result is clipped into the table), with the damping raised until the step helps.
   It ends at the tolerance, at the iteration limit, or when no step helps any more (the target
   is out of reach within the table: the closest posture found is returned).

An iteration is one CCD sweep over the chain or one polish step. Everything is compiled with
numba and works on plain arrays, so a refinement costs microseconds, not milliseconds.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numba
import numpy as np

from .limits import DofRanges
from .rotations import AXIS_INDEX
from .skeleton import Limb

STALL_GAIN = 0.05  # a CCD sweep that removes less than this share of the error has stalled
HALVINGS = 6


@dataclass(frozen=True)
class Kinematics:
    """A limb flattened into the arrays the compiled kernels take."""

    offsets: np.ndarray  # (n_joints, 3)
    end_offset: np.ndarray  # (3,)
    channel_axis: np.ndarray  # (dof,) 0, 1, 2 for X, Y, Z
    joint_start: np.ndarray  # (n_joints + 1,) first DOF of each joint
    lo: np.ndarray
    hi: np.ndarray

    @classmethod
    def of(cls, limb: Limb, ranges: DofRanges) -> "Kinematics":
        axes = "".join(limb.axes)
        starts = [s.start for s in limb.dof_slices] + [limb.dof]
        return cls(
            np.ascontiguousarray(limb.offsets, dtype=np.float64),
            np.ascontiguousarray(limb.end_offset, dtype=np.float64),
            np.array([AXIS_INDEX[a] for a in axes], dtype=np.int64),
            np.array(starts, dtype=np.int64),
            np.ascontiguousarray(ranges.lo, dtype=np.float64),
            np.ascontiguousarray(ranges.hi, dtype=np.float64),
        )


@dataclass(frozen=True)
class RefineResult:
    dofs: np.ndarray
    positions: np.ndarray
    error: float
    iterations: int
    frame: np.ndarray | None = None  # the end-effector frame (3, 3), where the refinement had it


class Posed(NamedTuple):
    """A refined posture with everything an answer reports, from one compiled call."""

    dofs: np.ndarray
    positions: np.ndarray  # (n_joints + 1, 3)
    quaternions: np.ndarray  # (n_joints, 4) each joint's local rotation, w x y z
    orientation: np.ndarray  # (4,) the end-effector frame as a quaternion, w x y z
    error: float
    iterations: int


def refine_ccd_posed(kin: Kinematics, start: np.ndarray, target: np.ndarray, tolerance: float,
                     max_iterations: int) -> Posed:
    """:func:`refine_ccd` from ``start`` clipped into the table, with the answer's joint
    quaternions and end-effector orientation computed in the same compiled call: the solver's
    per-target path, where three calls' overhead would cost as much as the refinement."""
    q = np.array(start, dtype=np.float64)
    n = kin.offsets.shape[0]
    positions, quaternions, orientation = np.empty((n + 1, 3)), np.empty((n, 4)), np.empty(4)
    error, iterations = _refine_posed(kin.offsets, kin.end_offset, kin.channel_axis, kin.joint_start, kin.lo, kin.hi,
                                      q, np.asarray(target, dtype=np.float64), float(tolerance), int(max_iterations),
                                      positions, quaternions, orientation)
    return Posed(q, positions, quaternions, orientation, float(error), int(iterations))


def prepare_start(kin: Kinematics, limb: Limb, dofs: np.ndarray) -> np.ndarray:
    """A user's start posture inside the table: each joint whose channels already lie in their
    ranges as it is, any other in the Euler branch that needs the least clipping (nearest the
    table's middle among equals), then clipped (as :func:`~iik_core.rotations.nearest_euler`
    per joint, compiled: it runs every tracked frame)."""
    q = np.array(dofs, dtype=np.float64)
    _prepare(q, kin.joint_start, kin.lo, kin.hi)
    return q


@numba.njit(cache=True, nogil=True)
def _prepare(q, starts, lo, hi):
    # A joint inside its ranges is left alone: another branch of the same rotation would be an
    # equally valid table posture, but a track's next frame, blended from neurons in the
    # capture's own branch, must not find its previous answer moved to the other one (and a
    # branch chosen by its middle alone could be clipped into a different rotation).
    for j in range(starts.shape[0] - 1):
        first, last = starts[j], starts[j + 1]
        inside = True
        for c in range(first, last):
            inside = inside and lo[c] <= q[c] <= hi[c]
        if inside:
            continue
        one = np.empty(last - first)
        for c in range(first, last):
            middle = 0.5 * (lo[c] + hi[c])
            one[c - first] = q[c] + 360.0 * np.round((middle - q[c]) / 360.0)
        if last - first == 3:
            other = np.empty(3)
            other[0] = q[first] + 180.0
            other[1] = 180.0 - q[first + 1]
            other[2] = q[first + 2] + 180.0
            for n in range(3):
                middle = 0.5 * (lo[first + n] + hi[first + n])
                other[n] += 360.0 * np.round((middle - other[n]) / 360.0)
            if _branch_cost(other, lo, hi, first) < _branch_cost(one, lo, hi, first):
                one = other
        for c in range(first, last):
            q[c] = min(hi[c], max(lo[c], one[c - first]))


@numba.njit(cache=True, nogil=True)
def _branch_cost(values, lo, hi, first):
    """How far a joint's channel values lie outside their ranges (clipping would change the
    rotation by about that much), then, a thousandth as much, how far from the middles."""
    outside, off_middle = 0.0, 0.0
    for n in range(values.shape[0]):
        c = first + n
        outside += max(0.0, lo[c] - values[n], values[n] - hi[c]) ** 2
        off_middle += (values[n] - 0.5 * (lo[c] + hi[c])) ** 2
    return outside + 1e-3 * off_middle


def forward_positions(kin: Kinematics, dofs: np.ndarray) -> np.ndarray:
    """Limb-space positions ``(n_joints + 1, 3)`` of one posture (compiled; see ``Limb.forward``)."""
    positions = np.empty((kin.offsets.shape[0] + 1, 3))
    parents = np.empty((kin.offsets.shape[0], 3, 3))
    _forward(np.asarray(dofs, dtype=np.float64), kin.offsets, kin.end_offset, kin.channel_axis, kin.joint_start,
             positions, parents)
    return positions


def refine_ccd(
    kin: Kinematics,
    start: np.ndarray,
    target: np.ndarray,
    tolerance: float,
    max_iterations: int,
    halvings: int = HALVINGS,
    polish: bool = True,
) -> RefineResult:
    """Refine ``start`` (inside the table) toward ``target``; see the module notes.

    ``polish=False`` gives the paper's limited CCD alone (used to compare methods).
    """
    q = np.array(start, dtype=np.float64)
    t = np.asarray(target, dtype=np.float64)
    positions = np.empty((kin.offsets.shape[0] + 1, 3))
    error, iterations = _refine(
        kin.offsets, kin.end_offset, kin.channel_axis, kin.joint_start, kin.lo, kin.hi,
        q, t, float(tolerance), int(max_iterations), int(halvings), bool(polish), positions,
    )
    return RefineResult(q, positions, float(error), int(iterations))


# --- compiled kernels --------------------------------------------------------------------------


@numba.njit(cache=True, nogil=True)
def _mm(a, b):
    """3×3 product without BLAS (the matrices are tiny; a library call costs more than the math)."""
    out = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            out[i, j] = a[i, 0] * b[0, j] + a[i, 1] * b[1, j] + a[i, 2] * b[2, j]
    return out


@numba.njit(cache=True, nogil=True)
def _mtm(a, b):
    """``a.T @ b`` for 3×3."""
    out = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            out[i, j] = a[0, i] * b[0, j] + a[1, i] * b[1, j] + a[2, i] * b[2, j]
    return out


@numba.njit(cache=True, nogil=True)
def _mv(a, v):
    out = np.empty(3)
    for i in range(3):
        out[i] = a[i, 0] * v[0] + a[i, 1] * v[1] + a[i, 2] * v[2]
    return out


@numba.njit(cache=True, nogil=True)
def _cross(a, b):
    out = np.empty(3)
    out[0] = a[1] * b[2] - a[2] * b[1]
    out[1] = a[2] * b[0] - a[0] * b[2]
    out[2] = a[0] * b[1] - a[1] * b[0]
    return out


@numba.njit(cache=True, nogil=True)
def _dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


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
def _identity():
    out = np.zeros((3, 3))
    out[0, 0] = 1.0
    out[1, 1] = 1.0
    out[2, 2] = 1.0
    return out


@numba.njit(cache=True, nogil=True)
def _local(q, axes, first, last):
    out = _identity()
    for c in range(first, last):
        _turn(out, axes[c], np.radians(q[c]))
    return out


@numba.njit(cache=True, nogil=True)
def _forward(q, offsets, end_offset, axes, starts, positions, parents):
    """Positions into ``positions``; ``parents[j]`` = global frame of joint j's parent.

    One small allocation and no temporaries: CCD calls it after every joint it turns."""
    n = offsets.shape[0]
    frame = np.empty((3, 3))
    frame[:, :] = 0.0
    frame[0, 0] = frame[1, 1] = frame[2, 2] = 1.0
    for j in range(n):
        parents[j, :, :] = frame
        if j == 0:
            positions[0, :] = 0.0
        else:
            for i in range(3):
                positions[j, i] = positions[j - 1, i] + (frame[i, 0] * offsets[j, 0] + frame[i, 1] * offsets[j, 1]
                                                         + frame[i, 2] * offsets[j, 2])
        for c in range(starts[j], starts[j + 1]):
            _turn(frame, axes[c], np.radians(q[c]))
    for i in range(3):
        positions[n, i] = positions[n - 1, i] + (frame[i, 0] * end_offset[0] + frame[i, 1] * end_offset[1]
                                                 + frame[i, 2] * end_offset[2])


@numba.njit(cache=True, nogil=True)
def _distance(a, b):
    return np.sqrt((a[0] - b[0]) ** 2 + (a[1] - b[1]) ** 2 + (a[2] - b[2]) ** 2)


@numba.njit(cache=True, nogil=True)
def _rodrigues(u, angle):
    c, s = np.cos(angle), np.sin(angle)
    out = np.empty((3, 3))
    t = 1.0 - c
    out[0, 0] = c + t * u[0] * u[0]
    out[0, 1] = t * u[0] * u[1] - s * u[2]
    out[0, 2] = t * u[0] * u[2] + s * u[1]
    out[1, 0] = t * u[1] * u[0] + s * u[2]
    out[1, 1] = c + t * u[1] * u[1]
    out[1, 2] = t * u[1] * u[2] - s * u[0]
    out[2, 0] = t * u[2] * u[0] - s * u[1]
    out[2, 1] = t * u[2] * u[1] + s * u[0]
    out[2, 2] = c + t * u[2] * u[2]
    return out


@numba.njit(cache=True, nogil=True)
def _to_euler_near(m, axes, first, reference):
    """Tait-Bryan angles of ``m`` for the joint's three axes, the branch nearest ``reference``."""
    i, j, k = axes[first], axes[first + 1], axes[first + 2]
    s = 1.0 if (j - i) % 3 == 1 else -1.0
    b = np.arcsin(min(1.0, max(-1.0, s * m[i, k])))
    a = np.arctan2(-s * m[j, k], m[k, k])
    c = np.arctan2(-s * m[i, j], m[i, i])
    one = np.array([np.degrees(a), np.degrees(b), np.degrees(c)])
    two = np.array([one[0] + 180.0, 180.0 - one[1], one[2] + 180.0])
    for v in (one, two):
        for n in range(3):
            v[n] += 360.0 * np.round((reference[n] - v[n]) / 360.0)
    if np.sum((two - reference) ** 2) < np.sum((one - reference) ** 2):
        return two
    return one


@numba.njit(cache=True, nogil=True)
def _inside(v, lo, hi, first):
    for n in range(v.shape[0]):
        if v[n] < lo[first + n] or v[n] > hi[first + n]:
            return False
    return True


@numba.njit(cache=True, nogil=True)
def _ccd_ball(q, j, offsets, end_offset, axes, starts, lo, hi, t, positions, parents, halvings):
    """One CCD step on a joint with three channels."""
    first = starts[j]
    a = positions[-1] - positions[j]
    b = t - positions[j]
    na, nb = np.sqrt(_dot(a, a)), np.sqrt(_dot(b, b))
    if na < 1e-12 or nb < 1e-12:
        return
    cross = _cross(a, b)
    ncross = np.sqrt(_dot(cross, cross))
    angle = np.arccos(min(1.0, max(-1.0, _dot(a, b) / (na * nb))))
    if ncross < 1e-15 or angle < 1e-12:
        return
    u = cross / ncross
    parent = parents[j]
    local = _local(q, axes, first, first + 3)
    current = q[first : first + 3].copy()
    candidate = current
    for _ in range(halvings + 1):
        turned = _mtm(parent, _mm(_rodrigues(u, angle), _mm(parent, local)))
        candidate = _to_euler_near(turned, axes, first, current)
        if _inside(candidate, lo, hi, first):
            q[first : first + 3] = candidate
            return
        angle *= 0.5
    _keep_clamped(q, first, 3, candidate, offsets, end_offset, axes, starts, lo, hi, t, positions, parents)


@numba.njit(cache=True, nogil=True)
def _ccd_hinge(q, j, offsets, end_offset, axes, starts, lo, hi, t, positions, parents, halvings):
    """CCD on a joint with one or two channels: each channel about its own current axis."""
    first, last = starts[j], starts[j + 1]
    for c in range(last - 1, first - 1, -1):
        frame = _mm(parents[j], _local(q, axes, first, c))
        u = frame[:, axes[c]].copy()
        a = positions[-1] - positions[j]
        b = t - positions[j]
        a = a - _dot(a, u) * u
        b = b - _dot(b, u) * u
        if _dot(a, a) < 1e-24 or _dot(b, b) < 1e-24:
            continue
        step = np.degrees(np.arctan2(_dot(u, _cross(a, b)), _dot(a, b)))
        one = np.empty(1)
        accepted = False
        for _ in range(halvings + 1):
            one[0] = q[c] + step
            if _inside(one, lo, hi, c):
                q[c] = one[0]
                accepted = True
                break
            step *= 0.5
        if not accepted:
            one[0] = q[c] + step * 2.0 ** halvings
            _keep_clamped(q, c, 1, one, offsets, end_offset, axes, starts, lo, hi, t, positions, parents)
        _forward(q, offsets, end_offset, axes, starts, positions, parents)


@numba.njit(cache=True, nogil=True)
def _keep_clamped(q, first, count, candidate, offsets, end_offset, axes, starts, lo, hi, t, positions, parents):
    before = _distance(positions[-1], t)
    saved = q[first : first + count].copy()
    for n in range(count):
        q[first + n] = min(hi[first + n], max(lo[first + n], candidate[n]))
    _forward(q, offsets, end_offset, axes, starts, positions, parents)
    if _distance(positions[-1], t) >= before:
        q[first : first + count] = saved
        _forward(q, offsets, end_offset, axes, starts, positions, parents)


@numba.njit(cache=True, nogil=True)
def _ccd_sweep(q, offsets, end_offset, axes, starts, lo, hi, t, positions, parents, halvings):
    for j in range(offsets.shape[0] - 1, -1, -1):
        if starts[j + 1] - starts[j] == 3:
            _ccd_ball(q, j, offsets, end_offset, axes, starts, lo, hi, t, positions, parents, halvings)
        elif starts[j + 1] > starts[j]:
            _ccd_hinge(q, j, offsets, end_offset, axes, starts, lo, hi, t, positions, parents, halvings)
        _forward(q, offsets, end_offset, axes, starts, positions, parents)


@numba.njit(cache=True, nogil=True)
def _jacobian(q, axes, starts, positions, parents):
    """d(end effector)/d(channel) in units per degree, ``(3, dof)``."""
    dof = q.shape[0]
    jac = np.empty((3, dof))
    frame = np.empty((3, 3))
    end = positions.shape[0] - 1
    per_degree = np.pi / 180.0
    for j in range(starts.shape[0] - 1):
        # Each channel turns about its axis as seen after the joint's channels before it.
        frame[:, :] = parents[j]
        l0 = positions[end, 0] - positions[j, 0]
        l1 = positions[end, 1] - positions[j, 1]
        l2 = positions[end, 2] - positions[j, 2]
        for c in range(starts[j], starts[j + 1]):
            u0, u1, u2 = frame[0, axes[c]], frame[1, axes[c]], frame[2, axes[c]]
            jac[0, c] = (u1 * l2 - u2 * l1) * per_degree
            jac[1, c] = (u2 * l0 - u0 * l2) * per_degree
            jac[2, c] = (u0 * l1 - u1 * l0) * per_degree
            _turn(frame, axes[c], np.radians(q[c]))
    return jac


@numba.njit(cache=True, nogil=True)
def _solve3(m, v):
    """``m⁻¹ v`` for a symmetric positive definite 3×3 ``m`` (cofactors)."""
    c00 = m[1, 1] * m[2, 2] - m[1, 2] * m[2, 1]
    c01 = m[1, 2] * m[2, 0] - m[1, 0] * m[2, 2]
    c02 = m[1, 0] * m[2, 1] - m[1, 1] * m[2, 0]
    det = m[0, 0] * c00 + m[0, 1] * c01 + m[0, 2] * c02
    inv = np.empty((3, 3))
    inv[0, 0] = c00
    inv[1, 0] = c01
    inv[2, 0] = c02
    inv[0, 1] = m[0, 2] * m[2, 1] - m[0, 1] * m[2, 2]
    inv[1, 1] = m[0, 0] * m[2, 2] - m[0, 2] * m[2, 0]
    inv[2, 1] = m[0, 1] * m[2, 0] - m[0, 0] * m[2, 1]
    inv[0, 2] = m[0, 1] * m[1, 2] - m[0, 2] * m[1, 1]
    inv[1, 2] = m[0, 2] * m[1, 0] - m[0, 0] * m[1, 2]
    inv[2, 2] = m[0, 0] * m[1, 1] - m[0, 1] * m[1, 0]
    return _mv(inv, v) / det


@numba.njit(cache=True, nogil=True)
def _polish(q, offsets, end_offset, axes, starts, lo, hi, t, positions, parents, damping):
    """One projected damped-least-squares step; returns the new damping, or -1 when nothing helps."""
    dof = q.shape[0]
    before = _distance(positions[-1], t)
    residual = t - positions[-1]
    jac = _jacobian(q, axes, starts, positions, parents)
    for c in range(dof):
        gradient = jac[0, c] * residual[0] + jac[1, c] * residual[1] + jac[2, c] * residual[2]
        if (q[c] <= lo[c] + 1e-9 and gradient < 0) or (q[c] >= hi[c] - 1e-9 and gradient > 0):  # pinned
            jac[:, c] = 0.0
    # J Jᵀ (3×3) by hand: a BLAS call costs more than these sums.
    normal = np.empty((3, 3))
    for a in range(3):
        for b in range(3):
            v = 0.0
            for c in range(dof):
                v += jac[a, c] * jac[b, c]
            normal[a, b] = v
    scale = max((normal[0, 0] + normal[1, 1] + normal[2, 2]) / 3.0, 1e-300)
    saved = q.copy()
    damped = np.empty((3, 3))
    step = np.empty(dof)
    lam = damping
    for _ in range(12):
        damped[:, :] = normal
        for a in range(3):
            damped[a, a] += lam * scale
        y = _solve3(damped, residual)
        biggest = 0.0
        for c in range(dof):
            step[c] = jac[0, c] * y[0] + jac[1, c] * y[1] + jac[2, c] * y[2]
            biggest = max(biggest, abs(step[c]))
        shrink = 30.0 / biggest if biggest > 30.0 else 1.0
        for c in range(dof):
            q[c] = min(hi[c], max(lo[c], saved[c] + shrink * step[c]))
        _forward(q, offsets, end_offset, axes, starts, positions, parents)
        if _distance(positions[-1], t) < before:
            return max(lam / 3.0, 1e-9)
        lam *= 10.0
    q[:] = saved
    _forward(q, offsets, end_offset, axes, starts, positions, parents)
    return -1.0


@numba.njit(cache=True, nogil=True)
def _refine(offsets, end_offset, axes, starts, lo, hi, q, t, tolerance, max_iterations, halvings, polish, positions):
    parents = np.empty((offsets.shape[0], 3, 3))
    _forward(q, offsets, end_offset, axes, starts, positions, parents)
    error = _distance(positions[-1], t)
    polishing = False
    damping = 1e-3
    iterations = 0
    while error > tolerance and iterations < max_iterations:
        iterations += 1
        if polishing:
            damping = _polish(q, offsets, end_offset, axes, starts, lo, hi, t, positions, parents, damping)
            new_error = _distance(positions[-1], t)
            if damping < 0:
                break
        else:
            _ccd_sweep(q, offsets, end_offset, axes, starts, lo, hi, t, positions, parents, halvings)
            new_error = _distance(positions[-1], t)
            polishing = polish and error - new_error < STALL_GAIN * error
        error = new_error
    return _distance(positions[-1], t), iterations


@numba.njit(cache=True, nogil=True)
def _refine_posed(offsets, end_offset, axes, starts, lo, hi, q, t, tolerance, max_iterations, positions, quaternions,
                  orientation):
    for c in range(q.shape[0]):
        q[c] = min(hi[c], max(lo[c], q[c]))
    error, iterations = _refine(offsets, end_offset, axes, starts, lo, hi, q, t, tolerance, max_iterations, HALVINGS,
                                True, positions)
    scratch = np.empty_like(positions)
    frame = np.empty((3, 3))
    _forward_axes(q, offsets, end_offset, axes, starts, scratch, np.empty((q.shape[0], 3)), frame)
    quaternions[:, :] = _quaternions(q, axes, starts)
    orientation[:] = _frame_quaternion(frame)
    return error, iterations


def joint_quaternions(kin: Kinematics, dofs: np.ndarray) -> np.ndarray:
    """Local rotation of each joint as a unit quaternion ``(w, x, y, z)``, ``w >= 0``: ``(n_joints, 4)``."""
    return _quaternions(np.asarray(dofs, dtype=np.float64), kin.channel_axis, kin.joint_start)


@numba.njit(cache=True, nogil=True)
def _quaternions(q, axes, starts):
    n = starts.shape[0] - 1
    out = np.zeros((n, 4))
    for j in range(n):
        w, x, y, z = 1.0, 0.0, 0.0, 0.0
        for c in range(starts[j], starts[j + 1]):
            half = np.radians(q[c]) * 0.5
            cw, s = np.cos(half), np.sin(half)
            e = np.zeros(3)
            e[axes[c]] = s
            # Hamilton product (w, x, y, z) * (cw, e)
            w, x, y, z = (
                w * cw - x * e[0] - y * e[1] - z * e[2],
                w * e[0] + x * cw + y * e[2] - z * e[1],
                w * e[1] - x * e[2] + y * cw + z * e[0],
                w * e[2] + x * e[1] - y * e[0] + z * cw,
            )
        if w < 0:
            w, x, y, z = -w, -x, -y, -z
        out[j, 0], out[j, 1], out[j, 2], out[j, 3] = w, x, y, z
    return out


# --- damped least squares with an orientation goal ---------------------------------------------
#
# :func:`refine_dls` is the second refinement of this module. Where CCD turns one joint at a time
# (distal joints first, so it bends the ankle or wrist most), damped least squares moves every
# DOF at once by the smallest step that reduces the error, so a posture that starts natural stays
# close to where it started. It takes an optional orientation goal for the end-effector frame
# (the last chain joint's limb-space rotation).
#
# Each iteration solves ``(JᵀJ + λ·d·I) Δq = Jᵀe`` over the DOFs that are free (a DOF at a bound
# of the table whose step would push it outward is held), clips the step into the table and
# keeps it only if the error fell; otherwise λ grows tenfold and the step is tried again
# (Levenberg-Marquardt). ``e`` stacks the position error in units of the limb length; with
# an orientation goal, the rotation vector from the end-effector frame to the goal (radians)
# times ``√weight``; with a hint, the arc by which the first inner joint (knee, elbow) must swing
# about the first joint → target axis to lie toward the hint, weighted lower still. Position has
# priority: when it cannot be met together with the rest inside the table, a second phase
# polishes the position alone from the compromise, so the answer reaches the target and the
# orientation is as close as the table then allows.

ORIENTATION_TOLERANCE_DEG = 0.05
ORIENTATION_SCALE = 0.5  # 1 rad of orientation error weighs as much as half a limb length
HINT_SCALE = 1.0  # the hint's arc, in limb lengths, weighs as the position error (the
#                  second phase still puts position first)
HINT_DISTANCE_WEIGHT = 1.0  # the knee's distance to the hint, relative to the hint's distance
MAX_STEP_DEG = 30.0
_ORIENTATION_TOLERANCE = float(np.radians(ORIENTATION_TOLERANCE_DEG))
_EYE = np.eye(3)
_ZERO3 = np.zeros(3)


def refine_dls(
    kin: Kinematics,
    start: np.ndarray,
    target: np.ndarray,
    tolerance: float,
    max_iterations: int,
    scale: float,
    orientation: np.ndarray | None = None,
    orientation_weight: float = 1.0,
    hint: np.ndarray | None = None,
    hint_weight: float = 1.0,
) -> RefineResult:
    """Refine ``start`` (inside the table) onto ``target`` and, if given, the end-effector
    orientation ``orientation`` (a 3×3 limb-space rotation matrix), swinging the first inner
    joint toward ``hint`` where that costs neither; see the notes above.

    ``scale`` is the limb length (position errors are measured in it).
    """
    q = np.array(start, dtype=np.float64)  # a copy: refined in place
    t = target if type(target) is np.ndarray and target.dtype == np.float64 else np.asarray(target, dtype=np.float64)
    goal = _EYE if orientation is None else np.ascontiguousarray(orientation, dtype=np.float64)
    weight = 0.0 if orientation is None else (ORIENTATION_SCALE * float(orientation_weight)) ** 2
    pole = _ZERO3 if hint is None else np.ascontiguousarray(hint, dtype=np.float64)
    pull = 0.0 if hint is None else (HINT_SCALE * float(hint_weight)) ** 2
    positions = np.empty((kin.offsets.shape[0] + 1, 3))
    frame = np.empty((3, 3))
    error, iterations = _refine_dls(
        kin.offsets, kin.end_offset, kin.channel_axis, kin.joint_start, kin.lo, kin.hi, q, t, goal,
        weight, pole, pull, float(tolerance), _ORIENTATION_TOLERANCE, int(max_iterations), float(scale),
        positions, frame,
    )
    return RefineResult(q, positions, error, iterations, frame)


def end_frames(kin: Kinematics, dofs: np.ndarray) -> np.ndarray:
    """The end-effector frame (last chain joint's limb-space rotation) ``(3, 3)`` of a posture."""
    q = np.asarray(dofs, dtype=np.float64)
    positions = np.empty((kin.offsets.shape[0] + 1, 3))
    axes_out = np.empty((q.shape[0], 3))
    frame = np.empty((3, 3))
    _forward_axes(q, kin.offsets, kin.end_offset, kin.channel_axis, kin.joint_start, positions, axes_out, frame)
    return frame


@numba.njit(cache=True, nogil=True)
def _forward_axes(q, offsets, end_offset, axes, starts, positions, u, end_frame):
    """Positions, each channel's limb-space rotation axis ``u[c]`` and the last joint's frame.

    ``end_frame`` is the running frame on the way down the chain, so this allocates nothing:
    it runs several times per damped-least-squares iteration."""
    n = offsets.shape[0]
    frame = end_frame
    frame[:, :] = 0.0
    frame[0, 0] = frame[1, 1] = frame[2, 2] = 1.0
    for j in range(n):
        if j == 0:
            positions[0, :] = 0.0
        else:
            for i in range(3):
                positions[j, i] = positions[j - 1, i] + (frame[i, 0] * offsets[j, 0] + frame[i, 1] * offsets[j, 1]
                                                         + frame[i, 2] * offsets[j, 2])
        for c in range(starts[j], starts[j + 1]):
            # The channel turns about its axis as seen after the channels before it.
            u[c, 0] = frame[0, axes[c]]
            u[c, 1] = frame[1, axes[c]]
            u[c, 2] = frame[2, axes[c]]
            _turn(frame, axes[c], np.radians(q[c]))
    for i in range(3):
        positions[n, i] = positions[n - 1, i] + (frame[i, 0] * end_offset[0] + frame[i, 1] * end_offset[1]
                                                 + frame[i, 2] * end_offset[2])


@numba.njit(cache=True, nogil=True)
def rotation_vector(m):
    """The rotation vector (axis × angle, radians) of a 3×3 rotation matrix."""
    c = min(1.0, max(-1.0, (m[0, 0] + m[1, 1] + m[2, 2] - 1.0) * 0.5))
    angle = np.arccos(c)
    v = np.empty(3)
    v[0] = m[2, 1] - m[1, 2]
    v[1] = m[0, 2] - m[2, 0]
    v[2] = m[1, 0] - m[0, 1]
    if angle < 1e-7:
        return 0.5 * v
    if np.pi - angle > 1e-4:
        return v * (angle / (2.0 * np.sin(angle)))
    # Near half a turn the skew part vanishes: the axis is the dominant column of (m + I) / 2.
    k = 0
    for i in range(1, 3):
        if m[i, i] > m[k, k]:
            k = i
    axis = np.empty(3)
    for i in range(3):
        axis[i] = 0.5 * (m[i, k] + (1.0 if i == k else 0.0))
    axis /= np.sqrt(max(axis[k], 1e-300))
    if _dot(axis, v) < 0:
        axis = -axis
    return axis * angle


@numba.njit(cache=True, nogil=True)
def _residual(positions, frame, t, goal, root_weight, hint, hint_root_weight, scale, e, tangent):
    """Stacked error: position (limb lengths), weighted orientation (radians), then the weighted
    hint error: the arc (limb lengths) by which the first inner joint must swing about the
    first joint → target axis to lie in the half-plane toward the hint. ``tangent`` receives
    the direction of that swing."""
    n = positions.shape[0] - 1
    for i in range(3):
        e[i] = (t[i] - positions[n, i]) / scale
    e[3:] = 0.0
    tangent[:] = 0.0
    if root_weight > 0.0:
        r = rotation_vector(_mm(goal, frame.T))
        for i in range(3):
            e[3 + i] = root_weight * r[i]
    if hint_root_weight > 0.0 and n >= 2:
        axis_norm = np.sqrt(_dot(t, t))
        if axis_norm > 1e-12:
            a = t / axis_norm
            k = positions[1] - _dot(positions[1], a) * a
            h = hint - _dot(hint, a) * a
            k_norm, h_norm = np.sqrt(_dot(k, k)), np.sqrt(_dot(h, h))
            if k_norm > 1e-12 and h_norm > 1e-12:
                swing = np.arctan2(_dot(a, _cross(k, h)), _dot(k, h))
                direction = _cross(a, k) / k_norm
                tangent[:] = direction
                e[6] = hint_root_weight * swing * k_norm / scale
        # and toward the hint itself, relative to its distance: strong for a hint where the knee
        # can be, fading for a pole far out (as in the solver's cost)
        reach = max(np.sqrt(_dot(hint, hint)), 1e-300)
        for i in range(3):
            e[7 + i] = hint_root_weight * HINT_DISTANCE_WEIGHT * (hint[i] - positions[1, i]) / reach
    return _dot(e, e)


@numba.njit(cache=True, nogil=True)
def _dls_phase(offsets, end_offset, axes, starts, lo, hi, q, t, goal, weight, hint, hint_weight, tolerance,
               orient_tolerance, max_iterations, scale, positions, u, frame, joint_of, work):
    """Levenberg-Marquardt iterations until position and orientation are met or no step helps;
    returns the count. The hint only shapes the steps: it is a preference, not a goal.

    Each step is ``(JᵀJ + μI)⁻¹ Jᵀe`` over the DOFs free to move, computed as its equal
    ``Jᵀ (JJᵀ + μI)⁻¹ e``: the system is as small as the error (3 rows for a position, 6 with
    an orientation, 10 with a hint) rather than as the DOFs (9 to 12). ``work`` is the
    :func:`_dls_work` scratch space, so an iteration allocates nothing."""
    dof = q.shape[0]
    n = offsets.shape[0]
    rows = 10 if hint_weight > 0.0 else (6 if weight > 0.0 else 3)
    jac, gram, system, e, e_new, tangent, tangent_new, trial, gradient, step, y, jw, metric = work
    root_weight = np.sqrt(weight)
    hint_root_weight = np.sqrt(hint_weight)
    tangent[:] = 0.0
    tangent_new[:] = 0.0
    _forward_axes(q, offsets, end_offset, axes, starts, positions, u, frame)
    cost = _residual(positions, frame, t, goal, root_weight, hint, hint_root_weight, scale, e, tangent)
    reach = max(np.sqrt(_dot(hint, hint)), 1e-300)
    lam = 1e-3
    per_degree = np.pi / 180.0
    iterations = 0
    stall, slow = metric[1], 0
    while iterations < max_iterations:
        position_error = np.sqrt(_dot(e[:3], e[:3])) * scale
        met = position_error <= tolerance
        if met and weight > 0.0:
            met = np.sqrt(_dot(e[3:6], e[3:6])) / root_weight <= orient_tolerance
        if met and hint_weight > 0.0 and iterations > 0:
            met = abs(e[6]) < 1e-3  # a few more steps toward the hint while they help
        if met:
            break
        iterations += 1
        trace = 0.0
        for c in range(dof):
            pj = joint_of[c]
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
                trace += jac[r, c] * jac[r, c]
            gradient[c] = g
            if (q[c] <= lo[c] + 1e-9 and g < 0) or (q[c] >= hi[c] - 1e-9 and g > 0):
                for r in range(rows):  # a DOF pressed against its bound does not move
                    jac[r, c] = 0.0
        weighted = jac  # W = I: steps of least squared channel change
        if metric[0] > 0.0:  # steps of least joint rotation: J W Jᵀ, and the step W Jᵀ y
            _metric_columns(jac, jw, u, starts, q, lo, hi, gradient, rows, metric[0])
            weighted = jw
            trace = 0.0
            for c in range(dof):
                for r in range(rows):
                    trace += jw[r, c] * jac[r, c]
        # J W Jᵀ over the free DOFs, by hand: for these sizes a BLAS call costs more than the sums.
        for a in range(rows):
            for b in range(a, rows):
                v = 0.0
                for c in range(dof):
                    v += weighted[a, c] * jac[b, c]
                gram[a, b] = v
                gram[b, a] = v
        damping = max(trace / dof, 1e-300)
        improved = False
        for _ in range(12):
            for a in range(rows):
                for b in range(rows):
                    system[a, b] = gram[a, b]
                system[a, a] += lam * damping
                y[a] = e[a]
            _cholesky_solve_into(system, y, rows)
            biggest = 0.0
            for c in range(dof):
                v = 0.0
                for r in range(rows):
                    v += weighted[r, c] * y[r]
                step[c] = v
                biggest = max(biggest, abs(v))
            shrink = MAX_STEP_DEG / biggest if biggest > MAX_STEP_DEG else 1.0
            for c in range(dof):
                trial[c] = min(hi[c], max(lo[c], q[c] + shrink * step[c]))
            _forward_axes(trial, offsets, end_offset, axes, starts, positions, u, frame)
            new_cost = _residual(positions, frame, t, goal, root_weight, hint, hint_root_weight, scale, e_new,
                                 tangent_new)
            if new_cost < cost:
                gain = cost - new_cost
                q[:] = trial
                e[:] = e_new
                tangent[:] = tangent_new
                cost = new_cost
                lam = max(lam / 3.0, 1e-9)
                improved = gain > 1e-14 * max(cost, 1e-300) or gain > 1e-24
                # The stall rule (when asked): steps that each gain less than a share ``stall``
                # of the cost, three in a row, end the search: the target is out of reach and
                # the steps only slide the limb along the postures nearest it.
                slow = slow + 1 if stall > 0.0 and gain < stall * (cost + gain) else 0
                if slow >= 3:
                    improved = False
                break
            lam *= 10.0
        if not improved:
            break
    _forward_axes(q, offsets, end_offset, axes, starts, positions, u, frame)
    return iterations


@numba.njit(cache=True, nogil=True)
def _dls_work(dof, metric, stall):
    """Scratch arrays of :func:`_dls_phase` for a limb of ``dof`` DOFs (``metric``: see
    :func:`_metric_columns`, 0 for steps of least squared channel change; ``stall``: the stall
    rule's share, 0 for none), the two settings last."""
    return (np.zeros((10, dof)), np.zeros((10, 10)), np.zeros((10, 10)), np.zeros(10), np.zeros(10), np.zeros(3),
            np.zeros(3), np.zeros(dof), np.zeros(dof), np.zeros(dof), np.zeros(10), np.zeros((10, dof)),
            np.array([metric, stall]))


@numba.njit(cache=True, nogil=True)
def _metric_columns(jac, jw, u, starts, q, lo, hi, gradient, rows, eps):
    """``jw ← J W``, W block-diagonal: per joint the inverse of ``EᵀE + eps·I``, E the
    limb-space axes of its free channels (``u``). The damped step ``W Jᵀ (J W Jᵀ + μI)⁻¹ e``
    then changes each joint by the least actual rotation (``‖E Δq‖``, what the eye sees)
    rather than the least sum of squared Euler channels: two channels whose axes nearly align
    would otherwise each be paid for, and a turn of two channels that cancel be counted large.
    ``eps`` keeps W bounded where the axes align exactly (gimbal lock). A channel held on its
    bound is left out of its joint's block. A block (a BVH joint's one to three rotations) is
    inverted in closed form, in scalars: this runs every iteration."""
    for j in range(starts.shape[0] - 1):
        a0, k = starts[j], starts[j + 1] - starts[j]
        if k == 0:
            continue
        if k > 3:  # not a BVH joint's rotations: the Euclidean metric
            for c in range(a0, a0 + k):
                for r in range(rows):
                    jw[r, c] = jac[r, c]
            continue
        # The block padded to 3×3 with identity (absent or held channels), as scalars.
        f0 = not _pressed(q, lo, hi, gradient, a0)
        f1 = k > 1 and not _pressed(q, lo, hi, gradient, a0 + 1)
        f2 = k > 2 and not _pressed(q, lo, hi, gradient, a0 + 2)
        c1, c2 = min(a0 + 1, a0 + k - 1), min(a0 + 2, a0 + k - 1)
        m00 = 1.0 + eps if f0 else 1.0
        m11 = 1.0 + eps if f1 else 1.0
        m22 = 1.0 + eps if f2 else 1.0
        m01 = _axis_dot(u, a0, c1) if f0 and f1 else 0.0
        m02 = _axis_dot(u, a0, c2) if f0 and f2 else 0.0
        m12 = _axis_dot(u, c1, c2) if f1 and f2 else 0.0
        i00, i01, i02 = m11 * m22 - m12 * m12, m02 * m12 - m01 * m22, m01 * m12 - m02 * m11
        i11, i12, i22 = m00 * m22 - m02 * m02, m01 * m02 - m00 * m12, m00 * m11 - m01 * m01
        det = m00 * i00 + m01 * i01 + m02 * i02
        for r in range(rows):
            j0 = jac[r, a0]
            j1 = jac[r, c1] if k > 1 else 0.0
            j2 = jac[r, c2] if k > 2 else 0.0
            jw[r, a0] = (j0 * i00 + j1 * i01 + j2 * i02) / det
            if k > 1:
                jw[r, c1] = (j0 * i01 + j1 * i11 + j2 * i12) / det
            if k > 2:
                jw[r, c2] = (j0 * i02 + j1 * i12 + j2 * i22) / det


@numba.njit(cache=True, nogil=True)
def _axis_dot(u, a, b):
    return u[a, 0] * u[b, 0] + u[a, 1] * u[b, 1] + u[a, 2] * u[b, 2]


@numba.njit(cache=True, nogil=True)
def _pressed(q, lo, hi, gradient, c):
    """Whether DOF ``c`` sits on a bound and the step would push it further out."""
    return (q[c] <= lo[c] + 1e-9 and gradient[c] < 0) or (q[c] >= hi[c] - 1e-9 and gradient[c] > 0)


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
def _refine_dls(offsets, end_offset, axes, starts, lo, hi, q, t, goal, weight, hint, hint_weight, tolerance,
                orient_tolerance, max_iterations, scale, positions, frame):
    return _refine_dls_in(offsets, end_offset, axes, starts, lo, hi, q, t, goal, weight, hint, hint_weight,
                          tolerance, orient_tolerance, max_iterations, scale, positions, frame,
                          _dls_scratch(starts, q.shape[0]))


@numba.njit(cache=True, nogil=True)
def _dls_scratch(starts, dof, metric=0.0, stall=0.0):
    """What :func:`_refine_dls_in` works in: each DOF's joint, the channel axes and the
    :func:`_dls_work` arrays (a caller refining several times per call allocates them once)."""
    joint_of = np.empty(dof, dtype=np.int64)
    for j in range(starts.shape[0] - 1):
        for c in range(starts[j], starts[j + 1]):
            joint_of[c] = j
    return joint_of, np.empty((dof, 3)), _dls_work(dof, metric, stall)


@numba.njit(cache=True, nogil=True)
def _refine_dls_in(offsets, end_offset, axes, starts, lo, hi, q, t, goal, weight, hint, hint_weight, tolerance,
                   orient_tolerance, max_iterations, scale, positions, frame, scratch):
    n = offsets.shape[0]
    joint_of, u, work = scratch
    iterations = _dls_phase(offsets, end_offset, axes, starts, lo, hi, q, t, goal, weight, hint, hint_weight,
                            tolerance, orient_tolerance, max_iterations, scale, positions, u, frame, joint_of, work)
    if (weight > 0.0 or hint_weight > 0.0) and _distance(positions[n], t) > tolerance and iterations < max_iterations:
        # Position wins: from the compromise, reach the target and let orientation and hint give.
        iterations += _dls_phase(offsets, end_offset, axes, starts, lo, hi, q, t, goal, 0.0, hint, 0.0, tolerance,
                                 orient_tolerance, max_iterations - iterations, scale, positions, u, frame,
                                 joint_of, work)
    return _distance(positions[n], t), iterations


def frame_quaternion(m: np.ndarray) -> np.ndarray:
    """Unit quaternion ``(w, x, y, z)``, ``w >= 0``, of one 3×3 rotation matrix."""
    return _frame_quaternion(np.ascontiguousarray(m, dtype=np.float64))


@numba.njit(cache=True, nogil=True)
def _frame_quaternion(m):
    # Shepperd's method: divide by the largest of the four candidate denominators.
    out = np.empty(4)
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0.0:
        s = 2.0 * np.sqrt(tr + 1.0)
        out[0] = 0.25 * s
        out[1] = (m[2, 1] - m[1, 2]) / s
        out[2] = (m[0, 2] - m[2, 0]) / s
        out[3] = (m[1, 0] - m[0, 1]) / s
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * np.sqrt(max(1.0 + m[0, 0] - m[1, 1] - m[2, 2], 1e-300))
        out[0] = (m[2, 1] - m[1, 2]) / s
        out[1] = 0.25 * s
        out[2] = (m[0, 1] + m[1, 0]) / s
        out[3] = (m[0, 2] + m[2, 0]) / s
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * np.sqrt(max(1.0 + m[1, 1] - m[0, 0] - m[2, 2], 1e-300))
        out[0] = (m[0, 2] - m[2, 0]) / s
        out[1] = (m[0, 1] + m[1, 0]) / s
        out[2] = 0.25 * s
        out[3] = (m[1, 2] + m[2, 1]) / s
    else:
        s = 2.0 * np.sqrt(max(1.0 + m[2, 2] - m[0, 0] - m[1, 1], 1e-300))
        out[0] = (m[1, 0] - m[0, 1]) / s
        out[1] = (m[0, 2] + m[2, 0]) / s
        out[2] = (m[1, 2] + m[2, 1]) / s
        out[3] = 0.25 * s
    if out[0] < 0.0:
        out *= -1.0
    return out / np.sqrt(_dot(out[1:], out[1:]) + out[0] * out[0])


def quaternion_frame(q: np.ndarray) -> np.ndarray:
    """The 3×3 rotation matrix of a unit quaternion ``(w, x, y, z)``."""
    w, x, y, z = (float(v) for v in q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])
