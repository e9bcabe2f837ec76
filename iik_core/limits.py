"""Joint limits in rotation space: the region of rotations each joint took in the training data.

"Inside the table" means every joint inside its region. Refinement, tracking, candidates and
``iik eval`` all test and project through this module, on the rotations of
:mod:`.posture` (never on channel values, which stop meaning rotations once a library encodes
them differently).

Regions:

* **swing-twist** (a ball joint): the joint's rotation ``R`` is split into a twist about its bone
  (the direction of its child's offset, in the joint's frame) and the swing that then turns the
  bone to ``R·bone``: ``R = swing · twist``. The swing is charted as its rotation vector in the
  plane perpendicular to the bone (two coordinates, degrees; the bone's tilt as an equidistant
  azimuthal map). Its region is the convex hull of the data's swings, at most ``MAX_VERTICES``
  corners. The twist's region is a band ``[lo + g·s, hi + g·s]`` over the swing ``s``: the
  narrowest band with a common slope ``g`` that holds every training rotation (a linear
  programme), so the twist a shoulder takes with each swing (which varies with the swing
  direction) is followed instead of allowing every twist at every swing. This is much tighter
  than a box of Euler channels, which is a box only in one encoding, limits nothing where two
  channels align (gimbal), and spans every rotation once it is wider than a turn.
* **arc** (a hinge): per channel the shortest arc holding every training angle.
* **euler-box** (a joint named in a ``--dof-ranges`` override): its channels' box, in the model's
  channel order; a rotation is inside when any of its encodings is (both branches, any turns).

An optional JSON override file replaces joints' regions by channel boxes, either as a full list
or per joint and channel (the channels not named keep the box of the training data's
encodings nearest the reference posture)::

    {"dof_ranges": [[-60, 40], [-30, 30], ...]}          # one [lo, hi] per DOF, in DOF order
    {"joints": {"RightKnee": {"Xrotation": [0, 150]}}}    # only the named joints change

Both keys may be given; the per-joint entries are applied after the list.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numba
import numpy as np

from .posture import (
    BALL, PostureSpace, from_channels, joint_angle, qmul, qnormalise, to_channels, wrap180,
)

FREE, SWING_TWIST, ARC, EULER_BOX = 0, 1, 2, 3
REGION_NAMES = {FREE: "free", SWING_TWIST: "swing-twist", ARC: "arc", EULER_BOX: "euler-box"}
MAX_VERTICES = 24  # swing polygon corners: each costs a dot product per containment test
TOLERANCE_DEG = 1e-7  # slack of containment tests (a projected rotation tests inside)
HULL_PAD = 0.01  # degrees each training swing is widened by, so that no region is flat
_SWING_HEADER = 15  # floats before a swing polygon's corners, see _swing_twist_block
_DEG = 180.0 / np.pi
_RAD = np.pi / 180.0


class RangeFileError(ValueError):
    """An unreadable or inconsistent override file; the message names the file and the field."""


@dataclass(frozen=True)
class DofRanges:
    """Per-DOF [min, max] of channel values (degrees): the box of the encodings a model reports,
    for display (``dof_ranges`` in the model detail); never used to limit a posture."""

    lo: np.ndarray  # (dof,)
    hi: np.ndarray  # (dof,)
    source: str = "data"

    @classmethod
    def from_data(cls, dofs: np.ndarray, source: str = "data") -> "DofRanges":
        dofs = np.asarray(dofs, dtype=float)
        return cls(dofs.min(axis=0), dofs.max(axis=0), source)

    def as_list(self) -> list[list[float]]:
        return [[float(a), float(b)] for a, b in zip(self.lo, self.hi)]


@dataclass(frozen=True, eq=False)
class JointLimits:
    """Every chain joint's region, flattened into the arrays the compiled kernels take.

    ``kinds[j]`` is the region type, ``data[start[j]:start[j + 1]]`` its parameters (see the
    ``_*_block`` builders); ``centers`` is a posture with each joint at its region's middle.
    """

    kinds: np.ndarray  # (n_joints,) FREE, SWING_TWIST, ARC or EULER_BOX
    start: np.ndarray  # (n_joints + 1,)
    data: np.ndarray  # parameters, float64
    centers: np.ndarray  # (size,) coordinates
    source: str = "data"

    @property
    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(kinds, start, data)``: what the kernels take."""
        return (self.kinds, self.start, self.data)

    @classmethod
    def free(cls, space: PostureSpace) -> "JointLimits":
        """No limit at all (the peers' unlimited CCD)."""
        n = space.n_joints
        centers = space.from_channels(np.zeros(space.dof))
        return cls(np.zeros(n, dtype=np.int64), np.zeros(n + 1, dtype=np.int64), np.zeros(1), centers, "none")

    @classmethod
    def learn(cls, space: PostureSpace, bone_axes: np.ndarray, coords: np.ndarray, margin: float) -> "JointLimits":
        """The regions of training postures ``coords`` ``(frames, size)``, each widened by
        ``margin`` degrees (swing, twist and arcs alike); ``bone_axes[j]`` is joint ``j``'s bone
        direction in its own frame (see :func:`bone_axes`)."""
        coords = np.ascontiguousarray(coords, dtype=np.float64).reshape(-1, space.size)
        blocks, kinds = [], []
        for j in range(space.n_joints):
            a, b = int(space.coord_start[j]), int(space.coord_start[j + 1])
            if b == a:
                kinds.append(FREE)
                blocks.append(np.zeros(0))
            elif space.kinds[j] == BALL:
                kinds.append(SWING_TWIST)
                blocks.append(_learn_swing_twist(coords[:, a:b], bone_axes[j], margin))
            else:
                kinds.append(ARC)
                blocks.append(np.concatenate([_widened(_shortest_arc(coords[:, c]), margin) for c in range(a, b)]))
        return cls._of(space, kinds, blocks, "data")

    @classmethod
    def _of(cls, space: PostureSpace, kinds: list[int], blocks: list[np.ndarray], source: str) -> "JointLimits":
        start = np.cumsum([0] + [len(b) for b in blocks]).astype(np.int64)
        data = np.concatenate(blocks + [np.zeros(1)]).astype(np.float64)
        return cls.from_arrays(space, np.array(kinds, dtype=np.int64), start, data, source)

    @classmethod
    def from_arrays(cls, space: PostureSpace, kinds: np.ndarray, start: np.ndarray, data: np.ndarray,
                    source: str) -> "JointLimits":
        """Regions as stored (a model file); ValueError naming what does not fit the limb."""
        kinds = np.ascontiguousarray(kinds, dtype=np.int64)
        start = np.ascontiguousarray(start, dtype=np.int64)
        data = np.ascontiguousarray(data, dtype=np.float64)
        n = space.n_joints
        if kinds.shape != (n,) or start.shape != (n + 1,) or start[0] != 0 or np.any(np.diff(start) < 0) \
                or start[-1] > data.shape[0]:
            raise ValueError("joint regions do not match the limb")
        for j in range(n):
            size = int(start[j + 1] - start[j])
            kind = int(kinds[j])
            channels = int(space.channel_start[j + 1] - space.channel_start[j])
            if kind == SWING_TWIST:
                ok = space.kinds[j] == BALL and size >= _SWING_HEADER and \
                    size == _SWING_HEADER + 5 * int(data[start[j] + 14])
            elif kind == ARC:
                ok = space.kinds[j] != BALL and size == 2 * channels
            elif kind == EULER_BOX:
                ok = space.kinds[j] == BALL and size == 6
            else:
                ok = kind == FREE
            if not ok:
                raise ValueError(f"joint {j}'s region does not match its kind")
        centers = np.empty(space.size)
        _centers(kinds, start, data, *space.layout, centers)
        return cls(kinds, start, data, centers, source)

    # --- queries -------------------------------------------------------------------------
    def contains(self, space: PostureSpace, coords: np.ndarray) -> np.ndarray:
        """``(..., n_joints)``: whether each joint of each posture lies inside its region."""
        coords = np.asarray(coords, dtype=np.float64)
        flat = np.ascontiguousarray(coords.reshape(-1, space.size))
        out = np.empty((flat.shape[0], space.n_joints), dtype=np.bool_)
        _contains_batch(flat, *space.layout, *self.arrays, out)
        return out.reshape(coords.shape[:-1] + (space.n_joints,))

    def outside_share(self, space: PostureSpace, coords: np.ndarray) -> float:
        """Share of (posture, joint) pairs outside their region."""
        inside = self.contains(space, coords)
        return float(1.0 - inside.mean()) if inside.size else 0.0

    def project(self, space: PostureSpace, coords: np.ndarray) -> np.ndarray:
        """The postures with every joint moved into its region (a joint inside stays as it is)."""
        coords = np.array(coords, dtype=np.float64)
        flat = coords.reshape(-1, space.size)
        for row in flat:
            project(row, *space.layout, *self.arrays)
        return coords

    def random_share(self, space: PostureSpace, samples: int = 200_000, seed: int = 0) -> np.ndarray:
        """Per joint, the share of uniformly random rotations (Haar measure; uniform angles for a
        hinge) that lie inside its region: how much the region limits."""
        rng = np.random.default_rng(seed)
        coords = np.empty((samples, space.size))
        for j in range(space.n_joints):
            a, b = int(space.coord_start[j]), int(space.coord_start[j + 1])
            if space.kinds[j] == BALL:
                q = rng.normal(size=(samples, 4))
                q /= np.linalg.norm(q, axis=1, keepdims=True)
                coords[:, a:b] = q * np.where(q[:, :1] < 0, -1.0, 1.0)
            else:
                coords[:, a:b] = rng.uniform(-180.0, 180.0, size=(samples, b - a))
        return self.contains(space, coords).mean(axis=0)

    def sample(self, space: PostureSpace, count: int, rng: np.random.Generator) -> np.ndarray:
        """``count`` postures drawn inside the regions, ``(count, size)``: uniform over each
        region's swing chart and twist band, arc or box (for the reach grid: it needs to cover
        the region, not to be uniform in rotation)."""
        out = np.empty((count, space.size))
        for j in range(space.n_joints):
            a, b = int(space.coord_start[j]), int(space.coord_start[j + 1])
            if b == a:
                continue
            block = self.data[self.start[j]:self.start[j + 1]]
            kind = int(self.kinds[j])
            if kind == SWING_TWIST:
                k = int(block[14])
                corners = block[_SWING_HEADER:_SWING_HEADER + 2 * k].reshape(k, 2)
                edges = block[_SWING_HEADER + 2 * k:].reshape(k, 3)
                low, high = corners.min(axis=0), corners.max(axis=0)
                chart = np.empty((0, 2))
                while len(chart) < count:
                    trial = rng.uniform(low, high, size=(2 * count, 2))
                    inside = np.all(trial @ edges[:, :2].T <= edges[:, 2] + TOLERANCE_DEG, axis=1)
                    chart = np.vstack([chart, trial[inside]])
                chart = np.ascontiguousarray(chart[:count])
                shift = chart @ block[12:14]
                lo, hi = block[10] + shift, block[11] + shift
                wide = hi - lo >= 360.0
                twist = np.where(wide, rng.uniform(-180.0, 180.0, count), lo + (hi - lo) * rng.uniform(size=count))
                _compose_batch(chart, np.ascontiguousarray(twist + block[9]), block, out[:, a:b])
            elif kind == ARC:
                for c in range(b - a):
                    lo, width = block[2 * c], min(360.0, block[2 * c + 1])
                    out[:, a + c] = wrap180_array(lo + width * rng.uniform(size=count))
            elif kind == EULER_BOX:
                first, last = int(space.channel_start[j]), int(space.channel_start[j + 1])
                dofs = np.zeros((count, space.dof))
                dofs[:, first:last] = rng.uniform(block[:3], block[3:6], size=(count, 3))
                out[:, a:b] = space.from_channels(dofs)[:, a:b]
            elif space.kinds[j] == BALL:
                q = rng.normal(size=(count, 4))
                out[:, a:b] = q / np.linalg.norm(q, axis=1, keepdims=True)
            else:
                out[:, a:b] = rng.uniform(-180.0, 180.0, size=(count, b - a))
        return space.canonical(out)

    def detail(self, space: PostureSpace, joint_names, channels) -> list[dict]:
        """The ``joint_limits`` of the model detail (documented in docs/service.md)."""
        shares = self.random_share(space, samples=50_000)
        out = []
        for j, name in enumerate(joint_names):
            block = self.data[self.start[j]:self.start[j + 1]]
            entry = {"name": name, "kind": space.kind_name(j), "region": REGION_NAMES[int(self.kinds[j])],
                     "channels": list(channels[j]), "share_of_rotations": float(shares[j])}
            kind = int(self.kinds[j])
            if kind == SWING_TWIST:
                k = int(block[14])
                corners = block[_SWING_HEADER:_SWING_HEADER + 2 * k].reshape(k, 2)
                entry.update({
                    "bone_axis": block[0:3].tolist(), "swing_axes": [block[3:6].tolist(), block[6:9].tolist()],
                    "swing_polygon_deg": corners.tolist(),
                    "twist_deg": {"center": float(block[9]), "min": float(block[10]), "max": float(block[11]),
                                  "slope_per_swing_deg": block[12:14].tolist()},
                })
            elif kind == ARC:
                entry["ranges_deg"] = [[float(lo), float(lo + width)] for lo, width in block.reshape(-1, 2)]
            elif kind == EULER_BOX:
                entry["ranges_deg"] = [[float(lo), float(hi)] for lo, hi in zip(block[:3], block[3:6])]
            out.append(entry)
        return out

    def with_override(self, path: str | Path, space: PostureSpace, joint_names, channels,
                      display: DofRanges) -> "JointLimits":
        """These regions with the joints named in the JSON file at ``path`` limited by channel
        boxes instead (see the module notes); ``display`` gives the box of the channels an entry
        leaves out."""
        document = _read_json(path)
        dof = space.dof
        lo, hi = display.lo.copy(), display.hi.copy()
        named: set[int] = set()
        if "dof_ranges" in document:
            pairs = document["dof_ranges"]
            if not isinstance(pairs, list) or len(pairs) != dof:
                raise RangeFileError(f"{path}: 'dof_ranges' must list {dof} [lo, hi] pairs")
            for i, pair in enumerate(pairs):
                lo[i], hi[i] = _pair(pair, path, f"dof_ranges[{i}]")
            named = set(range(space.n_joints))
        joints = document.get("joints", {})
        if not isinstance(joints, dict):
            raise RangeFileError(f"{path}: 'joints' must map joint names to {{channel: [lo, hi]}}")
        for joint, entries in joints.items():
            if joint not in joint_names:
                raise RangeFileError(f"{path}: joint {joint!r} is not in the chain {', '.join(joint_names)}")
            j = list(joint_names).index(joint)
            if not isinstance(entries, dict):
                raise RangeFileError(f"{path}: joints.{joint} must map channel names to [lo, hi]")
            for channel, pair in entries.items():
                if channel not in channels[j]:
                    raise RangeFileError(
                        f"{path}: joint {joint!r} has no channel {channel!r} (it has {', '.join(channels[j])})")
                k = int(space.channel_start[j]) + list(channels[j]).index(channel)
                lo[k], hi[k] = _pair(pair, path, f"joints.{joint}.{channel}")
            named.add(j)
        unknown = set(document) - {"dof_ranges", "joints"}
        if unknown:
            raise RangeFileError(f"{path}: unknown field(s) {', '.join(sorted(unknown))}")
        kinds, blocks = [], []
        for j in range(space.n_joints):
            block = self.data[self.start[j]:self.start[j + 1]]
            first, last = int(space.channel_start[j]), int(space.channel_start[j + 1])
            if j not in named or last == first:
                kinds.append(int(self.kinds[j]))
                blocks.append(block)
            elif space.kinds[j] == BALL:
                kinds.append(EULER_BOX)
                blocks.append(np.concatenate([lo[first:last], hi[first:last]]))
            else:
                kinds.append(ARC)
                blocks.append(np.concatenate([_arc_of_range(a, b) for a, b in zip(lo[first:last], hi[first:last])]))
        return JointLimits._of(space, kinds, blocks, f"data+{Path(path).name}")


def bone_axes(offsets: np.ndarray, end_offset: np.ndarray) -> np.ndarray:
    """``(n_joints, 3)``: each chain joint's bone direction in its own frame, the first non-zero
    offset below it (a joint sitting on its parent, as a CMU hand on its wrist, takes the next
    bone's); the twist of a swing-twist region is about it."""
    below = list(np.asarray(offsets, dtype=float)[1:]) + [np.asarray(end_offset, dtype=float)]
    out = np.empty((len(below), 3))
    for j in range(len(below)):
        vector = next((v for v in below[j:] if np.linalg.norm(v) > 1e-9), np.array([0.0, 1.0, 0.0]))
        out[j] = vector / np.linalg.norm(vector)
    return out


# --- learning --------------------------------------------------------------------------------

def _basis(bone: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit axes completing ``bone`` to a right-handed frame (``e1 × e2 = bone``)."""
    helper = np.eye(3)[int(np.argmin(np.abs(bone)))]
    e1 = np.cross(bone, helper)
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(bone, e1)


def _circular_center(angles: np.ndarray) -> float:
    """The middle of the shortest arc holding every angle (degrees)."""
    lo, width = _shortest_arc(angles)
    return float(wrap180(lo + 0.5 * width))


def _shortest_arc(angles: np.ndarray) -> np.ndarray:
    """``[lo, width]``: the shortest arc (degrees, ``lo`` in [-180, 180)) holding every angle:
    the complement of the largest gap between them."""
    a = np.sort(np.asarray(angles, dtype=float) - 360.0 * np.floor((np.asarray(angles) + 180.0) / 360.0))
    if a.size == 0:
        return np.array([-180.0, 360.0])
    gaps = np.diff(np.concatenate([a, [a[0] + 360.0]]))
    k = int(np.argmax(gaps))
    lo = a[(k + 1) % a.size]
    width = 360.0 - float(gaps[k])
    return np.array([float(wrap180(lo)), max(0.0, width)])


def _widened(arc: np.ndarray, margin: float) -> np.ndarray:
    if arc[1] + 2.0 * margin >= 360.0:
        return np.array([-180.0, 360.0])
    return np.array([float(wrap180(arc[0] - margin)), arc[1] + 2.0 * margin])


def _arc_of_range(lo: float, hi: float) -> np.ndarray:
    width = min(360.0, float(hi) - float(lo))
    return np.array([float(wrap180(lo)), width])


def _learn_swing_twist(quaternions: np.ndarray, bone: np.ndarray, margin: float) -> np.ndarray:
    e1, e2 = _basis(bone)
    swing, twist = _decompose_many(np.ascontiguousarray(quaternions), bone, e1, e2)
    t0 = _circular_center(twist)
    relative = wrap180_array(twist - t0)
    polygon = _hull(swing, margin)
    t_lo, t_hi, slope = _twist_band(swing, relative)
    return _swing_twist_block(bone, e1, e2, t0, t_lo - margin, t_hi + margin, slope, polygon)


def wrap180_array(a: np.ndarray) -> np.ndarray:
    return a - 360.0 * np.floor((a + 180.0) / 360.0)


def _decompose_many(quaternions: np.ndarray, bone, e1, e2) -> tuple[np.ndarray, np.ndarray]:
    n = quaternions.shape[0]
    swing, twist = np.empty((n, 2)), np.empty(n)
    params = np.concatenate([bone, e1, e2]).astype(np.float64)
    for i in range(n):
        w, x, y, z = quaternions[i]
        s1, s2, t = _decompose(w, x, y, z, params, 0)
        swing[i] = s1, s2
        twist[i] = t
    return swing, twist


def _hull(points: np.ndarray, margin: float) -> np.ndarray:
    """The convex hull of chart points ``(n, 2)`` widened by ``margin`` degrees,
    counter-clockwise, with at most ``MAX_VERTICES`` corners (simplified outward, so it still
    holds every point). Each point is widened by at least ``HULL_PAD`` degrees, so that
    degenerate data (one posture, postures on a line) still has a region."""
    from scipy.spatial import ConvexHull

    unique = np.unique(np.round(points, 9), axis=0)
    corners = ConvexHull((unique[:, None, :] + HULL_PAD * np.array([[1, 1], [1, -1], [-1, 1], [-1, -1]]))
                         .reshape(-1, 2)).points
    if margin > 0:
        hull = ConvexHull(corners)
        ring = np.linspace(0.0, 2.0 * np.pi, 32, endpoint=False)
        # circumscribed: the 32-gon around each corner holds its disc of radius ``margin``
        disc = margin / np.cos(np.pi / 32) * np.c_[np.cos(ring), np.sin(ring)]
        corners = (hull.points[hull.vertices][:, None, :] + disc).reshape(-1, 2)
    hull = ConvexHull(corners)
    return _simplify(hull.points[hull.vertices], MAX_VERTICES)


def _simplify(corners: np.ndarray, limit: int) -> np.ndarray:
    """A convex polygon (CCW) with at most ``limit`` corners that contains ``corners``: the edge
    whose removal adds the least area is dropped (its neighbours extended to meet), repeatedly."""
    poly = [np.asarray(c, dtype=float) for c in corners]
    while len(poly) > limit:
        best, best_area, best_point = -1, math.inf, None
        n = len(poly)
        for i in range(n):
            a, b, c, d = poly[i - 1], poly[i], poly[(i + 1) % n], poly[(i + 2) % n]
            meet = _intersection(a, b, c, d)
            if meet is None:
                continue
            area = 0.5 * abs((c[0] - b[0]) * (meet[1] - b[1]) - (c[1] - b[1]) * (meet[0] - b[0]))
            if area < best_area:
                best, best_area, best_point = i, area, meet
        if best < 0:
            break
        poly[best] = best_point
        del poly[(best + 1) % len(poly)]
    return np.array(poly)


def _intersection(a, b, c, d):
    """Where the line a→b extended beyond b meets the line d→c extended beyond c (None when
    they do not converge on that side)."""
    r, s = b - a, c - d
    cross = r[0] * s[1] - r[1] * s[0]
    if abs(cross) < 1e-12:
        return None
    t = ((d[0] - a[0]) * s[1] - (d[1] - a[1]) * s[0]) / cross
    u = ((d[0] - a[0]) * r[1] - (d[1] - a[1]) * r[0]) / cross
    if t < 1.0 or u < 1.0:
        return None
    return a + t * r


def _twist_band(swing: np.ndarray, twist: np.ndarray) -> tuple[float, float, np.ndarray]:
    """The narrowest band ``lo + g·s <= twist <= hi + g·s`` holding every point (a linear
    programme in ``lo, hi, g``); a plain interval when the programme fails."""
    plain = (float(twist.min()), float(twist.max()), np.zeros(2))
    if twist.size < 4 or plain[1] - plain[0] < 1e-9:
        return plain
    from scipy.optimize import linprog

    n = twist.size
    ones, zeros = np.ones((n, 1)), np.zeros((n, 1))
    # variables lo, hi, g1, g2: lo + g·s - twist <= 0 and twist - hi - g·s <= 0
    a_ub = np.vstack([np.hstack([ones, zeros, swing]), np.hstack([zeros, -ones, -swing])])
    b_ub = np.concatenate([twist, -twist])
    result = linprog([-1.0, 1.0, 0.0, 0.0], A_ub=a_ub, b_ub=b_ub, bounds=[(None, None)] * 4, method="highs")
    if not result.success or result.x[1] - result.x[0] >= plain[1] - plain[0]:
        return plain
    lo, hi, g1, g2 = result.x
    return float(lo), float(hi), np.array([g1, g2])


def _swing_twist_block(bone, e1, e2, t0, t_lo, t_hi, slope, polygon) -> np.ndarray:
    """``bone(3) e1(3) e2(3) t0 lo hi g(2) K``, the K corners ``(x, y)``, then per edge its
    outward normal and offset ``(nx, ny, h)`` (``n·s <= h`` inside)."""
    k = len(polygon)
    edges = []
    for i in range(k):
        a, b = polygon[i], polygon[(i + 1) % k]
        normal = np.array([b[1] - a[1], -(b[0] - a[0])])  # CCW polygon: outward is to the right
        length = np.linalg.norm(normal)
        normal = normal / length if length > 0 else np.array([1.0, 0.0])
        edges.append([normal[0], normal[1], float(normal @ a)])
    return np.concatenate([bone, e1, e2, [t0, t_lo, t_hi], slope, [k], polygon.ravel(),
                           np.array(edges).ravel()]).astype(np.float64)


def _read_json(path: str | Path) -> dict:
    try:
        document = json.loads(Path(path).read_text(encoding="utf-8"))
    except OSError as err:
        raise RangeFileError(f"{path}: cannot read ({err.strerror or err})") from None
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise RangeFileError(f"{path}: not valid JSON ({err})") from None
    if not isinstance(document, dict):
        raise RangeFileError(f"{path}: expected a JSON object")
    return document


def _pair(value, path, field: str) -> tuple[float, float]:
    ok = (
        isinstance(value, list)
        and len(value) == 2
        and all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in value)
    )
    if not ok or value[0] > value[1]:
        raise RangeFileError(f"{path}: {field} must be [lo, hi] with finite numbers and lo <= hi")
    return float(value[0]), float(value[1])


# --- compiled kernels ------------------------------------------------------------------------

@numba.njit(cache=True, nogil=True)
def _decompose(w, x, y, z, data, at):
    """Swing chart ``(s1, s2)`` and twist (degrees, in [-180, 180)) of the rotation ``(w, x, y, z)``
    about the bone ``data[at:at+3]``, chart axes ``data[at+3:at+9]``."""
    b0, b1, b2 = data[at], data[at + 1], data[at + 2]
    p = x * b0 + y * b1 + z * b2
    n = np.sqrt(w * w + p * p)
    if n < 1e-12:  # a half-turn swing: the twist is undefined, call it none
        tw, tx, ty, tz = 1.0, 0.0, 0.0, 0.0
        twist = 0.0
    else:
        tw, tx, ty, tz = w / n, p / n * b0, p / n * b1, p / n * b2
        twist = wrap180(2.0 * np.arctan2(p, w) * _DEG)
    # swing = q ⊗ conj(twist)
    sw, sx, sy, sz = qmul(w, x, y, z, tw, -tx, -ty, -tz)
    if sw < 0.0:
        sw, sx, sy, sz = -sw, -sx, -sy, -sz
    norm = np.sqrt(sx * sx + sy * sy + sz * sz)
    if norm < 1e-15:
        return 0.0, 0.0, twist
    angle = 2.0 * np.arctan2(norm, sw) * _DEG / norm
    s1 = angle * (sx * data[at + 3] + sy * data[at + 4] + sz * data[at + 5])
    s2 = angle * (sx * data[at + 6] + sy * data[at + 7] + sz * data[at + 8])
    return s1, s2, twist


@numba.njit(cache=True, nogil=True)
def _compose(s1, s2, twist, data, at):
    """The rotation of swing chart ``(s1, s2)`` and twist (degrees): ``swing ⊗ twist``."""
    angle = np.sqrt(s1 * s1 + s2 * s2)
    if angle < 1e-15:
        sw, sx, sy, sz = 1.0, 0.0, 0.0, 0.0
    else:
        half = 0.5 * angle * _RAD
        k = np.sin(half) / angle
        sw = np.cos(half)
        sx = k * (s1 * data[at + 3] + s2 * data[at + 6])
        sy = k * (s1 * data[at + 4] + s2 * data[at + 7])
        sz = k * (s1 * data[at + 5] + s2 * data[at + 8])
    half = 0.5 * twist * _RAD
    s = np.sin(half)
    w, x, y, z = qmul(sw, sx, sy, sz, np.cos(half), s * data[at], s * data[at + 1], s * data[at + 2])
    return qnormalise(w, x, y, z)


@numba.njit(cache=True, nogil=True)
def _polygon_excess(s1, s2, data, at):
    """The largest edge violation ``n·s - h`` (≤ 0 inside) and that edge's index."""
    k = int(data[at + 14])
    edges = at + _SWING_HEADER + 2 * k
    worst, worst_k = -np.inf, 0
    for e in range(k):
        v = data[edges + 3 * e] * s1 + data[edges + 3 * e + 1] * s2 - data[edges + 3 * e + 2]
        if v > worst:
            worst, worst_k = v, e
    return worst, worst_k


@numba.njit(cache=True, nogil=True)
def _nearest_on_polygon(s1, s2, data, at):
    """The point of the polygon's boundary nearest ``(s1, s2)``."""
    k = int(data[at + 14])
    corners = at + _SWING_HEADER
    best, b1, b2 = np.inf, s1, s2
    for e in range(k):
        ax, ay = data[corners + 2 * e], data[corners + 2 * e + 1]
        f = (e + 1) % k
        bx, by = data[corners + 2 * f], data[corners + 2 * f + 1]
        dx, dy = bx - ax, by - ay
        length2 = dx * dx + dy * dy
        t = 0.0 if length2 <= 0.0 else min(1.0, max(0.0, ((s1 - ax) * dx + (s2 - ay) * dy) / length2))
        px, py = ax + t * dx, ay + t * dy
        d = (px - s1) ** 2 + (py - s2) ** 2
        if d < best:
            best, b1, b2 = d, px, py
    return b1, b2


@numba.njit(cache=True, nogil=True)
def _band(s1, s2, data, at):
    """The twist band's bounds (relative to its centre) at swing ``(s1, s2)``."""
    shift = data[at + 12] * s1 + data[at + 13] * s2
    return data[at + 10] + shift, data[at + 11] + shift


@numba.njit(cache=True, nogil=True)
def _wrap360(a):
    return a - 360.0 * np.floor(a / 360.0)


@numba.njit(cache=True, nogil=True)
def _arc_inside(v, lo, width, slack):
    return width >= 360.0 or _wrap360(v - lo) <= width + slack


@numba.njit(cache=True, nogil=True)
def _arc_clip(v, lo, width):
    """``v`` if inside the arc, else its nearer end (degrees in [-180, 180))."""
    if _arc_inside(v, lo, width, 0.0):
        return v
    past = _wrap360(v - lo) - width  # how far beyond the upper end, going up
    before = 360.0 - _wrap360(v - lo)  # how far below the lower end
    return wrap180(lo + width) if past <= before else wrap180(lo)


@numba.njit(cache=True, nogil=True)
def joint_inside(q, j, kinds, cstart, chstart, axes, lkinds, lstart, ldata, slack):
    """Whether joint ``j`` of posture ``q`` lies inside its region, or within ``slack`` degrees
    of it. A projection lands exactly on a bound, so the kernels test with no slack (a posture
    they keep then also passes after channels' rounding), reports with ``TOLERANCE_DEG``."""
    region = lkinds[j]
    if region == FREE:
        return True
    at, a = lstart[j], cstart[j]
    if region == SWING_TWIST:
        s1, s2, twist = _decompose(q[a], q[a + 1], q[a + 2], q[a + 3], ldata, at)
        excess, _ = _polygon_excess(s1, s2, ldata, at)
        if excess > slack:
            return False
        lo, hi = _band(s1, s2, ldata, at)
        rel = wrap180(twist - ldata[at + 9])
        return hi - lo >= 360.0 or (lo - slack <= rel <= hi + slack)
    if region == ARC:
        for c in range(cstart[j + 1] - a):
            if not _arc_inside(q[a + c], ldata[at + 2 * c], ldata[at + 2 * c + 1], slack):
                return False
        return True
    return _box_distance(q, j, kinds, cstart, chstart, axes, ldata, at, np.empty(3)) <= slack


@numba.njit(cache=True, nogil=True)
def _box_distance(q, j, kinds, cstart, chstart, axes, ldata, at, best):
    """How far (summed channel degrees) joint ``j``'s best encoding lies outside its Euler box;
    ``best`` receives that encoding clipped into the box."""
    first = chstart[j]
    a = cstart[j]
    near = np.empty(chstart[-1])
    enc = np.empty(chstart[-1])
    for c in range(3):
        near[first + c] = 0.5 * (ldata[at + c] + ldata[at + 3 + c])
    # the encoding nearest the box's middle, both branches through to_channels' choice
    least = np.inf
    for branch in range(2):
        w, x, y, z = q[a], q[a + 1], q[a + 2], q[a + 3]
        _joint_channels(w, x, y, z, first, axes, near, enc)
        if branch == 1:
            enc[first] += 180.0
            enc[first + 1] = 180.0 - enc[first + 1]
            enc[first + 2] += 180.0
        outside = 0.0
        for c in range(3):
            v = enc[first + c]
            v += 360.0 * np.round((near[first + c] - v) / 360.0)
            lo, hi = ldata[at + c], ldata[at + 3 + c]
            clipped = min(hi, max(lo, v))
            outside += abs(clipped - v)
            enc[first + c] = clipped
        if outside < least:
            least = outside
            for c in range(3):
                best[c] = enc[first + c]
    return least


@numba.njit(cache=True, nogil=True)
def _joint_channels(w, x, y, z, first, axes, near, out):
    """A ball's three channels nearest ``near`` (through :func:`~.posture.to_channels`)."""
    kinds1 = np.zeros(1, dtype=np.int64)
    cstart1 = np.array([0, 4], dtype=np.int64)
    chstart1 = np.array([0, 3], dtype=np.int64)
    coords = np.array([w, x, y, z])
    near1 = near[first:first + 3].copy()
    axes1 = axes[first:first + 3].copy()
    one = np.empty(3)
    to_channels(coords, near1, kinds1, cstart1, chstart1, axes1, one)
    for c in range(3):
        out[first + c] = one[c]


@numba.njit(cache=True, nogil=True)
def project_joint(q, j, kinds, cstart, chstart, axes, lkinds, lstart, ldata):
    """Move joint ``j`` of ``q`` into its region (in place); returns whether it moved. A swing
    outside its polygon goes to the polygon's nearest point, then the twist into its band."""
    region = lkinds[j]
    if region == FREE:
        return False
    at, a = lstart[j], cstart[j]
    if region == SWING_TWIST:
        s1, s2, twist = _decompose(q[a], q[a + 1], q[a + 2], q[a + 3], ldata, at)
        moved = False
        excess, _ = _polygon_excess(s1, s2, ldata, at)
        if excess > 0.0:
            s1, s2 = _nearest_on_polygon(s1, s2, ldata, at)
            moved = True
        lo, hi = _band(s1, s2, ldata, at)
        center = ldata[at + 9]
        rel = wrap180(twist - center)
        if hi - lo < 360.0 and not (lo <= rel <= hi):
            # the nearer bound, going round the circle
            below, above = wrap180(lo - rel), wrap180(rel - hi)
            rel = lo if abs(below) <= abs(above) else hi
            moved = True
        if moved:
            q[a], q[a + 1], q[a + 2], q[a + 3] = _compose(s1, s2, rel + center, ldata, at)
        return moved
    if region == ARC:
        moved = False
        for c in range(cstart[j + 1] - a):
            v = _arc_clip(q[a + c], ldata[at + 2 * c], ldata[at + 2 * c + 1])
            if v != q[a + c]:
                q[a + c] = v
                moved = True
        return moved
    best = np.empty(3)
    if _box_distance(q, j, kinds, cstart, chstart, axes, ldata, at, best) <= 0.0:
        return False
    dofs = np.zeros(chstart[-1])
    for c in range(3):
        dofs[chstart[j] + c] = best[c]
    out = np.empty(cstart[-1])
    from_channels(dofs, kinds, cstart, chstart, axes, out)
    for c in range(4):
        q[a + c] = out[a + c]
    return True


@numba.njit(cache=True, nogil=True)
def excess(q, kinds, cstart, chstart, axes, lkinds, lstart, ldata, out):
    """Per joint into ``out``, the angle (degrees) by which its rotation lies outside its region:
    its rotation angle from where :func:`project_joint` puts it, the region's nearest rotation
    (0 inside). Returns the joint of the largest, -1 when every joint is inside."""
    inside = q.copy()
    worst, joint = 0.0, -1
    for j in range(kinds.shape[0]):
        out[j] = joint_angle(q, inside, j, kinds, cstart) if project_joint(inside, j, kinds, cstart, chstart, axes,
                                                                         lkinds, lstart, ldata) else 0.0
        if out[j] <= TOLERANCE_DEG:  # on the boundary, to rounding: inside, as containment says
            out[j] = 0.0
        if out[j] > worst:
            worst, joint = out[j], j
    return joint


@numba.njit(cache=True, nogil=True)
def project(q, kinds, cstart, chstart, axes, lkinds, lstart, ldata):
    """Every joint of ``q`` into its region (in place); returns whether any moved."""
    moved = False
    for j in range(kinds.shape[0]):
        if project_joint(q, j, kinds, cstart, chstart, axes, lkinds, lstart, ldata):
            moved = True
    return moved


@numba.njit(cache=True, nogil=True)
def _bound_value(w, x, y, z, ldata, at, bound):
    """A swing-twist region's bound as a function (≤ 0 inside): edge ``bound`` of the polygon
    (``n·s - h``), or for ``bound`` = -1 / -2 the twist's lower / upper bound."""
    s1, s2, twist = _decompose(w, x, y, z, ldata, at)
    if bound >= 0:
        k = int(ldata[at + 14])
        e = at + _SWING_HEADER + 2 * k + 3 * bound
        return ldata[e] * s1 + ldata[e + 1] * s2 - ldata[e + 2]
    lo, hi = _band(s1, s2, ldata, at)
    rel = wrap180(twist - ldata[at + 9])
    return lo - rel if bound == -1 else rel - hi


@numba.njit(cache=True, nogil=True)
def boundary_normals(q, j, kinds, cstart, lkinds, lstart, ldata, slack, out):
    """Outward normals (parent-frame rotation vectors, unit) of the bounds joint ``j`` of ``q``
    rests on, within ``slack`` degrees, into the rows of ``out`` (3, 3); returns their count
    (up to two polygon edges at a corner, and the twist). A normal is the gradient of its
    bound's function under a turn ``exp(ω) ⊗ q`` of the joint in its parent's frame, by finite
    differences: the chart is far from flat at large swings, and the twist band's slope ties
    the twist bound to the swing. Hinges and Euler boxes are handled per channel by the caller
    (:func:`hinge_pressed`); they give none here."""
    if lkinds[j] != SWING_TWIST:
        return 0
    at, a = lstart[j], cstart[j]
    w, x, y, z = q[a], q[a + 1], q[a + 2], q[a + 3]
    s1, s2, twist = _decompose(w, x, y, z, ldata, at)
    bounds = np.empty(3, dtype=np.int64)
    count = 0
    k = int(ldata[at + 14])
    edges = at + _SWING_HEADER + 2 * k
    for edge in range(k):
        e = edges + 3 * edge
        if ldata[e] * s1 + ldata[e + 1] * s2 - ldata[e + 2] > -slack and count < 2:
            bounds[count] = edge
            count += 1
    lo, hi = _band(s1, s2, ldata, at)
    if hi - lo < 360.0:
        rel = wrap180(twist - ldata[at + 9])
        if rel >= hi - slack:
            bounds[count] = -2
            count += 1
        elif rel <= lo + slack:
            bounds[count] = -1
            count += 1
    step = 1e-6  # radians
    s = np.sin(0.5 * step)
    c = np.cos(0.5 * step)
    for m in range(count):
        base = _bound_value(w, x, y, z, ldata, at, bounds[m])
        length = 0.0
        for i in range(3):
            ex = s if i == 0 else 0.0
            ey = s if i == 1 else 0.0
            ez = s if i == 2 else 0.0
            pw, px, py, pz = qmul(c, ex, ey, ez, w, x, y, z)
            g = (_bound_value(pw, px, py, pz, ldata, at, bounds[m]) - base) / step
            out[m, i] = g
            length += g * g
        length = np.sqrt(length)
        for i in range(3):
            out[m, i] = out[m, i] / length if length > 0.0 else 0.0
    return count


@numba.njit(cache=True, nogil=True)
def hinge_pressed(q, j, c, kinds, cstart, lkinds, lstart, ldata, slack):
    """For channel ``c`` (0-based within the joint) of hinge joint ``j``: +1 when it rests on its
    arc's upper end, -1 on its lower end, 0 otherwise."""
    if lkinds[j] != ARC:
        return 0
    at = lstart[j] + 2 * c
    lo, width = ldata[at], ldata[at + 1]
    if width >= 360.0:
        return 0
    offset = _wrap360(q[cstart[j] + c] - lo)
    if offset > 180.0 + 0.5 * width:  # just below the lower end, going round
        offset -= 360.0
    if offset >= width - slack:
        return 1
    if offset <= slack:
        return -1
    return 0


@numba.njit(cache=True, nogil=True)
def on_boundary(q, kinds, cstart, lkinds, lstart, ldata, slack):
    """Whether any joint of ``q`` rests on a bound of its region (within ``slack`` degrees)."""
    normals = np.empty((3, 3))
    for j in range(kinds.shape[0]):
        if lkinds[j] == SWING_TWIST:
            if boundary_normals(q, j, kinds, cstart, lkinds, lstart, ldata, slack, normals) > 0:
                return True
        elif lkinds[j] == ARC:
            for c in range(cstart[j + 1] - cstart[j]):
                if ldata[lstart[j] + 2 * c + 1] > 0.0 and \
                        hinge_pressed(q, j, c, kinds, cstart, lkinds, lstart, ldata, slack) != 0:
                    return True
    return False


@numba.njit(cache=True, nogil=True)
def _centers(lkinds, lstart, ldata, kinds, cstart, chstart, axes, out):
    """A posture with each joint at the middle of its region (its swing polygon's centroid of
    corners and the band's middle there, an arc's middle, a box's middle)."""
    dofs = np.zeros(chstart[-1])
    from_channels(dofs, kinds, cstart, chstart, axes, out)
    for j in range(kinds.shape[0]):
        at, a = lstart[j], cstart[j]
        region = lkinds[j]
        if region == SWING_TWIST:
            k = int(ldata[at + 14])
            s1 = s2 = 0.0
            for e in range(k):
                s1 += ldata[at + _SWING_HEADER + 2 * e] / k
                s2 += ldata[at + _SWING_HEADER + 2 * e + 1] / k
            lo, hi = _band(s1, s2, ldata, at)
            out[a], out[a + 1], out[a + 2], out[a + 3] = _compose(s1, s2, 0.5 * (lo + hi) + ldata[at + 9], ldata, at)
        elif region == ARC:
            for c in range(cstart[j + 1] - a):
                out[a + c] = wrap180(ldata[at + 2 * c] + 0.5 * min(360.0, ldata[at + 2 * c + 1]))
        elif region == EULER_BOX:
            for c in range(3):
                dofs[chstart[j] + c] = 0.5 * (ldata[at + c] + ldata[at + 3 + c])
            one = np.empty(cstart[-1])
            from_channels(dofs, kinds, cstart, chstart, axes, one)
            for c in range(4):
                out[a + c] = one[a + c]


@numba.njit(cache=True, nogil=True)
def _compose_batch(chart, twist, block, out):
    for r in range(chart.shape[0]):
        out[r, 0], out[r, 1], out[r, 2], out[r, 3] = _compose(chart[r, 0], chart[r, 1], twist[r], block, 0)


@numba.njit(cache=True, nogil=True)
def _contains_batch(coords, kinds, cstart, chstart, axes, lkinds, lstart, ldata, out):
    for r in range(coords.shape[0]):
        for j in range(kinds.shape[0]):
            out[r, j] = joint_inside(coords[r], j, kinds, cstart, chstart, axes, lkinds, lstart, ldata, TOLERANCE_DEG)
