"""A limb flattened for the compiled kernels: forward kinematics on posture coordinates.

:class:`Kinematics` holds the limb's bones, its posture layout (:mod:`.posture`) and its joint
regions (:mod:`.limits`) as plain arrays; :attr:`Kinematics.arrays` is the one tuple every
kernel of :mod:`.refine` and :mod:`.tracking` takes first. The small 3×3 helpers live here too:
the matrices are tiny, and a BLAS call costs more than their arithmetic.
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from functools import cached_property

import numba
import numpy as np

from .limits import JointLimits
from .posture import BALL, PostureSpace, joint_matrix, joint_quaternion, qmul, qnormalise


@dataclass(frozen=True, eq=False)
class Kinematics:
    offsets: np.ndarray  # (n_joints, 3) each joint's position in its parent joint's frame
    end_offset: np.ndarray  # (3,)
    space: PostureSpace
    limits: JointLimits

    @classmethod
    def of(cls, limb, space: PostureSpace, limits: JointLimits) -> "Kinematics":
        return cls(np.ascontiguousarray(limb.offsets, dtype=np.float64),
                   np.ascontiguousarray(limb.end_offset, dtype=np.float64), space, limits)

    def unlimited(self) -> "Kinematics":
        """The same limb with no joint limits."""
        return replace(self, limits=JointLimits.free(self.space))

    @cached_property
    def arrays(self) -> tuple:
        """``(offsets, end_offset, kinds, coord_start, channel_start, channel_axis, column_start,
        region_kinds, region_start, region_data)``. ``column_start`` gives each joint's first
        column of a Jacobian: three per ball (turns about the limb-space axes), one per hinge
        channel."""
        space, limits = self.space, self.limits
        columns = np.cumsum([0] + [3 if k == BALL else int(space.channel_start[j + 1] - space.channel_start[j])
                                   for j, k in enumerate(space.kinds)]).astype(np.int64)
        return (self.offsets, self.end_offset, *space.layout, columns, *limits.arrays)


# Copies by explicit loops: a slice assignment (``a[:] = b``) makes numba compile its shape-mismatch
# error path, seconds of compilation per kernel that holds one; a loop compiles in milliseconds.

@numba.njit(cache=True, nogil=True)
def set1(dst, src):
    for i in range(dst.shape[0]):
        dst[i] = src[i]


@numba.njit(cache=True, nogil=True)
def set2(dst, src):
    for i in range(dst.shape[0]):
        for j in range(dst.shape[1]):
            dst[i, j] = src[i, j]


@numba.njit(cache=True, nogil=True)
def set3(dst, src):
    for i in range(dst.shape[0]):
        for j in range(dst.shape[1]):
            for k in range(dst.shape[2]):
                dst[i, j, k] = src[i, j, k]


@numba.njit(cache=True, nogil=True)
def fill1(dst, value):
    for i in range(dst.shape[0]):
        dst[i] = value


@numba.njit(cache=True, nogil=True)
def mm(a, b, out):
    """``out ← a @ b`` for 3×3 (``out`` must not be ``a`` or ``b``)."""
    for i in range(3):
        for j in range(3):
            out[i, j] = a[i, 0] * b[0, j] + a[i, 1] * b[1, j] + a[i, 2] * b[2, j]


@numba.njit(cache=True, nogil=True)
def dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


@numba.njit(cache=True, nogil=True)
def cross(a, b):
    out = np.empty(3)
    out[0] = a[1] * b[2] - a[2] * b[1]
    out[1] = a[2] * b[0] - a[0] * b[2]
    out[2] = a[0] * b[1] - a[1] * b[0]
    return out


@numba.njit(cache=True, nogil=True)
def distance(a, b):
    return np.sqrt((a[0] - b[0]) ** 2 + (a[1] - b[1]) ** 2 + (a[2] - b[2]) ** 2)


@numba.njit(cache=True, nogil=True)
def forward(kin, q, positions, parents, end_frame):
    """Limb-space positions of posture ``q`` into ``positions`` (joints, then the end effector),
    each joint's parent frame into ``parents[j]`` and the last joint's frame into ``end_frame``.
    Allocates one 3×3 scratch matrix: it runs several times per refinement iteration."""
    offsets, end_offset, kinds, cstart, chstart, axes = kin[0], kin[1], kin[2], kin[3], kin[4], kin[5]
    n = offsets.shape[0]
    local = np.empty((3, 3))
    for i in range(3):
        for k in range(3):
            end_frame[i, k] = 1.0 if i == k else 0.0
    for j in range(n):
        for i in range(3):
            for k in range(3):
                parents[j, i, k] = end_frame[i, k]
        if j == 0:
            positions[0, 0] = positions[0, 1] = positions[0, 2] = 0.0
        else:
            for i in range(3):
                positions[j, i] = positions[j - 1, i] + (end_frame[i, 0] * offsets[j, 0] + end_frame[i, 1]
                                                         * offsets[j, 1] + end_frame[i, 2] * offsets[j, 2])
        joint_matrix(q, j, kinds, cstart, chstart, axes, local)
        mm(parents[j], local, end_frame)
    for i in range(3):
        positions[n, i] = positions[n - 1, i] + (end_frame[i, 0] * end_offset[0] + end_frame[i, 1] * end_offset[1]
                                                 + end_frame[i, 2] * end_offset[2])


@numba.njit(cache=True, nogil=True)
def turn_joint(kin, q, j, parent, wx, wy, wz):
    """Turn ball joint ``j`` of ``q`` by the limb-space rotation vector ``w`` (radians), applied
    after the joint's own rotation as seen from its parent frame ``parent``: the local rotation
    becomes ``exp(parentᵀ w) ⊗ local``."""
    a = kin[3][j]
    # the rotation vector in the parent's frame
    px = parent[0, 0] * wx + parent[1, 0] * wy + parent[2, 0] * wz
    py = parent[0, 1] * wx + parent[1, 1] * wy + parent[2, 1] * wz
    pz = parent[0, 2] * wx + parent[1, 2] * wy + parent[2, 2] * wz
    angle = np.sqrt(px * px + py * py + pz * pz)
    if angle < 1e-300:
        return
    s = np.sin(0.5 * angle) / angle
    w, x, y, z = qmul(np.cos(0.5 * angle), s * px, s * py, s * pz, q[a], q[a + 1], q[a + 2], q[a + 3])
    q[a], q[a + 1], q[a + 2], q[a + 3] = qnormalise(w, x, y, z)


@numba.njit(cache=True, nogil=True)
def joint_quaternions_into(kin, q, out):
    """Each joint's local rotation as ``w, x, y, z`` (``w >= 0``) into ``out`` (n_joints, 4)."""
    kinds, cstart, chstart, axes = kin[2], kin[3], kin[4], kin[5]
    for j in range(kinds.shape[0]):
        out[j, 0], out[j, 1], out[j, 2], out[j, 3] = joint_quaternion(q, j, kinds, cstart, chstart, axes)


def forward_positions(kin: Kinematics, coords: np.ndarray) -> np.ndarray:
    """Limb-space positions ``(n_joints + 1, 3)`` of one posture."""
    n = kin.offsets.shape[0]
    positions = np.empty((n + 1, 3))
    forward(kin.arrays, np.ascontiguousarray(coords, dtype=np.float64), positions, np.empty((n, 3, 3)),
            np.empty((3, 3)))
    return positions


def end_frame(kin: Kinematics, coords: np.ndarray) -> np.ndarray:
    """The end-effector frame (the last chain joint's limb-space rotation) ``(3, 3)``."""
    n = kin.offsets.shape[0]
    frame = np.empty((3, 3))
    forward(kin.arrays, np.ascontiguousarray(coords, dtype=np.float64), np.empty((n + 1, 3)),
            np.empty((n, 3, 3)), frame)
    return frame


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
    return out / np.sqrt(out[0] * out[0] + out[1] * out[1] + out[2] * out[2] + out[3] * out[3])


def quaternion_frame(q: np.ndarray) -> np.ndarray:
    """The 3×3 rotation matrix of a unit quaternion ``(w, x, y, z)``."""
    w, x, y, z = (float(v) for v in q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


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
    if dot(axis, v) < 0:
        axis = -axis
    return axis * angle
