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

import numba
import numpy as np

from .limits import DofRanges
from .rotations import AXIS_INDEX, nearest_euler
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


def prepare_start(kin: Kinematics, limb: Limb, dofs: np.ndarray) -> np.ndarray:
    """A user's start posture in the branch nearest the table's middle, clipped into the table."""
    dofs = np.array(dofs, dtype=np.float64)
    middle = 0.5 * (kin.lo + kin.hi)
    for s in limb.dof_slices:
        dofs[s] = nearest_euler(dofs[s], middle[s])
    return np.clip(dofs, kin.lo, kin.hi)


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


@numba.njit(cache=True)
def _mm(a, b):
    """3×3 product without BLAS (the matrices are tiny; a library call costs more than the math)."""
    out = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            out[i, j] = a[i, 0] * b[0, j] + a[i, 1] * b[1, j] + a[i, 2] * b[2, j]
    return out


@numba.njit(cache=True)
def _mtm(a, b):
    """``a.T @ b`` for 3×3."""
    out = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            out[i, j] = a[0, i] * b[0, j] + a[1, i] * b[1, j] + a[2, i] * b[2, j]
    return out


@numba.njit(cache=True)
def _mv(a, v):
    out = np.empty(3)
    for i in range(3):
        out[i] = a[i, 0] * v[0] + a[i, 1] * v[1] + a[i, 2] * v[2]
    return out


@numba.njit(cache=True)
def _cross(a, b):
    out = np.empty(3)
    out[0] = a[1] * b[2] - a[2] * b[1]
    out[1] = a[2] * b[0] - a[0] * b[2]
    out[2] = a[0] * b[1] - a[1] * b[0]
    return out


@numba.njit(cache=True)
def _dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


@numba.njit(cache=True)
def _turn(m, axis, angle_rad):
    """``m @ R_axis(angle)`` in place: only two columns change."""
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    j, k = (axis + 1) % 3, (axis + 2) % 3
    for i in range(3):
        mj, mk = m[i, j], m[i, k]
        m[i, j] = c * mj + s * mk
        m[i, k] = -s * mj + c * mk


@numba.njit(cache=True)
def _identity():
    out = np.zeros((3, 3))
    out[0, 0] = 1.0
    out[1, 1] = 1.0
    out[2, 2] = 1.0
    return out


@numba.njit(cache=True)
def _local(q, axes, first, last):
    out = _identity()
    for c in range(first, last):
        _turn(out, axes[c], np.radians(q[c]))
    return out


@numba.njit(cache=True)
def _forward(q, offsets, end_offset, axes, starts, positions, parents):
    """Positions into ``positions``; ``parents[j]`` = global frame of joint j's parent."""
    n = offsets.shape[0]
    frame = _identity()
    for j in range(n):
        parents[j] = frame
        if j == 0:
            positions[0, :] = 0.0
        else:
            positions[j] = positions[j - 1] + _mv(frame, offsets[j])
        for c in range(starts[j], starts[j + 1]):
            _turn(frame, axes[c], np.radians(q[c]))
    positions[n] = positions[n - 1] + _mv(frame, end_offset)


@numba.njit(cache=True)
def _distance(a, b):
    return np.sqrt(np.sum((a - b) ** 2))


@numba.njit(cache=True)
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


@numba.njit(cache=True)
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


@numba.njit(cache=True)
def _inside(v, lo, hi, first):
    for n in range(v.shape[0]):
        if v[n] < lo[first + n] or v[n] > hi[first + n]:
            return False
    return True


@numba.njit(cache=True)
def _ccd_ball(q, j, offsets, end_offset, axes, starts, lo, hi, t, positions, parents, halvings):
    """One CCD step on a joint with three channels."""
    first = starts[j]
    a = positions[-1] - positions[j]
    b = t - positions[j]
    na, nb = np.sqrt(np.sum(a * a)), np.sqrt(np.sum(b * b))
    if na < 1e-12 or nb < 1e-12:
        return
    cross = _cross(a, b)
    ncross = np.sqrt(np.sum(cross * cross))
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


@numba.njit(cache=True)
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
        if np.sum(a * a) < 1e-24 or np.sum(b * b) < 1e-24:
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


@numba.njit(cache=True)
def _keep_clamped(q, first, count, candidate, offsets, end_offset, axes, starts, lo, hi, t, positions, parents):
    before = _distance(positions[-1], t)
    saved = q[first : first + count].copy()
    for n in range(count):
        q[first + n] = min(hi[first + n], max(lo[first + n], candidate[n]))
    _forward(q, offsets, end_offset, axes, starts, positions, parents)
    if _distance(positions[-1], t) >= before:
        q[first : first + count] = saved
        _forward(q, offsets, end_offset, axes, starts, positions, parents)


@numba.njit(cache=True)
def _ccd_sweep(q, offsets, end_offset, axes, starts, lo, hi, t, positions, parents, halvings):
    for j in range(offsets.shape[0] - 1, -1, -1):
        if starts[j + 1] - starts[j] == 3:
            _ccd_ball(q, j, offsets, end_offset, axes, starts, lo, hi, t, positions, parents, halvings)
        elif starts[j + 1] > starts[j]:
            _ccd_hinge(q, j, offsets, end_offset, axes, starts, lo, hi, t, positions, parents, halvings)
        _forward(q, offsets, end_offset, axes, starts, positions, parents)


@numba.njit(cache=True)
def _jacobian(q, axes, starts, positions, parents):
    """d(end effector)/d(channel) in units per degree, ``(3, dof)``."""
    dof = q.shape[0]
    jac = np.zeros((3, dof))
    for j in range(starts.shape[0] - 1):
        for c in range(starts[j], starts[j + 1]):
            frame = _mm(parents[j], _local(q, axes, starts[j], c))
            u = frame[:, axes[c]].copy()
            jac[:, c] = _cross(u, positions[-1] - positions[j]) * (np.pi / 180.0)
    return jac


@numba.njit(cache=True)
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


@numba.njit(cache=True)
def _polish(q, offsets, end_offset, axes, starts, lo, hi, t, positions, parents, damping):
    """One projected damped-least-squares step; returns the new damping, or -1 when nothing helps."""
    before = _distance(positions[-1], t)
    residual = t - positions[-1]
    jac = _jacobian(q, axes, starts, positions, parents)
    gradient = jac.T @ residual
    for c in range(q.shape[0]):
        pinned = (q[c] <= lo[c] + 1e-9 and gradient[c] < 0) or (q[c] >= hi[c] - 1e-9 and gradient[c] > 0)
        if pinned:
            jac[:, c] = 0.0
    normal = jac @ jac.T
    scale = max(np.trace(normal) / 3.0, 1e-300)
    saved = q.copy()
    lam = damping
    for _ in range(12):
        step = jac.T @ _solve3(normal + lam * scale * np.eye(3), residual)
        biggest = np.max(np.abs(step))
        if biggest > 30.0:
            step *= 30.0 / biggest
        for c in range(q.shape[0]):
            q[c] = min(hi[c], max(lo[c], saved[c] + step[c]))
        _forward(q, offsets, end_offset, axes, starts, positions, parents)
        if _distance(positions[-1], t) < before:
            return max(lam / 3.0, 1e-9)
        lam *= 10.0
    q[:] = saved
    _forward(q, offsets, end_offset, axes, starts, positions, parents)
    return -1.0


@numba.njit(cache=True)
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


def joint_quaternions(kin: Kinematics, dofs: np.ndarray) -> np.ndarray:
    """Local rotation of each joint as a unit quaternion ``(w, x, y, z)``, ``w >= 0``: ``(n_joints, 4)``."""
    return _quaternions(np.asarray(dofs, dtype=np.float64), kin.channel_axis, kin.joint_start)


@numba.njit(cache=True)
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
