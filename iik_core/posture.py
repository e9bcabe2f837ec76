"""The posture space: a limb's posture is one rotation per chain joint.

A BVH file encodes a joint's rotation as Euler channel values, and one rotation has endless
encodings: the other Tait-Bryan branch ``(a, b, c) -> (a + 180, 180 - b, c + 180)``, any whole
turn on any channel, another Euler order. Libraries mix them between capture sessions and
exporters. So channel values are turned into rotations once, on the way in, and back only on
the way out; everything in between (the posture map, the joint limits, the nearest-posture
search, tracking's blend and rate caps, the refinement steps) computes on rotations.

Conventions (the rest of the package relies on them):

* **Joints.** A joint with three rotation channels is a **ball**: its posture is a unit
  quaternion ``(w, x, y, z)`` with ``w >= 0`` (the sign that does not matter is fixed). A joint
  with one or two rotation channels is a **hinge**: its posture is its channel angle(s), in
  degrees, each wrapped into ``[-180, 180)``. A joint without rotation channels has none.
* **Coordinates.** A posture is the joints' coordinates one after the other (4 per ball, one per
  hinge channel): :attr:`PostureSpace.size` numbers. Only this module reads them as numbers;
  every other module goes through its functions.
* **Channels** compose as in BVH (see :mod:`.rotations`): ``R = R_a1(θ1) R_a2(θ2) R_a3(θ3)``.
* **Distance** between two postures: per joint the rotation angle between them (degrees; for a
  hinge, its wrapped channel differences), combined as ``sqrt(Σ θ_j²)``: each joint counts by the
  angle it turns, whatever its channels say. The map radius ``R`` is in these degrees.
* **Representatives.** Channels out are the encoding of each joint's rotation nearest a
  reference in channel values (both branches, any number of turns): the caller's previous
  answer when tracking, else the model's reference posture, the mean training rotation of each
  joint in its principal branch (middle angle in [-90°, 90°]). So an answer's channels never jump
  by a turn or switch branch along a track, and any encoding is accepted as input.

Kernels are compiled with numba and take the layout arrays of :class:`PostureSpace`
(:attr:`~PostureSpace.layout`): the hot paths (tracking, refinement) call them per frame.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numba
import numpy as np

from .rotations import AXIS_INDEX, axes_of

BALL, HINGE = 0, 1
_DEG = 180.0 / np.pi
_RAD = np.pi / 180.0


@dataclass(frozen=True, eq=False)
class PostureSpace:
    """The coordinates of one limb's postures and their channel encoding."""

    kinds: np.ndarray  # (n_joints,) BALL or HINGE
    coord_start: np.ndarray  # (n_joints + 1,) first coordinate of each joint
    channel_start: np.ndarray  # (n_joints + 1,) first channel (DOF) of each joint
    channel_axis: np.ndarray  # (dof,) 0, 1, 2 for X, Y, Z
    reference: np.ndarray  # (dof,) channel values answers are given nearest to, by default

    @classmethod
    def of(cls, channels: tuple[tuple[str, ...], ...], reference: np.ndarray | None = None) -> "PostureSpace":
        """The space of a chain whose joints have these rotation channels (file order)."""
        kinds, coords, starts, axes = [], [0], [0], []
        for joint in channels:
            ball = len(joint) == 3
            kinds.append(BALL if ball else HINGE)
            coords.append(coords[-1] + (4 if ball else len(joint)))
            starts.append(starts[-1] + len(joint))
            axes += [AXIS_INDEX[a] for a in axes_of(joint)]
        dof = starts[-1]
        ref = np.zeros(dof) if reference is None else np.asarray(reference, dtype=np.float64)
        if ref.shape != (dof,):
            raise ValueError(f"a reference posture needs {dof} channel values, got {ref.size}")
        return cls(np.array(kinds, dtype=np.int64), np.array(coords, dtype=np.int64),
                   np.array(starts, dtype=np.int64), np.array(axes, dtype=np.int64), np.ascontiguousarray(ref))

    def with_reference(self, reference: np.ndarray) -> "PostureSpace":
        return PostureSpace(self.kinds, self.coord_start, self.channel_start, self.channel_axis,
                            np.ascontiguousarray(reference, dtype=np.float64))

    # --- shape ---------------------------------------------------------------------------
    @property
    def n_joints(self) -> int:
        return int(self.kinds.shape[0])

    @property
    def size(self) -> int:
        """Coordinates per posture."""
        return int(self.coord_start[-1])

    @property
    def dof(self) -> int:
        return int(self.channel_start[-1])

    @cached_property
    def layout(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``(kinds, coord_start, channel_start, channel_axis)``: what the kernels take."""
        return (self.kinds, self.coord_start, self.channel_start, self.channel_axis)

    def kind_name(self, joint: int) -> str:
        return "ball" if self.kinds[joint] == BALL else "hinge"

    # --- channels <-> rotations ----------------------------------------------------------
    def from_channels(self, dofs: np.ndarray) -> np.ndarray:
        """Channel values ``(..., dof)`` in any encoding → coordinates ``(..., size)``."""
        dofs = np.asarray(dofs, dtype=np.float64)
        flat = np.ascontiguousarray(dofs.reshape(-1, self.dof))
        out = np.empty((flat.shape[0], self.size))
        _from_channels_batch(flat, *self.layout, out)
        return out.reshape(dofs.shape[:-1] + (self.size,))

    def to_channels(self, coords: np.ndarray, near: np.ndarray | None = None) -> np.ndarray:
        """Coordinates ``(..., size)`` → channel values ``(..., dof)``: per joint the encoding
        nearest ``near`` (channel values, broadcast against the batch; default the reference)."""
        coords = np.asarray(coords, dtype=np.float64)
        flat = np.ascontiguousarray(coords.reshape(-1, self.size))
        ref = self.reference if near is None else np.asarray(near, dtype=np.float64)
        refs = np.ascontiguousarray(np.broadcast_to(ref, coords.shape[:-1] + (self.dof,)).reshape(-1, self.dof))
        out = np.empty((flat.shape[0], self.dof))
        _to_channels_batch(flat, refs, *self.layout, out)
        return out.reshape(coords.shape[:-1] + (self.dof,))

    def continuous(self, coords: np.ndarray) -> np.ndarray:
        """Channel values of consecutive postures ``(frames, size)``, each frame's encoding the
        one nearest the previous frame's (the first nearest the reference): no turn or branch
        jump between frames, as a track answers."""
        coords = np.ascontiguousarray(coords, dtype=np.float64).reshape(-1, self.size)
        out = np.empty((coords.shape[0], self.dof))
        _continuous(coords, self.reference, *self.layout, out)
        return out

    def canonical(self, coords: np.ndarray) -> np.ndarray:
        """The same postures with each ball's quaternion of unit norm and ``w >= 0``, each hinge
        angle in [-180, 180)."""
        coords = np.array(coords, dtype=np.float64)
        flat = coords.reshape(-1, self.size)
        for row in flat:
            _canonical(row, *self.layout)
        return coords

    # --- geometry ------------------------------------------------------------------------
    def joint_angles(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """``(..., n_joints)``: each joint's rotation angle from ``a`` to ``b`` (degrees)."""
        a, b = np.broadcast_arrays(np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64))
        shape = a.shape[:-1]
        fa = np.ascontiguousarray(a.reshape(-1, self.size))
        fb = np.ascontiguousarray(b.reshape(-1, self.size))
        out = np.empty((fa.shape[0], self.n_joints))
        _joint_angles_batch(fa, fb, *self.layout, out)
        return out.reshape(shape + (self.n_joints,))

    def rotation_changes(self, dofs: np.ndarray) -> np.ndarray:
        """``(frames - 1, n_joints)``: each joint's rotation angle between consecutive frames of
        channel values ``dofs`` (degrees; any encoding: the angle is the rotation's)."""
        coords = self.from_channels(dofs)
        return self.joint_angles(coords[:-1], coords[1:])

    def distance(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """The posture distance (degrees, see the module notes)."""
        return np.sqrt(np.sum(self.joint_angles(a, b) ** 2, axis=-1))

    def local_rotations(self, coords: np.ndarray) -> np.ndarray:
        """``(..., size)`` → ``(..., n_joints, 3, 3)`` local joint rotation matrices."""
        coords = np.asarray(coords, dtype=np.float64)
        flat = np.ascontiguousarray(coords.reshape(-1, self.size))
        out = np.empty((flat.shape[0], self.n_joints, 3, 3))
        _matrices_batch(flat, *self.layout, out)
        return out.reshape(coords.shape[:-1] + (self.n_joints, 3, 3))

    def quaternions(self, coords: np.ndarray) -> np.ndarray:
        """``(..., size)`` → ``(..., n_joints, 4)`` local rotations as ``w, x, y, z``, ``w >= 0``."""
        coords = np.asarray(coords, dtype=np.float64)
        flat = np.ascontiguousarray(coords.reshape(-1, self.size))
        out = np.empty((flat.shape[0], self.n_joints, 4))
        _quaternions_batch(flat, *self.layout, out)
        return out.reshape(coords.shape[:-1] + (self.n_joints, 4))

    def mean(self, coords: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
        """A weighted mean posture of ``coords`` ``(k, size)``: per ball the normalised sum of its
        quaternions in the first one's hemisphere, per hinge the circular mean about the first
        (the blend tracking uses; exact for postures close together)."""
        coords = np.ascontiguousarray(coords, dtype=np.float64).reshape(-1, self.size)
        w = np.ones(coords.shape[0]) if weights is None else np.ascontiguousarray(weights, dtype=np.float64)
        out = np.empty(self.size)
        blend(coords, np.arange(coords.shape[0]), w, *self.layout[:2], out)
        return out

    def tangent(self, coords: np.ndarray) -> np.ndarray:
        """A flat chart of postures for pictures and for methods that need vectors (a classic
        SOM): per ball the rotation vector from the reference rotation (degrees, 3 numbers),
        per hinge the wrapped angle from the reference. Distances in it are the posture
        distance near the reference, and stretch away from it."""
        from scipy.spatial.transform import Rotation

        coords = np.asarray(coords, dtype=np.float64).reshape(-1, self.size)
        reference = self.from_channels(self.reference)
        out = []
        for j in range(self.n_joints):
            a, b = self.coord_start[j], self.coord_start[j + 1]
            if self.kinds[j] == BALL:
                ref = Rotation.from_quat(reference[a:b], scalar_first=True)
                out.append(np.degrees((ref.inv() * Rotation.from_quat(coords[:, a:b], scalar_first=True)).as_rotvec()))
            else:
                out.append((coords[:, a:b] - reference[a:b] + 180.0) % 360.0 - 180.0)
        return np.hstack(out) if out else np.zeros((len(coords), 0))

    def from_tangent(self, vectors: np.ndarray) -> np.ndarray:
        """The postures of :meth:`tangent` vectors."""
        from scipy.spatial.transform import Rotation

        vectors = np.asarray(vectors, dtype=np.float64)
        reference = self.from_channels(self.reference)
        out = np.empty((vectors.shape[0], self.size))
        at = 0
        for j in range(self.n_joints):
            a, b = self.coord_start[j], self.coord_start[j + 1]
            if self.kinds[j] == BALL:
                ref = Rotation.from_quat(reference[a:b], scalar_first=True)
                out[:, a:b] = (ref * Rotation.from_rotvec(np.radians(vectors[:, at:at + 3]))).as_quat(scalar_first=True)
                at += 3
            else:
                out[:, a:b] = reference[a:b] + vectors[:, at:at + b - a]
                at += b - a
        return self.canonical(out)

    def reference_of(self, coords: np.ndarray) -> np.ndarray:
        """The reference posture of data ``coords`` ``(frames, size)`` as channel values: per
        ball the rotation nearest all of them (the principal eigenvector of ``Σ q qᵀ``, whatever
        each quaternion's sign), per hinge the circular mean; each in the principal branch."""
        coords = np.asarray(coords, dtype=np.float64).reshape(-1, self.size)
        mean = np.empty(self.size)
        for j in range(self.n_joints):
            a, b = self.coord_start[j], self.coord_start[j + 1]
            block = coords[:, a:b]
            if self.kinds[j] == BALL:
                _, vectors = np.linalg.eigh(block.T @ block)
                q = vectors[:, -1]
                mean[a:b] = q if q[0] >= 0 else -q
            else:
                angles = np.radians(block)
                mean[a:b] = np.degrees(np.arctan2(np.sin(angles).mean(axis=0), np.cos(angles).mean(axis=0)))
        principal = np.empty(self.dof)
        _principal(mean, *self.layout, principal)
        return principal


# --- compiled kernels ------------------------------------------------------------------------
#
# Quaternions are handled as four scalars: small tuples stay in registers, where 4-arrays would
# be allocated per call.


@numba.njit(cache=True, nogil=True)
def qmul(aw, ax, ay, az, bw, bx, by, bz):
    """Hamilton product ``a ⊗ b`` (the rotation ``b`` first, then ``a``)."""
    return (aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw)


@numba.njit(cache=True, nogil=True)
def qnormalise(w, x, y, z):
    """Unit norm and ``w >= 0``; the identity for a zero quaternion."""
    n = np.sqrt(w * w + x * x + y * y + z * z)
    if n < 1e-300:
        return 1.0, 0.0, 0.0, 0.0
    if w < 0.0:
        n = -n
    return w / n, x / n, y / n, z / n


@numba.njit(cache=True, nogil=True)
def qangle(aw, ax, ay, az, bw, bx, by, bz):
    """Rotation angle (radians, in [0, π]) between two unit quaternions, exact for small angles."""
    # conj(a) ⊗ b
    w = aw * bw + ax * bx + ay * by + az * bz
    x = aw * bx - ax * bw - ay * bz + az * by
    y = aw * by + ax * bz - ay * bw - az * bx
    z = aw * bz - ax * by + ay * bx - az * bw
    return 2.0 * np.arctan2(np.sqrt(x * x + y * y + z * z), abs(w))


@numba.njit(cache=True, nogil=True)
def qaxis_angle(ux, uy, uz, angle):
    """The quaternion of a turn by ``angle`` radians about the unit axis ``u``."""
    s = np.sin(0.5 * angle)
    return np.cos(0.5 * angle), s * ux, s * uy, s * uz


@numba.njit(cache=True, nogil=True)
def qmatrix(w, x, y, z, m):
    """The rotation matrix of a unit quaternion into the 3×3 ``m``."""
    m[0, 0] = 1.0 - 2.0 * (y * y + z * z)
    m[0, 1] = 2.0 * (x * y - w * z)
    m[0, 2] = 2.0 * (x * z + w * y)
    m[1, 0] = 2.0 * (x * y + w * z)
    m[1, 1] = 1.0 - 2.0 * (x * x + z * z)
    m[1, 2] = 2.0 * (y * z - w * x)
    m[2, 0] = 2.0 * (x * z - w * y)
    m[2, 1] = 2.0 * (y * z + w * x)
    m[2, 2] = 1.0 - 2.0 * (x * x + y * y)


@numba.njit(cache=True, nogil=True)
def wrap180(a):
    """An angle (degrees) wrapped into [-180, 180)."""
    return a - 360.0 * np.floor((a + 180.0) / 360.0)


@numba.njit(cache=True, nogil=True)
def _axis_quaternion(axis, angle_deg):
    half = 0.5 * angle_deg * _RAD
    s = np.sin(half)
    if axis == 0:
        return np.cos(half), s, 0.0, 0.0
    if axis == 1:
        return np.cos(half), 0.0, s, 0.0
    return np.cos(half), 0.0, 0.0, s


@numba.njit(cache=True, nogil=True)
def channels_quaternion(dofs, first, last, axes):
    """A joint's channels ``dofs[first:last]`` as one quaternion (any count of channels)."""
    w, x, y, z = 1.0, 0.0, 0.0, 0.0
    for c in range(first, last):
        bw, bx, by, bz = _axis_quaternion(axes[c], dofs[c])
        w, x, y, z = qmul(w, x, y, z, bw, bx, by, bz)
    return qnormalise(w, x, y, z)


@numba.njit(cache=True, nogil=True)
def from_channels(dofs, kinds, cstart, chstart, axes, out):
    """One posture's channel values (any encoding) → its coordinates ``out``."""
    for j in range(kinds.shape[0]):
        a, first, last = cstart[j], chstart[j], chstart[j + 1]
        if kinds[j] == BALL:
            out[a], out[a + 1], out[a + 2], out[a + 3] = channels_quaternion(dofs, first, last, axes)
        else:
            for c in range(first, last):
                out[a + c - first] = wrap180(dofs[c])


@numba.njit(cache=True, nogil=True)
def _tait_bryan_near(w, x, y, z, i, j, k, r0, r1, r2):
    """The Tait-Bryan angles (degrees, axes ``i j k`` distinct) of a unit quaternion: the
    encoding nearest ``(r0, r1, r2)`` over both branches and whole turns."""
    s = 1.0 if (j - i) % 3 == 1 else -1.0
    m = np.empty((3, 3))
    qmatrix(w, x, y, z, m)
    b = np.arcsin(min(1.0, max(-1.0, s * m[i, k]))) * _DEG
    a = np.arctan2(-s * m[j, k], m[k, k]) * _DEG
    c = np.arctan2(-s * m[i, j], m[i, i]) * _DEG
    a1 = a + 360.0 * np.round((r0 - a) / 360.0)
    b1 = b + 360.0 * np.round((r1 - b) / 360.0)
    c1 = c + 360.0 * np.round((r2 - c) / 360.0)
    a2, b2, c2 = a + 180.0, 180.0 - b, c + 180.0
    a2 += 360.0 * np.round((r0 - a2) / 360.0)
    b2 += 360.0 * np.round((r1 - b2) / 360.0)
    c2 += 360.0 * np.round((r2 - c2) / 360.0)
    one = (a1 - r0) ** 2 + (b1 - r1) ** 2 + (c1 - r2) ** 2
    two = (a2 - r0) ** 2 + (b2 - r1) ** 2 + (c2 - r2) ** 2
    if two < one:
        return a2, b2, c2
    return a1, b1, c1


@numba.njit(cache=True, nogil=True)
def to_channels(coords, near, kinds, cstart, chstart, axes, out):
    """One posture's coordinates → channel values ``out``, per joint the encoding nearest the
    channel values ``near``."""
    for j in range(kinds.shape[0]):
        a, first = cstart[j], chstart[j]
        if kinds[j] == BALL:
            out[first], out[first + 1], out[first + 2] = _tait_bryan_near(
                coords[a], coords[a + 1], coords[a + 2], coords[a + 3], axes[first], axes[first + 1],
                axes[first + 2], near[first], near[first + 1], near[first + 2])
        else:
            for c in range(first, chstart[j + 1]):
                v = coords[a + c - first]
                out[c] = v + 360.0 * np.round((near[c] - v) / 360.0)


@numba.njit(cache=True, nogil=True)
def _principal(coords, kinds, cstart, chstart, axes, out):
    """Channel values in the principal branch: middle Tait-Bryan angle in [-90, 90], the others
    and every hinge angle in [-180, 180)."""
    for j in range(kinds.shape[0]):
        a, first = cstart[j], chstart[j]
        if kinds[j] == BALL:
            i, jj, k = axes[first], axes[first + 1], axes[first + 2]
            s = 1.0 if (jj - i) % 3 == 1 else -1.0
            m = np.empty((3, 3))
            qmatrix(coords[a], coords[a + 1], coords[a + 2], coords[a + 3], m)
            out[first + 1] = np.arcsin(min(1.0, max(-1.0, s * m[i, k]))) * _DEG
            out[first] = wrap180(np.arctan2(-s * m[jj, k], m[k, k]) * _DEG)
            out[first + 2] = wrap180(np.arctan2(-s * m[i, jj], m[i, i]) * _DEG)
        else:
            for c in range(first, chstart[j + 1]):
                out[c] = wrap180(coords[a + c - first])


@numba.njit(cache=True, nogil=True)
def joint_angle(p, q, j, kinds, cstart):
    """Joint ``j``'s rotation angle between postures ``p`` and ``q`` (degrees)."""
    a, b = cstart[j], cstart[j + 1]
    if kinds[j] == BALL:
        return qangle(p[a], p[a + 1], p[a + 2], p[a + 3], q[a], q[a + 1], q[a + 2], q[a + 3]) * _DEG
    acc = 0.0
    for c in range(a, b):
        d = wrap180(q[c] - p[c])
        acc += d * d
    return np.sqrt(acc)


@numba.njit(cache=True, nogil=True)
def distance2(p, q, kinds, cstart):
    """The squared posture distance (degrees²)."""
    acc = 0.0
    for j in range(kinds.shape[0]):
        t = joint_angle(p, q, j, kinds, cstart)
        acc += t * t
    return acc


@numba.njit(cache=True, nogil=True, inline="always")  # in the scan loops: a call per row costs more than the row
def within(p, q, kinds, cstart, r2):
    """Whether the squared posture distance from ``p`` to ``q`` is at most ``r2`` (degrees²).
    A ball's angle θ lies between ``2 sin(θ/2)`` and ``2 tan(θ/2)``, both free of arctangents
    and within 0.5 % of θ below 10°: the exact angles are only needed between the bounds."""
    low = 0.0
    high = 0.0
    for j in range(kinds.shape[0]):
        a, b = cstart[j], cstart[j + 1]
        if kinds[j] == BALL:
            dot = abs(p[a] * q[a] + p[a + 1] * q[a + 1] + p[a + 2] * q[a + 2] + p[a + 3] * q[a + 3])
            sine2 = max(0.0, 1.0 - dot * dot)
            low += 4.0 * sine2 * _DEG * _DEG
            high += 4.0 * sine2 / max(dot * dot, 1e-300) * _DEG * _DEG
        else:
            for c in range(a, b):
                d = wrap180(q[c] - p[c])
                low += d * d
                high += d * d
        if low > r2:
            return False
    if high <= r2:
        return True
    return distance2(p, q, kinds, cstart) <= r2


@numba.njit(cache=True, nogil=True, inline="always")  # in the scan loops: a call per row costs more than the row
def lower2_row(p, rows, i, kinds, cstart):
    """A lower bound of the squared posture distance from ``p`` to row ``i`` of ``rows``, free of
    arctangents: ``2 sin(θ/2)`` for a ball's angle θ (within 0.5 % of θ below 10°), a hinge's
    exact angle."""
    low = 0.0
    for j in range(kinds.shape[0]):
        a, b = cstart[j], cstart[j + 1]
        if kinds[j] == BALL:
            dot = p[a] * rows[i, a] + p[a + 1] * rows[i, a + 1] + p[a + 2] * rows[i, a + 2] + p[a + 3] * rows[i, a + 3]
            low += 4.0 * max(0.0, 1.0 - dot * dot) * _DEG * _DEG
        else:
            for c in range(a, b):
                d = wrap180(rows[i, c] - p[c])
                low += d * d
    return low


@numba.njit(cache=True, nogil=True)
def nearest_row(p, rows, n, kinds, cstart, d2):
    """The row of ``rows[:n]`` nearest posture ``p`` and its squared distance: ``(index, d²)``.
    Every row's :func:`lower2_row` first (rows read in place: a view per row costs its reference
    counting, about 80 ns against the bound's 10), then the exact distance only where a bound is
    below the best exact one so far, starting from the least bound's: few rows need it. ``d2[i]``
    is left holding row ``i``'s bound, or its exact distance where that was computed."""
    nearest = 0
    for i in range(n):
        d2[i] = lower2_row(p, rows, i, kinds, cstart)
        if d2[i] < d2[nearest]:
            nearest = i
    best = distance2(p, rows[nearest], kinds, cstart)
    d2[nearest] = best
    for i in range(n):
        if d2[i] < best and i != nearest:
            d2[i] = distance2(p, rows[i], kinds, cstart)
            if d2[i] < best:
                best = d2[i]
                nearest = i
    return nearest, best


@numba.njit(cache=True, nogil=True)
def toward(p, q, t, kinds, cstart, out):
    """``out`` ← the posture a share ``t`` of the way from ``p`` to ``q``, joint by joint along
    the shortest rotation (``out`` may be ``p``)."""
    for j in range(kinds.shape[0]):
        a, b = cstart[j], cstart[j + 1]
        if kinds[j] == BALL:
            _slerp(p, q, a, t, out)
        else:
            for c in range(a, b):
                out[c] = wrap180(p[c] + t * wrap180(q[c] - p[c]))


@numba.njit(cache=True, nogil=True)
def _slerp(p, q, a, t, out):
    pw, px, py, pz = p[a], p[a + 1], p[a + 2], p[a + 3]
    qw, qx, qy, qz = q[a], q[a + 1], q[a + 2], q[a + 3]
    dot = pw * qw + px * qx + py * qy + pz * qz
    if dot < 0.0:
        qw, qx, qy, qz, dot = -qw, -qx, -qy, -qz, -dot
    if dot > 0.9995:  # nearly equal: the normalised straight line is exact enough
        w, x, y, z = qnormalise(pw + t * (qw - pw), px + t * (qx - px), py + t * (qy - py), pz + t * (qz - pz))
    else:
        half = np.arccos(min(1.0, dot))
        s = np.sin(half)
        u, v = np.sin((1.0 - t) * half) / s, np.sin(t * half) / s
        w, x, y, z = qnormalise(u * pw + v * qw, u * px + v * qx, u * py + v * qy, u * pz + v * qz)
    out[a], out[a + 1], out[a + 2], out[a + 3] = w, x, y, z


@numba.njit(cache=True, nogil=True)
def step_toward(p, q, share, caps, scale, kinds, cstart, out):
    """``out`` ← each joint turned from ``p`` a share ``share`` of its way to ``q``, but by no more
    than ``caps[j] × scale`` degrees (tracking's rate-limited step; ``out`` may be ``p``)."""
    for j in range(kinds.shape[0]):
        angle = joint_angle(p, q, j, kinds, cstart)
        if angle <= 1e-12:
            for c in range(cstart[j], cstart[j + 1]):
                out[c] = p[c]
            continue
        t = min(share, caps[j] * scale / angle)
        a, b = cstart[j], cstart[j + 1]
        if kinds[j] == BALL:
            _slerp(p, q, a, t, out)
        else:
            for c in range(a, b):
                out[c] = wrap180(p[c] + t * wrap180(q[c] - p[c]))


@numba.njit(cache=True, nogil=True)
def blend(coords, rows, weights, kinds, cstart, out):
    """``out`` ← the weighted mean of the postures ``coords[rows]`` (see
    :meth:`PostureSpace.mean`); the first row's posture when the weights sum to zero."""
    total = 0.0
    for r in range(rows.shape[0]):
        total += weights[r]
    first = rows[0]
    for j in range(kinds.shape[0]):
        a, b = cstart[j], cstart[j + 1]
        if total <= 0.0:
            for c in range(a, b):
                out[c] = coords[first, c]
            continue
        if kinds[j] == BALL:
            w = x = y = z = 0.0
            for r in range(rows.shape[0]):
                i = rows[r]
                sign = 1.0
                if coords[i, a] * coords[first, a] + coords[i, a + 1] * coords[first, a + 1] \
                        + coords[i, a + 2] * coords[first, a + 2] + coords[i, a + 3] * coords[first, a + 3] < 0.0:
                    sign = -1.0
                k = sign * weights[r]
                w += k * coords[i, a]
                x += k * coords[i, a + 1]
                y += k * coords[i, a + 2]
                z += k * coords[i, a + 3]
            out[a], out[a + 1], out[a + 2], out[a + 3] = qnormalise(w, x, y, z)
        else:
            for c in range(a, b):
                acc = 0.0
                for r in range(rows.shape[0]):
                    acc += weights[r] * wrap180(coords[rows[r], c] - coords[first, c])
                out[c] = wrap180(coords[first, c] + acc / total)


@numba.njit(cache=True, nogil=True)
def joint_matrix(coords, j, kinds, cstart, chstart, axes, m):
    """Joint ``j``'s local rotation matrix into ``m``."""
    a = cstart[j]
    if kinds[j] == BALL:
        qmatrix(coords[a], coords[a + 1], coords[a + 2], coords[a + 3], m)
        return
    w, x, y, z = 1.0, 0.0, 0.0, 0.0
    for c in range(chstart[j], chstart[j + 1]):
        bw, bx, by, bz = _axis_quaternion(axes[c], coords[a + c - chstart[j]])
        w, x, y, z = qmul(w, x, y, z, bw, bx, by, bz)
    qmatrix(w, x, y, z, m)


@numba.njit(cache=True, nogil=True)
def joint_quaternion(coords, j, kinds, cstart, chstart, axes):
    """Joint ``j``'s local rotation as a quaternion, ``w >= 0``."""
    a = cstart[j]
    if kinds[j] == BALL:
        return qnormalise(coords[a], coords[a + 1], coords[a + 2], coords[a + 3])
    w, x, y, z = 1.0, 0.0, 0.0, 0.0
    for c in range(chstart[j], chstart[j + 1]):
        bw, bx, by, bz = _axis_quaternion(axes[c], coords[a + c - chstart[j]])
        w, x, y, z = qmul(w, x, y, z, bw, bx, by, bz)
    return qnormalise(w, x, y, z)


@numba.njit(cache=True, nogil=True)
def _canonical(row, kinds, cstart, chstart, axes):
    for j in range(kinds.shape[0]):
        a, b = cstart[j], cstart[j + 1]
        if kinds[j] == BALL:
            row[a], row[a + 1], row[a + 2], row[a + 3] = qnormalise(row[a], row[a + 1], row[a + 2], row[a + 3])
        else:
            for c in range(a, b):
                row[c] = wrap180(row[c])


# Batch loops over the single-posture kernels (one compiled call per batch, not per row).

@numba.njit(cache=True, nogil=True)
def _from_channels_batch(dofs, kinds, cstart, chstart, axes, out):
    for r in range(dofs.shape[0]):
        from_channels(dofs[r], kinds, cstart, chstart, axes, out[r])


@numba.njit(cache=True, nogil=True)
def _to_channels_batch(coords, near, kinds, cstart, chstart, axes, out):
    for r in range(coords.shape[0]):
        to_channels(coords[r], near[r], kinds, cstart, chstart, axes, out[r])


@numba.njit(cache=True, nogil=True)
def _continuous(coords, reference, kinds, cstart, chstart, axes, out):
    for r in range(coords.shape[0]):
        to_channels(coords[r], reference if r == 0 else out[r - 1], kinds, cstart, chstart, axes, out[r])


@numba.njit(cache=True, nogil=True)
def _joint_angles_batch(a, b, kinds, cstart, chstart, axes, out):
    for r in range(a.shape[0]):
        for j in range(kinds.shape[0]):
            out[r, j] = joint_angle(a[r], b[r], j, kinds, cstart)


@numba.njit(cache=True, nogil=True)
def _matrices_batch(coords, kinds, cstart, chstart, axes, out):
    for r in range(coords.shape[0]):
        for j in range(kinds.shape[0]):
            joint_matrix(coords[r], j, kinds, cstart, chstart, axes, out[r, j])


@numba.njit(cache=True, nogil=True)
def _quaternions_batch(coords, kinds, cstart, chstart, axes, out):
    for r in range(coords.shape[0]):
        for j in range(kinds.shape[0]):
            out[r, j, 0], out[r, j, 1], out[r, j, 2], out[r, j, 3] = joint_quaternion(
                coords[r], j, kinds, cstart, chstart, axes)
