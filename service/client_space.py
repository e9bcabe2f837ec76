"""World space ↔ limb space for the Python client, as the C# (``IikMath.cs``) and Godot clients do it.

Every target and position the service takes or gives is in *limb space*: the frame of the
limb's parent joint (the pelvis for a leg), moved so that the limb's first joint is the origin,
in the axes of the model's capture data. A game or a tool holds world positions in its
engine's axes instead. This module owns the conversion, so that a Python caller (a tool
baking poses, a test rig, a DCC script) need not rebuild it:

- :class:`Axes`: a character frame (where forward, up and right point) of an engine or of a
  model's data, read from ``GET /v1/models/{id}/space`` with :meth:`Axes.from_space`;
- :class:`LimbSpace`: from the parent joint's world rotation and the first joint's world
  position, points, directions and rotations to limb space and back;
- :func:`aim_bone`, :func:`aim_bone_with_bend`, :func:`bend_normal`: posing a rig's bones by
  aiming them at an answer's joint positions, which works whatever the rig's rest axes.

Quaternions are ``[w, x, y, z]`` as in the API. Lengths are not scaled here: send
``limb_length`` with a request and the server answers in the caller's units. Pure numpy, no
request is made.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["Axes", "LimbSpace", "aim_bone", "aim_bone_with_bend", "bend_normal",
           "quat_to_matrix", "matrix_to_quat", "quat_multiply"]


# --- quaternions ([w, x, y, z]) -----------------------------------------------------------------

def _unit_quat(wxyz, name: str = "rotation") -> np.ndarray:
    q = np.asarray(wxyz, dtype=np.float64)
    if q.shape != (4,) or not np.all(np.isfinite(q)):
        raise ValueError(f"{name} must be 4 finite numbers [w, x, y, z], got {np.asarray(wxyz).tolist()!r}")
    norm = np.linalg.norm(q)
    if norm < 1e-12:
        raise ValueError(f"{name} must not be the zero quaternion")
    return q / norm


def quat_to_matrix(wxyz) -> np.ndarray:
    """The 3 × 3 rotation matrix of a quaternion (normalised first)."""
    w, x, y, z = _unit_quat(wxyz)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def matrix_to_quat(m) -> list[float]:
    """The unit quaternion (w ≥ 0) of a rotation matrix (Shepperd's method: stable for every angle)."""
    m = np.asarray(m, dtype=np.float64)
    trace = m[0, 0] + m[1, 1] + m[2, 2]
    if trace > 0:
        s = 2.0 * np.sqrt(trace + 1.0)
        q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = [(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s]
    q = np.asarray(q)
    q /= np.linalg.norm(q)
    return (-q if q[0] < 0 else q).tolist()


def quat_multiply(a, b) -> list[float]:
    """``a * b``: rotate by ``b``, then by ``a``."""
    aw, ax, ay, az = np.asarray(a, dtype=np.float64)
    bw, bx, by, bz = np.asarray(b, dtype=np.float64)
    return [aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw]


def _vec3(value, name: str) -> np.ndarray:
    v = np.asarray(value, dtype=np.float64)
    if v.shape != (3,) or not np.all(np.isfinite(v)):
        raise ValueError(f"{name} must be 3 finite numbers [x, y, z], got {np.asarray(value).tolist()!r}")
    return v


def _unit(v, name: str) -> np.ndarray:
    v = _vec3(v, name)
    length = np.linalg.norm(v)
    if length < 1e-12:
        raise ValueError(f"{name} must not be the zero vector")
    return v / length


# --- axes -------------------------------------------------------------------------------------------

_SIGNED_AXIS = {f"{sign}{axis}": (1.0 if sign == "+" else -1.0) * np.eye(3)[i]
                for sign in "+-" for i, axis in enumerate("XYZ")}


@dataclass(frozen=True)
class Axes:
    """A character frame: the directions of forward, up and right in some coordinates. Two of
    them define the fixed change of coordinates between an engine and a model's data."""
    name: str
    forward: np.ndarray
    up: np.ndarray
    right: np.ndarray
    frame: np.ndarray = field(init=False, repr=False)  # columns forward, up, right

    def __post_init__(self) -> None:
        columns = [_unit(getattr(self, key), f"{self.name} {key}") for key in ("forward", "up", "right")]
        frame = np.column_stack(columns)
        if abs(abs(np.linalg.det(frame)) - 1.0) > 1e-6:
            raise ValueError(f"forward, up and right of {self.name} must be perpendicular")
        for key, column in zip(("forward", "up", "right"), columns):
            object.__setattr__(self, key, column)
        object.__setattr__(self, "frame", frame)

    @property
    def right_handed(self) -> bool:
        """In a right-handed system right = forward × up (as given)."""
        return float(np.dot(np.cross(self.forward, self.up), self.right)) > 0

    @staticmethod
    def change(source: "Axes", target: "Axes") -> np.ndarray:
        """The matrix taking coordinates in ``source`` to coordinates in ``target``."""
        return target.frame @ source.frame.T

    @classmethod
    def from_space(cls, name: str, space: dict) -> "Axes":
        """The model's axes from its ``GET /v1/models/{id}/space`` answer (``"up": "+Y"``...)."""
        def signed(key: str) -> np.ndarray:
            text = space.get(key) if isinstance(space, dict) else None
            if text not in _SIGNED_AXIS:
                raise ValueError(f"the model's space has no {key} axis (got {text!r}): give the data's axes yourself, "
                                 f"as Axes(name, forward, up, right)")
            return _SIGNED_AXIS[text]
        return cls(name, signed("forward"), signed("up"), signed("right"))

    @classmethod
    def for_skeleton(cls, skeleton: str) -> "Axes":
        """The axes of a shipped models' skeleton (``cmu``, ``deepmimic``)."""
        known = {"cmu": CMU, "deepmimic": DEEPMIMIC}
        if skeleton not in known:
            raise ValueError(f"no known axes for skeleton {skeleton!r} (known: {', '.join(known)}): build Axes from "
                             f"your capture data's forward, up and right, or read them with Axes.from_space")
        return known[skeleton]


def _axes(name, forward, up, right) -> Axes:
    return Axes(name, np.array(forward, float), np.array(up, float), np.array(right, float))


# Engines (the conventions of their character assets).
UNITY = _axes("unity", [0, 0, 1], [0, 1, 0], [1, 0, 0])      # left-handed, Y up, facing +Z, right +X
GODOT = _axes("godot", [0, 0, 1], [0, 1, 0], [-1, 0, 0])     # right-handed, Y up, glTF faces +Z, right -X
UNREAL = _axes("unreal", [1, 0, 0], [0, 0, 1], [0, 1, 0])    # left-handed, Z up, facing +X, right +Y
BLENDER = _axes("blender", [0, -1, 0], [0, 0, 1], [-1, 0, 0])  # right-handed, Z up, characters face -Y
# Capture data of the shipped models (BVH is right-handed).
CMU = _axes("cmu", [0, 0, 1], [0, 1, 0], [-1, 0, 0])         # the CMU clips (about 5.6 cm a unit)
DEEPMIMIC = _axes("deepmimic", [1, 0, 0], [0, 1, 0], [0, 0, 1])  # the DeepMimic clips (metres)
Axes.UNITY, Axes.GODOT, Axes.UNREAL, Axes.BLENDER, Axes.CMU, Axes.DEEPMIMIC = UNITY, GODOT, UNREAL, BLENDER, CMU, DEEPMIMIC


# --- limb space ---------------------------------------------------------------------------------------

class LimbSpace:
    """Between an engine's world space and a model's limb space.

    ``parent_wxyz`` is the parent joint's world rotation in the character's convention: identity
    when the character stands in its rest pose facing the engine's forward (for a parent bone
    with rest axes of its own, use :meth:`from_bone`). ``origin`` is the first joint's (hip's,
    shoulder's) world position.
    """

    def __init__(self, parent_wxyz, origin, engine: Axes, model: Axes) -> None:
        self.parent = quat_to_matrix(_unit_quat(parent_wxyz, "parent_wxyz"))  # parent frame -> world
        self.change = Axes.change(engine, model)                                 # engine -> model coordinates
        self.to_limb_matrix = self.change @ self.parent.T
        self.origin = _vec3(origin, "origin")

    @classmethod
    def from_bone(cls, parent_world_wxyz, parent_rest_wxyz, origin, engine: Axes, model: Axes) -> "LimbSpace":
        """From a parent bone's world rotation and its rest rotation in the character frame."""
        rest = _unit_quat(parent_rest_wxyz, "parent_rest_wxyz")
        inverse = [rest[0], -rest[1], -rest[2], -rest[3]]
        return cls(quat_multiply(_unit_quat(parent_world_wxyz, "parent_world_wxyz"), inverse), origin, engine, model)

    def to_limb(self, world) -> list[float]:
        """A world point (or an (n, 3) array of them) in limb space: what a request's target is."""
        points = np.asarray(world, dtype=np.float64)
        return ((points - self.origin) @ self.to_limb_matrix.T).tolist()

    def to_world(self, limb) -> list[float]:
        """A limb-space point (an answer's ``positions``, one or (n, 3)) in world space."""
        points = np.asarray(limb, dtype=np.float64)
        return (points @ self.to_limb_matrix + self.origin).tolist()

    def direction_to_limb(self, world) -> list[float]:
        """A direction (no translation), e.g. a pole vector, in limb space."""
        return (np.asarray(world, dtype=np.float64) @ self.to_limb_matrix.T).tolist()

    def direction_to_world(self, limb) -> list[float]:
        return (np.asarray(limb, dtype=np.float64) @ self.to_limb_matrix).tolist()

    def rotation_to_limb(self, world_wxyz, rest_wxyz=(1.0, 0.0, 0.0, 0.0)) -> list[float]:
        """A bone's world rotation as a limb-space rotation (a request's ``orientation``).
        ``rest_wxyz`` is the bone's rest rotation in the character frame (identity for BVH-like rigs)."""
        m = (self.change @ self.parent.T @ quat_to_matrix(world_wxyz) @ quat_to_matrix(rest_wxyz).T
             @ self.change.T)
        return matrix_to_quat(m)

    def rotation_to_world(self, limb_wxyz, rest_wxyz=(1.0, 0.0, 0.0, 0.0)) -> list[float]:
        """A limb-space rotation (an answer's ``end_effector_orientation_wxyz``) as the bone's world rotation."""
        m = self.parent @ self.change.T @ quat_to_matrix(limb_wxyz) @ self.change @ quat_to_matrix(rest_wxyz)
        return matrix_to_quat(m)

    def local_rotation_to_engine(self, model_local_wxyz) -> list[float]:
        """A joint's local rotation from an answer (``quaternion_wxyz``) in engine axes: for rigs
        built like the BVH (rest bones without rotation), the bone's local rotation."""
        return matrix_to_quat(self.change.T @ quat_to_matrix(model_local_wxyz) @ self.change)


# --- posing bones ------------------------------------------------------------------------------------

def _shortest_arc(source: np.ndarray, target: np.ndarray) -> list[float]:
    a, b = _unit(source, "from"), _unit(target, "to")
    dot = float(np.dot(a, b))
    if dot < -1 + 1e-12:  # opposite: half a turn about any perpendicular axis
        axis = np.cross(a, [1.0, 0.0, 0.0])
        if np.linalg.norm(axis) < 1e-6:
            axis = np.cross(a, [0.0, 1.0, 0.0])
        axis /= np.linalg.norm(axis)
        return [0.0, *axis.tolist()]
    q = np.array([1.0 + dot, *np.cross(a, b)])
    return (q / np.linalg.norm(q)).tolist()


def aim_bone(current_world_wxyz, bone_world_position, local_bone_axis, target) -> list[float]:
    """The bone's new world rotation: its current one turned by the shortest arc so that the bone
    axis (in the bone's own frame, e.g. +Y for Blender-made rigs) points at ``target``. Pose
    bones from the first joint to the last, reading each bone's new position as you go."""
    current = _unit_quat(current_world_wxyz, "current_world_wxyz")
    now = quat_to_matrix(current) @ _vec3(local_bone_axis, "local_bone_axis")
    arc = _shortest_arc(now, _vec3(target, "target") - _vec3(bone_world_position, "bone_world_position"))
    return quat_multiply(arc, current)


def aim_bone_with_bend(bone_world_position, local_bone_axis, local_bend_axis, target, bend_normal_world) -> list[float]:
    """The world rotation pointing ``local_bone_axis`` at ``target`` and turning
    ``local_bend_axis`` (the knee's or elbow's hinge axis) onto ``bend_normal_world``, e.g.
    :func:`bend_normal` of the answer's hip, knee and ankle."""
    want = _orthonormal(_vec3(target, "target") - _vec3(bone_world_position, "bone_world_position"), bend_normal_world)
    local = _orthonormal(local_bone_axis, local_bend_axis)
    return matrix_to_quat(want @ local.T)


def bend_normal(a, b, c) -> list[float]:
    """The normal of the plane through three joints (a limb's bend plane)."""
    a, b, c = (_vec3(p, name) for p, name in ((a, "a"), (b, "b"), (c, "c")))
    return _unit(np.cross(b - a, c - b), "bend normal (the three joints are in a line)").tolist()


def _orthonormal(primary, secondary) -> np.ndarray:
    a = _unit(primary, "bone axis")
    s = _vec3(secondary, "bend axis")
    b = _unit(s - a * np.dot(s, a), "bend axis (along the bone axis)")
    return np.column_stack([a, b, np.cross(a, b)])
