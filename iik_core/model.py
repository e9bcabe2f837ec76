"""A trained limb model: the limb, its posture map, DOF table, FK table and reach grid.

:func:`train_model` is the whole training pipeline (BVH files → model); :mod:`.model_file`
stores a model on disk.
"""
from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .bvh import BVHError, read_bvh
from .limits import DofRanges
from .posture_map import PostureMap, UPMParams, audit, train_upm
from .rotations import matrix_to_quaternion_wxyz
from .skeleton import Limb
from .workspace import Workspace


@dataclass(frozen=True)
class FKTable:
    """Every neuron's limb-space joint positions (end effector last), local joint quaternions and
    end-effector orientation.

    The end-effector frame is the last chain joint's limb-space rotation (the product of every
    chain joint's local rotation): the foot of a leg ending at the toe, the hand of a chain
    ending past the wrist, the forearm of an arm ending at the wrist.
    """

    positions: np.ndarray  # (n_neurons, n_joints + 1, 3)
    quaternions: np.ndarray  # (n_neurons, n_joints, 4) w, x, y, z
    orientations: np.ndarray  # (n_neurons, 4) w, x, y, z, w >= 0

    @classmethod
    def of(cls, limb: Limb, postures: np.ndarray) -> "FKTable":
        local = limb.local_rotations(postures)
        return cls(limb.forward(postures), matrix_to_quaternion_wxyz(local),
                   matrix_to_quaternion_wxyz(limb.end_frames(postures)))

    @property
    def end_effectors(self) -> np.ndarray:
        return self.positions[:, -1, :]


@dataclass(frozen=True)
class ClipInfo:
    name: str
    frames: int
    sha256: str

    def to_dict(self) -> dict:
        return {"name": self.name, "frames": self.frames, "sha256": self.sha256}


@dataclass(frozen=True)
class MotionRates:
    """How fast the training motion moves, frame to frame (for tracking, :mod:`.tracking`).

    ``dof_step``: per DOF, the 99th percentile of its change between consecutive training frames
    (degrees); ``end_effector_step``: the median end-effector travel between consecutive frames
    (model units). Their ratio, joint change per unit of end-effector travel, does not depend on
    the capture's frame rate. ``inner_step``: the 99th percentile of the largest inner-joint
    (knee, elbow, ...) travel between consecutive frames (model units).
    """

    dof_step: np.ndarray  # (dof,)
    end_effector_step: float
    inner_step: float

    @classmethod
    def of(cls, limb: Limb, postures: np.ndarray, clip_frames: list[int]) -> "MotionRates":
        steps, travel, inner, start = [], [], [], 0
        for frames in clip_frames:
            clip = postures[start : start + frames]
            start += frames
            if len(clip) < 2:
                continue
            steps.append(np.abs(np.diff(clip, axis=0)))
            moved = np.linalg.norm(np.diff(limb.forward(clip), axis=0), axis=-1)  # (frames - 1, joints + 1)
            travel.append(moved[:, -1])
            inner.append(moved[:, 1:-1].max(axis=1) if limb.n_joints > 1 else moved[:, -1])
        if not steps:
            return cls.fallback(limb, 10.0)
        dof_step = np.percentile(np.vstack(steps), 99, axis=0)
        floor = 1e-4 * limb.limb_length
        ee = float(np.median(np.concatenate(travel)))
        return cls(np.maximum(dof_step, 0.05), max(ee, floor), max(float(np.percentile(np.concatenate(inner), 99)), floor))

    @classmethod
    def fallback(cls, limb: Limb, radius: float) -> "MotionRates":
        """For models trained before the rates were stored: a quarter of the map radius per
        frame for a travel of 1 % of the limb."""
        return cls(np.full(limb.dof, radius / 4.0), 0.01 * limb.limb_length, 0.02 * limb.limb_length)


AXES = ("+X", "-X", "+Y", "-Y", "+Z", "-Z")


@dataclass(frozen=True)
class DataSource:
    """What the training data's numbers mean, as its provider states it: BVH files record no units
    and no axes. Given at training (``iik train --units ... --up ... --forward ...``); every field
    may be unknown (None). BVH is right-handed, so the character's right is forward × up.
    """

    units: str | None = None  # e.g. "metres", "centimetres"
    metres_per_unit: float | None = None
    up: str | None = None  # one of AXES
    forward: str | None = None  # the way the character faces at rest
    data: str | None = None  # where the data comes from

    @property
    def given(self) -> bool:
        return any(v is not None for v in (self.units, self.metres_per_unit, self.up, self.forward, self.data))

    @property
    def right(self) -> str | None:
        if self.up is None or self.forward is None:
            return None
        vector = np.cross(_axis_vector(self.forward), _axis_vector(self.up))
        return next((a for a in AXES if np.array_equal(_axis_vector(a), vector)), None)

    def to_dict(self) -> dict:
        return {"units": self.units, "metres_per_unit": self.metres_per_unit, "up": self.up,
                "forward": self.forward, "data": self.data}

    @classmethod
    def from_dict(cls, d: dict) -> "DataSource":
        return cls(d.get("units"), d.get("metres_per_unit"), d.get("up"), d.get("forward"), d.get("data"))

    def check(self) -> "DataSource":
        """ValueError naming the field for an axis that is not one of AXES, a non-positive scale,
        or up and forward on one line."""
        for name in ("up", "forward"):
            value = getattr(self, name)
            if value is not None and value not in AXES:
                raise ValueError(f"--{name} must be one of {', '.join(AXES)}, got {value!r}")
        if self.metres_per_unit is not None and not (self.metres_per_unit > 0 and np.isfinite(self.metres_per_unit)):
            raise ValueError(f"--metres-per-unit must be a positive number, got {self.metres_per_unit}")
        if self.up is not None and self.forward is not None and self.right is None:
            raise ValueError(f"--up {self.up} and --forward {self.forward} lie on one line; give two different axes")
        return self


def _axis_vector(axis: str) -> np.ndarray:
    v = np.zeros(3, dtype=int)
    v["XYZ".index(axis[1])] = 1 if axis[0] == "+" else -1
    return v


@dataclass(frozen=True)
class IKModel:
    skeleton: str
    limb_name: str
    limb: Limb
    posture_map: PostureMap
    ranges: DofRanges
    fk_table: FKTable
    workspace: Workspace
    clips: tuple[ClipInfo, ...]
    audit: dict = field(default_factory=dict)
    motion: MotionRates | None = None
    source: DataSource = DataSource()

    @property
    def motion_rates(self) -> MotionRates:
        return self.motion or MotionRates.fallback(self.limb, self.posture_map.params.radius)

    @property
    def model_id(self) -> str:
        return f"{self.skeleton}/{self.limb_name}"

    @property
    def default_tolerance(self) -> float:
        return 1e-4 * self.limb.limb_length

    @property
    def default_max_distance(self) -> float:
        return 0.05 * self.limb.limb_length

    def training_info(self) -> dict:
        return {
            "parameters": self.posture_map.params.to_dict(),
            "clips": [c.to_dict() for c in self.clips],
            "audit": dict(self.audit),
            "dof_ranges_source": self.ranges.source,
        }


@dataclass(frozen=True)
class TrainingData:
    """The limb and its continuous postures, read from one skeleton's BVH files."""

    limb: Limb
    postures: np.ndarray
    clips: tuple[ClipInfo, ...]


def load_training_data(paths: list[str | Path], chain: list[str], end_effector: str) -> TrainingData:
    """Read every file, check it matches the first one's chain, and gather continuous postures."""
    if not paths:
        raise BVHError("no training file given")
    limb, blocks, clips = None, [], []
    for path in paths:
        motion = read_bvh(path)
        this = Limb.from_motion(motion, chain, end_effector)
        if limb is None:
            limb = this
        else:
            limb.check_compatible(this, str(path))
        blocks.append(this.continuous_dofs(motion))
        clips.append(ClipInfo(Path(path).name, motion.n_frames, motion.sha256))
    postures = np.vstack(blocks)
    if postures.shape[0] == 0:
        raise BVHError(f"{paths[0]}: the training files hold no frame")
    return TrainingData(limb, postures, tuple(clips))


def train_model(
    skeleton: str,
    limb_name: str,
    data: TrainingData,
    params: UPMParams = UPMParams(),
    range_override: str | Path | None = None,
    progress: bool | None = None,
    source: DataSource = DataSource(),
) -> IKModel:
    posture_map = train_upm(data.postures, params, progress=progress)
    ranges = DofRanges.from_data(data.postures)
    if range_override is not None:
        ranges = ranges.with_override(range_override, data.limb)
    return IKModel(
        skeleton=skeleton,
        limb_name=limb_name,
        limb=data.limb,
        posture_map=posture_map,
        ranges=ranges,
        fk_table=FKTable.of(data.limb, posture_map.weights),
        workspace=Workspace.build(data.limb, ranges, data.postures, seed=params.seed),
        clips=data.clips,
        audit=audit(posture_map, data.postures),
        motion=MotionRates.of(data.limb, data.postures, [c.frames for c in data.clips]),
        source=source.check(),
    )


def file_sha256(path: str | Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()
