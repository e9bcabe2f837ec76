"""Euler-channel rotations as used by BVH files.

Conventions (shared by the whole package):

* Angles in the public API are **degrees**; the functions named ``*_rad`` take radians.
* A joint's rotation channels, listed in file order as axes ``a1 a2 a3`` (e.g. ``"ZYX"``),
  compose as ``R = R_a1(θ1) @ R_a2(θ2) @ R_a3(θ3)`` acting on column vectors. This is the
  intrinsic convention of BVH and equals scipy's ``Rotation.from_euler("ZYX", ..., degrees=True)``
  with upper-case (intrinsic) axes.
* Every function is vectorised over any leading batch shape.

A rotation has endless channel encodings (both Tait-Bryan branches, any whole turn on any
channel): :mod:`.posture` turns channels into rotations and picks the encoding of an answer.
"""
from __future__ import annotations

import numpy as np

AXIS_INDEX = {"X": 0, "Y": 1, "Z": 2}


def axes_of(channels: tuple[str, ...] | list[str]) -> str:
    """``("Zrotation", "Yrotation")`` → ``"ZY"``."""
    return "".join(name[0].upper() for name in channels)


def elementary_rad(axis: str, angle: np.ndarray) -> np.ndarray:
    """Rotation matrices about one coordinate axis, shape ``angle.shape + (3, 3)``."""
    angle = np.asarray(angle, dtype=float)
    c, s = np.cos(angle), np.sin(angle)
    out = np.zeros(angle.shape + (3, 3))
    i = AXIS_INDEX[axis]
    j, k = (i + 1) % 3, (i + 2) % 3
    out[..., i, i] = 1.0
    out[..., j, j] = c
    out[..., k, k] = c
    out[..., j, k] = -s
    out[..., k, j] = s
    return out


def euler_to_matrix(angles_deg: np.ndarray, axes: str) -> np.ndarray:
    """Compose channel rotations: ``angles_deg[..., n]`` for ``len(axes) == n`` → ``(..., 3, 3)``.

    An empty ``axes`` gives identities.
    """
    angles = np.radians(np.asarray(angles_deg, dtype=float))
    batch = angles.shape[:-1]
    out = np.broadcast_to(np.eye(3), batch + (3, 3)).copy()
    for n, axis in enumerate(axes):
        out = out @ elementary_rad(axis, angles[..., n])
    return out


def _parity(axes: str) -> float:
    i, j = AXIS_INDEX[axes[0]], AXIS_INDEX[axes[1]]
    return 1.0 if (j - i) % 3 == 1 else -1.0


def matrix_to_euler(matrix: np.ndarray, axes: str) -> np.ndarray:
    """Tait-Bryan angles (degrees, the middle one in [-90, 90]) of ``matrix`` for three distinct axes."""
    if len(axes) != 3 or len(set(axes)) != 3:
        raise ValueError(f"matrix_to_euler needs three distinct axes, got {axes!r}")
    m = np.asarray(matrix, dtype=float)
    i, j, k = (AXIS_INDEX[a] for a in axes)
    s = _parity(axes)
    b = np.arcsin(np.clip(s * m[..., i, k], -1.0, 1.0))
    a = np.arctan2(-s * m[..., j, k], m[..., k, k])
    c = np.arctan2(-s * m[..., i, j], m[..., i, i])
    return np.degrees(np.stack([a, b, c], axis=-1))


def matrix_to_quaternion_wxyz(matrix: np.ndarray) -> np.ndarray:
    """Unit quaternions ``(w, x, y, z)`` with ``w >= 0`` for rotation matrices ``(..., 3, 3)``."""
    from scipy.spatial.transform import Rotation

    m = np.asarray(matrix, dtype=float)
    flat = Rotation.from_matrix(m.reshape(-1, 3, 3)).as_quat(scalar_first=True)
    flat = np.where(flat[:, :1] < 0, -flat, flat)
    return flat.reshape(m.shape[:-2] + (4,))
