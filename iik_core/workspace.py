"""Where a limb can reach: an occupancy grid of end-effector positions inside the joint regions.

``reachable`` in an answer that was not refined says whether the target lies in this grid. It
is built by sampling postures inside the joint regions (plus the training postures),
marking the voxel of each end effector, and growing the marks by one voxel so that the thin
gaps left by sampling close. It answers in O(1) per target.

It also tells a target given in the wrong unit (:meth:`Workspace.unit_ratio`): a limb's reach
spans a shell around its first joint, so a target in metres sent to a model in centimetres lies
far inside the shell's hollow (nearer than :attr:`Workspace.nearest_reach`), one in centimetres
sent to a model in metres far outside it, and scaling it by the ratio of the two units puts it
back in the grid.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass

import numba
import numpy as np
from scipy.ndimage import binary_dilation

from .limits import JointLimits
from .posture import PostureSpace
from .skeleton import Limb

CELL_FRACTION = 0.025  # voxel edge as a share of the limb length
SAMPLES = 200_000
# The unit ratios a target is most often off by: metres against centimetres (100), inches
# against centimetres (2.54), each way. Reach spans far less than a factor of 100, so a target
# out of reach that one of the first two brings into the grid is in the wrong unit; the inch
# ratios are close enough to 1 that a target just out of reach may fit once scaled by them, so
# they are only offered for a target already out of place (see unit_ratio).
METRIC_RATIOS = (100.0, 0.01)
INCH_RATIOS = (2.54, 1 / 2.54)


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

    @functools.cached_property
    def nearest_reach(self) -> float:
        """The distance from the limb's first joint (the origin) to the nearest reachable voxel:
        no posture inside the joint regions puts the end effector nearer."""
        lows = self.origin + np.argwhere(self.occupied) * self.cell
        nearest = np.clip(0.0, lows, lows + self.cell)  # each voxel's point nearest the origin
        return float(np.sqrt(np.min(np.einsum("ij,ij->i", nearest, nearest))))

    def unit_ratio(self, point, out_of_place: bool = False) -> float | None:
        """For a point outside the grid, the unit ratio that scales it into the grid, if one does:
        a metric one (100 or 1/100) always, an inch one (2.54 or 1/2.54) only when the point is
        ``out_of_place`` already (nearer than :attr:`nearest_reach`, or very far). None for a
        point inside the grid, or one no ratio brings in."""
        point = np.asarray(point, dtype=np.float64)
        if self.contains_one(point):
            return None
        for ratio in METRIC_RATIOS + (INCH_RATIOS if out_of_place else ()):
            if self.contains_one(point * ratio):
                return ratio
        return None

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
