"""A trained limb model: the limb, its posture space, posture map, joint regions, FK table and
reach grid.

:func:`train_model` is the whole training pipeline (BVH files → model); :mod:`.model_file`
stores a model on disk. Clips are read as rotations (:mod:`.posture`), so clips in other Euler
orders, branches or windings train the same map, and clips of actors whose bones differ are
replayed on the model's one skeleton: the first file's, or the one named by ``skeleton_from``.
"""
from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np

from .bvh import BVHError, read_bvh
from .expected import neuron_density
from .limits import DofRanges, JointLimits, bone_axes
from .posture import PostureSpace
from .posture_map import PostureMap, UPMParams, audit, train_upm
from .rotations import matrix_to_quaternion_wxyz
from .skeleton import BONE_SCALE_WARNING, BONE_TURN_WARNING_DEG, Limb
from .workspace import Workspace


# The joint regions are widened by half the map radius: a rotation that close to the data is
# one the map cannot tell from it (on CMU 131, walking trained and the hop held out, this keeps
# every joint's held-out share outside at or below an Euler box's while limiting more).
LIMIT_MARGIN = 0.5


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
    def of(cls, limb: Limb, space: PostureSpace, coords: np.ndarray) -> "FKTable":
        local = space.local_rotations(coords)
        frames = local[..., 0, :, :]
        for i in range(1, limb.n_joints):
            frames = frames @ local[..., i, :, :]
        return cls(limb.forward_local(local), space.quaternions(coords), matrix_to_quaternion_wxyz(frames))

    @property
    def end_effectors(self) -> np.ndarray:
        return self.positions[:, -1, :]


@dataclass(frozen=True)
class ClipInfo:
    name: str
    frames: int
    sha256: str
    bone_scale: float = 1.0  # the clip's limb length over the model's

    def to_dict(self) -> dict:
        return {"name": self.name, "frames": self.frames, "sha256": self.sha256, "bone_scale": self.bone_scale}


@dataclass(frozen=True)
class MotionRates:
    """How fast the training motion moves, frame to frame (for tracking, :mod:`.tracking`).

    ``joint_step``: per joint, the 99th percentile of its rotation angle between consecutive
    training frames (degrees); ``end_effector_step``: the median end-effector travel between
    consecutive frames (model units). Their ratio, joint rotation per unit of end-effector
    travel, does not depend on the capture's frame rate. ``inner_step``: the 99th percentile of
    the largest inner-joint (knee, elbow, ...) travel between consecutive frames (model units).
    """

    joint_step: np.ndarray  # (n_joints,)
    end_effector_step: float
    inner_step: float

    @classmethod
    def of(cls, limb: Limb, space: PostureSpace, coords: np.ndarray, clip_frames: list[int]) -> "MotionRates":
        steps, travel, inner, start = [], [], [], 0
        positions = limb.forward_local(space.local_rotations(coords))
        for frames in clip_frames:
            clip, where = coords[start:start + frames], positions[start:start + frames]
            start += frames
            if len(clip) < 2:
                continue
            steps.append(space.joint_angles(clip[:-1], clip[1:]))
            moved = np.linalg.norm(np.diff(where, axis=0), axis=-1)  # (frames - 1, joints + 1)
            travel.append(moved[:, -1])
            inner.append(moved[:, 1:-1].max(axis=1) if limb.n_joints > 1 else moved[:, -1])
        if not steps:
            return cls.fallback(limb, 10.0)
        joint_step = np.percentile(np.vstack(steps), 99, axis=0)
        floor = 1e-4 * limb.limb_length
        ee = float(np.median(np.concatenate(travel)))
        return cls(np.maximum(joint_step, 0.05), max(ee, floor),
                   max(float(np.percentile(np.concatenate(inner), 99)), floor))

    @classmethod
    def fallback(cls, limb: Limb, radius: float) -> "MotionRates":
        """For a model trained on single frames: a quarter of the map radius per frame for a
        travel of 1 % of the limb."""
        return cls(np.full(limb.n_joints, radius / 4.0), 0.01 * limb.limb_length, 0.02 * limb.limb_length)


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
    space: PostureSpace
    posture_map: PostureMap
    limits: JointLimits
    ranges: DofRanges  # the box of the reported encodings, for display
    fk_table: FKTable
    workspace: Workspace
    clips: tuple[ClipInfo, ...]
    audit: dict = field(default_factory=dict)
    motion: MotionRates | None = None
    source: DataSource = DataSource()
    # Per neuron, how many training postures it stands for (:func:`~.expected.neuron_density`);
    # None for a file written before densities were kept (every neuron then counts as one).
    density: np.ndarray | None = None
    # The training postures themselves (coordinates, float32), for ``iik eval``'s database peers;
    # None when the file holds none.
    training_postures: np.ndarray | None = None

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

    @cached_property
    def neuron_dofs(self) -> np.ndarray:
        """Every neuron's posture as channel values, the encoding nearest the reference posture
        (what an unrefined answer reports)."""
        return self.space.to_channels(self.posture_map.weights)

    def training_info(self) -> dict:
        return {
            "parameters": self.posture_map.params.to_dict(),
            "clips": [c.to_dict() for c in self.clips],
            "audit": dict(self.audit),
            "dof_ranges_source": self.ranges.source,
            "joint_limits_source": self.limits.source,
            "reference_dofs": self.space.reference.tolist(),
        }


@dataclass(frozen=True)
class TrainingData:
    """The model's limb and the training postures (coordinates of its posture space), read from
    BVH files of one chain."""

    limb: Limb
    coords: np.ndarray
    clips: tuple[ClipInfo, ...]
    warnings: tuple[str, ...] = ()

    @property
    def frames(self) -> int:
        return int(self.coords.shape[0])


def load_training_data(paths: list[str | Path], chain: list[str], end_effector: str,
                       skeleton_from: str | Path | None = None) -> TrainingData:
    """Read every file as rotations of the chain, replayed on one skeleton: ``skeleton_from``'s
    when given, else the first file's. A clip in another Euler order is converted; a clip whose
    bones differ is accepted (its bone scale is reported, and named in ``warnings`` past
    ``BONE_SCALE_WARNING``); a joint of another kind is refused (:meth:`Limb.transfer_to`)."""
    if not paths:
        raise BVHError("no training file given")
    model_limb = None
    if skeleton_from is not None:
        model_limb = Limb.from_motion(read_bvh(skeleton_from), chain, end_effector)
    blocks, clips, warnings = [], [], []
    for path in paths:
        motion = read_bvh(path)
        this = Limb.from_motion(motion, chain, end_effector)
        if model_limb is None:
            model_limb = this
        scale = this.transfer_to(model_limb, str(path))
        turned = float(this.bone_turns(model_limb).max()) if this.n_joints else 0.0
        if abs(scale - 1.0) > BONE_SCALE_WARNING:
            warnings.append(f"{path}: its limb is {scale:.2f} times the model's ({this.limb_length:.4g} against "
                            f"{model_limb.limb_length:.4g}): another actor's rotations, replayed on the model's bones")
        if turned > BONE_TURN_WARNING_DEG:
            warnings.append(f"{path}: a bone's rest direction differs from the model's by {turned:.0f}°: its "
                            "rotations may not mean the same posture on the model's skeleton (another rest pose?)")
        blocks.append(this.space.from_channels(this.raw_dofs(motion)))
        clips.append(ClipInfo(Path(path).name, motion.n_frames, motion.sha256, round(float(scale), 6)))
    coords = np.vstack(blocks)
    if coords.shape[0] == 0:
        raise BVHError(f"{paths[0]}: the training files hold no frame")
    return TrainingData(model_limb, coords, tuple(clips), tuple(warnings))


def train_model(
    skeleton: str,
    limb_name: str,
    data: TrainingData,
    params: UPMParams = UPMParams(),
    range_override: str | Path | None = None,
    progress: bool | None = None,
    source: DataSource = DataSource(),
) -> IKModel:
    limb = data.limb
    space = limb.space
    space = space.with_reference(space.reference_of(data.coords))
    posture_map = train_upm(data.coords, space, params, progress=progress)
    limits = JointLimits.learn(space, bone_axes(limb.offsets, limb.end_offset), data.coords,
                               LIMIT_MARGIN * params.radius)
    reported = space.to_channels(data.coords)
    ranges = DofRanges.from_data(reported)
    if range_override is not None:
        limits = limits.with_override(range_override, space, limb.joint_names, limb.channels, ranges)
        ranges = DofRanges(ranges.lo, ranges.hi, limits.source)
    return IKModel(
        skeleton=skeleton,
        limb_name=limb_name,
        limb=limb,
        space=space,
        posture_map=posture_map,
        limits=limits,
        ranges=ranges,
        fk_table=FKTable.of(limb, space, posture_map.weights),
        workspace=Workspace.build(limb, space, limits, data.coords, seed=params.seed),
        clips=data.clips,
        audit=audit(posture_map, data.coords, space),
        motion=MotionRates.of(limb, space, data.coords, [c.frames for c in data.clips]),
        source=source.check(),
        density=neuron_density(posture_map.weights, data.coords, space.kinds, space.coord_start),
        training_postures=np.ascontiguousarray(data.coords, dtype=np.float32),
    )


def file_sha256(path: str | Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()
