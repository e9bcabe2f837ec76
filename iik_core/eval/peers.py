"""The peer methods ``iik eval`` compares IIK against: CCD (free and limited), FABRIK and ikpy.

Every peer starts from the rest posture (every channel zero) for every target, as a game
engine calling it without any prior posture would; none of them uses the posture map.

* **ccd_free**: the classic cyclic coordinate descent of :mod:`.refine` with no joint limits
  and no polishing step.
* **ccd_limited**: the paper's limited CCD (the same kernel, limited by the model's joint
  regions, no polishing step). Limited CCD needs a start inside the regions: the rest posture
  is projected into them first (a no-op where a region holds the rest posture).
* **fabrik**: Forward And Backward Reaching IK (Aristidou & Lasenby 2011), implemented here on
  the joint positions: bone lengths are kept, joint angles do not exist during the solve, so it
  cannot honour the DOF table or a hinge's single axis. Its positions are turned back into the
  limb's posture vector joint by joint, root first: each joint gets the *swing* rotation (the
  shortest rotation, no twist) that turns its rest bone onto the solved bone direction, in the
  frame its parent was given, decomposed in the joint's own channel order with
  :func:`~iik_core.rotations.matrix_to_euler`'s formulas. A joint with fewer than three channels
  (a hinge) cannot take an arbitrary swing; its channels get the angles that bring the bone
  closest to the solved direction (single-axis alignments repeated until they settle), so the
  posture a rig can show is what is scored (positions are recomputed from the DOFs by forward
  kinematics; for three-channel joints they equal FABRIK's own points).
* **ikpy**: the ``ikpy`` library (optional, in the ``report`` extra): a chain with one revolute
  link per rotation channel in channel order (the joint's OFFSET carried by its first link),
  a fixed last link to the end effector, no bounds, solved with ikpy's default optimiser.

Only :mod:`numpy`, :mod:`numba` and the core are imported here; ikpy is imported when a chain
is built.
"""
from __future__ import annotations

import dataclasses

import numba
import numpy as np

from ..kinematics import Kinematics
from ..refine import RefineResult, refine_ccd
from ..rotations import AXIS_INDEX
from ..skeleton import Limb


# --- CCD ----------------------------------------------------------------------------------------

def free_kinematics(kin: Kinematics) -> Kinematics:
    """The same limb with no joint limits."""
    return kin.unlimited()


def ccd(kin: Kinematics, target, tolerance: float, max_iterations: int) -> RefineResult:
    """Plain CCD (no polishing) from the rest posture (projected into ``kin``'s regions)."""
    start = kin.space.from_channels(np.zeros(kin.space.dof))
    return refine_ccd(kin, start, target, tolerance, max_iterations, polish=False)


# --- FABRIK -------------------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class FabrikResult:
    dofs: np.ndarray  # (dof,)
    points: np.ndarray  # (n_joints + 1, 3): FABRIK's own joint positions
    error: float  # FABRIK's end-effector distance to the target
    iterations: int


class Fabrik:
    """FABRIK for one limb, with the conversion of its positions back to channel angles."""

    def __init__(self, limb: Limb) -> None:
        self.limb = limb
        self.kin_offsets = np.ascontiguousarray(limb.offsets, dtype=np.float64)
        self.end_offset = np.ascontiguousarray(limb.end_offset, dtype=np.float64)
        self.bones = np.ascontiguousarray(np.vstack([limb.offsets[1:], limb.end_offset[None]]), dtype=np.float64)
        self.lengths = np.linalg.norm(self.bones, axis=1)
        self.rest_points = np.ascontiguousarray(limb.forward(np.zeros(limb.dof)), dtype=np.float64)
        self.axes = np.array([AXIS_INDEX[a] for a in "".join(limb.axes)], dtype=np.int64)
        self.starts = np.array([s.start for s in limb.dof_slices] + [limb.dof], dtype=np.int64)

    def solve(self, target, tolerance: float, max_iterations: int, start: np.ndarray | None = None) -> FabrikResult:
        """FABRIK toward ``target`` from the rest posture, or from the joint positions ``start``
        (a previous answer's ``points``: FABRIK warm-started along a stream)."""
        points = self.rest_points.copy() if start is None else np.array(start, dtype=np.float64)
        t = np.asarray(target, dtype=np.float64)
        error, iterations = _fabrik(points, self.lengths, t, float(tolerance), int(max_iterations))
        dofs = np.zeros(self.limb.dof)
        _points_to_dofs(points, self.bones, self.axes, self.starts, dofs)
        return FabrikResult(dofs, points, float(error), int(iterations))


@numba.njit(cache=True)
def _norm(v):
    return np.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])


@numba.njit(cache=True)
def _fabrik(points, lengths, target, tolerance, max_iterations):
    n = lengths.shape[0]
    root = points[0].copy()
    reach = 0.0
    for i in range(n):
        reach += lengths[i]
    if _norm(target - root) >= reach:
        # out of reach: the straight chain pointing at the target
        for i in range(n):
            d = _norm(target - points[i])
            lam = lengths[i] / max(d, 1e-300)
            points[i + 1] = (1.0 - lam) * points[i] + lam * target
        return _norm(points[n] - target), 1
    error = _norm(points[n] - target)
    iterations = 0
    while error > tolerance and iterations < max_iterations:
        iterations += 1
        points[n] = target  # backward: from the end effector to the root
        for i in range(n - 1, -1, -1):
            d = _norm(points[i + 1] - points[i])
            if d > 1e-300:
                lam = lengths[i] / d
                points[i] = (1.0 - lam) * points[i + 1] + lam * points[i]
        points[0] = root  # forward: from the root to the end effector
        for i in range(n):
            d = _norm(points[i + 1] - points[i])
            if d > 1e-300:
                lam = lengths[i] / d
                points[i + 1] = (1.0 - lam) * points[i] + lam * points[i + 1]
        error = _norm(points[n] - target)
    return error, iterations


@numba.njit(cache=True)
def _axis_rotation(axis, angle_rad):
    out = np.eye(3)
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    j, k = (axis + 1) % 3, (axis + 2) % 3
    out[j, j] = c
    out[k, k] = c
    out[j, k] = -s
    out[k, j] = s
    return out


@numba.njit(cache=True)
def _channels_matrix(q, axes, first, last):
    out = np.eye(3)
    for c in range(first, last):
        out = out @ _axis_rotation(axes[c], np.radians(q[c]))
    return out


@numba.njit(cache=True)
def _swing(u, v):
    """The shortest rotation taking unit vector ``u`` onto unit vector ``v``."""
    axis = np.cross(u, v)
    s = _norm(axis)
    c = min(1.0, max(-1.0, u[0] * v[0] + u[1] * v[1] + u[2] * v[2]))
    if s < 1e-12:
        if c > 0:
            return np.eye(3)
        # opposite: half a turn about any axis perpendicular to u
        other = np.array([1.0, 0.0, 0.0]) if abs(u[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        axis = np.cross(u, other)
        axis /= _norm(axis)
        return 2.0 * np.outer(axis, axis) - np.eye(3)
    k = axis / s
    angle = np.arctan2(s, c)
    kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + np.sin(angle) * kx + (1.0 - np.cos(angle)) * (kx @ kx)


@numba.njit(cache=True)
def _euler(m, i, j, k):
    """Tait-Bryan angles (degrees) of ``m`` for axes ``i j k`` (same formulas as rotations.matrix_to_euler)."""
    s = 1.0 if (j - i) % 3 == 1 else -1.0
    b = np.arcsin(min(1.0, max(-1.0, s * m[i, k])))
    a = np.arctan2(-s * m[j, k], m[k, k])
    c = np.arctan2(-s * m[i, j], m[i, i])
    return np.degrees(a), np.degrees(b), np.degrees(c)


@numba.njit(cache=True)
def _points_to_dofs(points, bones, axes, starts, dofs):
    """Channel angles whose forward kinematics put each bone along the solved bone direction."""
    n = bones.shape[0]
    frame = np.eye(3)
    for j in range(n):
        first, last = starts[j], starts[j + 1]
        direction = points[j + 1] - points[j]
        length = _norm(direction)
        rest = bones[j] / max(_norm(bones[j]), 1e-300)
        if length > 1e-12:
            v = frame.T @ (direction / length)  # wanted bone direction in the parent's frame
            if last - first == 3:
                a, b, c = _euler(_swing(rest, v), axes[first], axes[first + 1], axes[first + 2])
                dofs[first], dofs[first + 1], dofs[first + 2] = a, b, c
            elif last > first:
                for _ in range(20):
                    changed = 0.0
                    for ch in range(first, last):
                        before = _channels_matrix(dofs, axes, first, ch)
                        after = _channels_matrix(dofs, axes, ch + 1, last)
                        p = after @ rest
                        w = before.T @ v
                        e = np.zeros(3)
                        e[axes[ch]] = 1.0
                        p = p - (p[0] * e[0] + p[1] * e[1] + p[2] * e[2]) * e
                        w = w - (w[0] * e[0] + w[1] * e[1] + w[2] * e[2]) * e
                        if _norm(p) < 1e-12 or _norm(w) < 1e-12:
                            continue
                        cr = np.cross(p, w)
                        angle = np.degrees(np.arctan2(cr[0] * e[0] + cr[1] * e[1] + cr[2] * e[2],
                                                      p[0] * w[0] + p[1] * w[1] + p[2] * w[2]))
                        changed = max(changed, abs(angle - dofs[ch]))
                        dofs[ch] = angle
                    if changed < 1e-9:
                        break
        frame = frame @ _channels_matrix(dofs, axes, first, last)


# --- ikpy ---------------------------------------------------------------------------------------

class IkpyPeer:
    """An ikpy chain built from the limb's offsets: one revolute link per rotation channel."""

    def __init__(self, limb: Limb) -> None:
        import warnings

        from ikpy.chain import Chain
        from ikpy.link import OriginLink, URDFLink

        unit = {"X": [1.0, 0.0, 0.0], "Y": [0.0, 1.0, 0.0], "Z": [0.0, 0.0, 1.0]}
        links = [OriginLink()]
        pending = np.zeros(3)
        for j, axes in enumerate(limb.axes):
            pending = pending + limb.offsets[j]
            for n, axis in enumerate(axes):
                links.append(URDFLink(
                    name=f"{limb.joint_names[j]}.{limb.channels[j][n]}",
                    origin_translation=pending.copy(), origin_orientation=np.zeros(3),
                    rotation=np.array(unit[axis]),
                ))
                pending = np.zeros(3)
            # a joint without rotation channels passes its offset on to the next link
        links.append(URDFLink(
            name=limb.end_effector_label, origin_translation=pending + limb.end_offset,
            origin_orientation=np.zeros(3), joint_type="fixed",
        ))
        mask = [False] + [True] * limb.dof + [False]
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            self.chain = Chain(links, active_links_mask=mask, name=limb.joint_names[0])
        self.limb = limb
        self.rest = np.zeros(len(links))

    def solve(self, target) -> np.ndarray:
        """DOFs (degrees) for ``target``, starting from the rest posture."""
        angles = self.chain.inverse_kinematics(np.asarray(target, dtype=float), initial_position=self.rest)
        return np.degrees(np.asarray(angles[1:-1], dtype=float))


def ikpy_available() -> bool:
    try:
        import ikpy  # noqa: F401
    except ImportError:
        return False
    return True
