"""Where a limb can reach: an occupancy grid of end-effector positions inside the joint regions.

``reachable`` in an answer that was not refined says whether the target lies in this grid. It
is built by sampling postures inside the joint regions (plus the training postures),
marking the voxel of each end effector, and growing the marks by one voxel so that the thin
gaps left by sampling close. It answers in O(1) per target.
"""
from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np
from scipy.ndimage import binary_dilation

from .limits import JointLimits
from .posture import PostureSpace
from .skeleton import Limb

CELL_FRACTION = 0.025  # voxel edge as a share of the limb length
SAMPLES = 200_000


@dataclass(frozen=True)
class Workspace:
    origin: np.ndarray  # (3,) corner of voxel (0, 0, 0)
    cell: float
    occupied: np.ndarray  # (nx, ny, nz) bool

    @classmethod
    def build(cls, limb: Limb, space: PostureSpace, limits: JointLimits, coords: np.ndarray,
              seed: int = 0) -> "Workspace":
        rng = np.random.default_rng(seed)
        sampled = limits.sample(space, SAMPLES, rng)
        ends = [limb.forward_local(space.local_rotations(chunk))[:, -1]
                for chunk in np.array_split(np.vstack([sampled, coords]), 20)]
        points = np.vstack(ends)
        cell = CELL_FRACTION * max(limb.limb_length, 1e-12)
        origin = points.min(axis=0) - 2 * cell
        index = np.floor((points - origin) / cell).astype(np.int64)
        shape = tuple(int(v) for v in index.max(axis=0) + 3)
        grid = np.zeros(shape, dtype=bool)
        grid[index[:, 0], index[:, 1], index[:, 2]] = True
        grid = binary_dilation(grid, structure=np.ones((3, 3, 3), dtype=bool))
        return cls(origin, float(cell), grid)

    def contains_one(self, point: np.ndarray) -> bool:
        """:meth:`contains` for a single point, without numpy's per-call overhead."""
        return bool(contains_in(self.origin, self.cell, self.occupied, point))

    def contains(self, points: np.ndarray) -> np.ndarray:
        """Per point ``(..., 3)``: whether it lies in a reachable voxel."""
        points = np.asarray(points, dtype=float)
        index = np.floor((points - self.origin) / self.cell).astype(np.int64)
        inside = np.all((index >= 0) & (index < np.array(self.occupied.shape)), axis=-1)
        clipped = np.clip(index, 0, np.array(self.occupied.shape) - 1)
        hit = self.occupied[clipped[..., 0], clipped[..., 1], clipped[..., 2]]
        return inside & hit


@numba.njit(cache=True, nogil=True)
def contains_in(origin, cell, occupied, point):
    """Whether ``point`` lies in an occupied voxel (compiled callers)."""
    index = np.empty(3, dtype=np.int64)
    for k in range(3):
        v = np.floor((point[k] - origin[k]) / cell)
        if not (0 <= v < occupied.shape[k]):
            return False
        index[k] = np.int64(v)
    return occupied[index[0], index[1], index[2]]
