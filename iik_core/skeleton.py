"""Limbs: a chain of BVH joints to an end effector, its posture vector and forward kinematics.

Limb space (see the service contract): the frame of the first chain joint's parent, translated
so that the first chain joint is the origin. The first joint's own rotation is therefore part of
the limb's posture, its parent's rotation is not.

The posture of a limb is a rotation per joint; :mod:`.posture` turns the file's channel values
into rotations and back. What this module adds is the geometry: bones, forward kinematics, and
how two files' skeletons compare (:meth:`Limb.transfer_to`): rotations carry over between
skeletons whose bones differ in length, so clips of several actors train one model.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from .bvh import BVHError, Motion
from .posture import PostureSpace
from .rotations import axes_of, euler_to_matrix

END_SITE = "end-site"
BONE_SCALE_WARNING = 0.15  # a clip whose limb is this much longer or shorter than the model's is named
BONE_TURN_WARNING_DEG = 10.0  # ... and one whose bone directions differ by more than this


@dataclass(frozen=True)
class Limb:
    """A kinematic chain in limb space.

    ``offsets[i]`` is chain joint ``i``'s position in the frame of joint ``i - 1`` (``offsets[0]``
    is zero: the first joint is the origin), ``end_offset`` the end effector's in the last
    joint's frame.
    """

    joint_names: tuple[str, ...]
    channels: tuple[tuple[str, ...], ...]
    offsets: np.ndarray
    end_offset: np.ndarray
    end_effector: str  # name of the last joint's child joint, or END_SITE

    @classmethod
    def from_motion(cls, motion: Motion, chain: list[str] | tuple[str, ...], end_effector: str) -> "Limb":
        indices = [motion.joint_index(name) for name in chain]
        if not indices:
            raise BVHError(f"{motion.path}: the chain names no joint")
        for parent, child in zip(indices, indices[1:]):
            if motion.joints[child].parent != parent:
                raise BVHError(
                    f"{motion.path}: joint {motion.joints[child].name!r} is not a child of "
                    f"{motion.joints[parent].name!r}; a chain must follow the hierarchy"
                )
        last = motion.joints[indices[-1]]
        end_offset = _end_offset(motion, last, end_effector)
        if float(np.linalg.norm(end_offset)) <= 1e-9:
            label = f"{last.name}/{END_SITE}" if end_effector == END_SITE else end_effector
            raise BVHError(
                f"{motion.path}: end effector {label!r} sits on joint {last.name!r} (zero offset), so it has "
                "no position or direction of its own; extend the chain to a joint or End Site a bone length away"
            )
        offsets = [np.zeros(3)] + [_bone_offset(motion, i) for i in indices[1:]]
        channels = tuple(motion.joints[i].rotation_channels for i in indices)
        if sum(len(c) for c in channels) == 0:
            raise BVHError(f"{motion.path}: the chain {', '.join(chain)} has no rotation channel")
        return cls(
            joint_names=tuple(chain),
            channels=channels,
            offsets=np.array(offsets, dtype=float),
            end_offset=np.asarray(end_offset, dtype=float),
            end_effector=end_effector,
        )

    # --- shape of the posture vector -------------------------------------------------------
    @property
    def n_joints(self) -> int:
        return len(self.joint_names)

    @cached_property
    def axes(self) -> tuple[str, ...]:
        return tuple(axes_of(c) for c in self.channels)

    @cached_property
    def space(self) -> PostureSpace:
        """The chain's posture space (reference posture: the rest posture)."""
        return PostureSpace.of(self.channels)

    @cached_property
    def dof(self) -> int:
        return sum(len(c) for c in self.channels)

    @cached_property
    def dof_slices(self) -> tuple[slice, ...]:
        out, start = [], 0
        for c in self.channels:
            out.append(slice(start, start + len(c)))
            start += len(c)
        return tuple(out)

    @cached_property
    def bone_lengths(self) -> np.ndarray:
        return np.linalg.norm(np.vstack([self.offsets[1:], self.end_offset[None]]), axis=1)

    @cached_property
    def limb_length(self) -> float:
        return float(self.bone_lengths.sum())

    @property
    def end_effector_label(self) -> str:
        """``RightToe``, or ``RightAnkle/end-site`` for an End Site."""
        if self.end_effector == END_SITE:
            return f"{self.joint_names[-1]}/{END_SITE}"
        return self.end_effector

    # --- kinematics ------------------------------------------------------------------------
    def local_rotations(self, dofs: np.ndarray) -> np.ndarray:
        """``(..., dof)`` degrees → ``(..., n_joints, 3, 3)`` local joint rotations."""
        dofs = np.asarray(dofs, dtype=float)
        mats = [euler_to_matrix(dofs[..., s], ax) for s, ax in zip(self.dof_slices, self.axes)]
        return np.stack(mats, axis=-3)

    def end_frames(self, dofs: np.ndarray) -> np.ndarray:
        """The end-effector frame ``(..., 3, 3)``: the last chain joint's limb-space rotation."""
        local = self.local_rotations(dofs)
        frame = local[..., 0, :, :]
        for i in range(1, self.n_joints):
            frame = frame @ local[..., i, :, :]
        return frame

    def forward(self, dofs: np.ndarray) -> np.ndarray:
        """Limb-space positions ``(..., n_joints + 1, 3)``: chain joints, then the end effector."""
        return self.forward_local(self.local_rotations(dofs))

    def forward_local(self, local: np.ndarray) -> np.ndarray:
        """:meth:`forward` from local joint rotations ``(..., n_joints, 3, 3)``."""
        batch = local.shape[:-3]
        positions = np.zeros(batch + (self.n_joints + 1, 3))
        frame = np.broadcast_to(np.eye(3), batch + (3, 3))
        for i in range(self.n_joints):
            if i > 0:
                positions[..., i, :] = positions[..., i - 1, :] + frame @ self.offsets[i]
            frame = frame @ local[..., i, :, :]
        positions[..., -1, :] = positions[..., -2, :] + frame @ self.end_offset
        return positions

    # --- data ------------------------------------------------------------------------------
    def raw_dofs(self, motion: Motion) -> np.ndarray:
        """The chain's rotation channels per frame, as stored in the file ``(n_frames, dof)``."""
        columns = [motion.joint(name).rotation_columns for name in self.joint_names]
        return motion.frames[:, np.concatenate(columns)].astype(float)

    def continuous_dofs(self, motion: Motion) -> np.ndarray:
        """The chain's channel values per frame, each frame's encoding the one nearest the frame
        before (the first as the file has it): no turn or branch jumps, the same rotations
        (:meth:`PostureSpace.continuous`). For plots and for targets driven by a clip."""
        raw = self.raw_dofs(motion)
        if len(raw) == 0:
            return raw
        space = self.space.with_reference(raw[0])
        return space.continuous(space.from_channels(raw))

    def transfer_to(self, model: "Limb", path: str) -> float:
        """How this limb's rotations (read from ``path``) carry over to ``model``'s skeleton:
        returns the bone scale (this limb's length over the model's). BVHError when they cannot:
        a joint with another number of rotation channels, or a hinge about other axes (an Euler
        order of a ball joint may differ: its rotation is the same)."""
        for name, mine, theirs in zip(self.joint_names, self.channels, model.channels):
            if len(mine) != len(theirs):
                raise BVHError(f"{path}: joint {name!r} has {len(mine)} rotation channel(s) "
                               f"({', '.join(mine) or 'none'}), the model's {len(theirs)} ({', '.join(theirs) or 'none'}); "
                               "a joint's rotations carry over only between joints of the same kind")
            if len(mine) != 3 and mine != theirs:
                raise BVHError(f"{path}: hinge joint {name!r} turns about {', '.join(mine)}, the model's about "
                               f"{', '.join(theirs)}")
        return self.limb_length / max(model.limb_length, 1e-300)

    def replay(self, source: "Limb", dofs: np.ndarray) -> np.ndarray:
        """Limb-space positions ``(frames, n_joints + 1, 3)`` of this limb's bones turned by the
        rotations that ``source``'s channel values ``dofs`` encode (another file's chain: its own
        Euler orders, any actor; see :meth:`transfer_to`)."""
        return self.forward_local(source.space.local_rotations(source.space.from_channels(dofs)))

    def bone_turns(self, model: "Limb") -> np.ndarray:
        """Per bone, the angle between this limb's and ``model``'s rest directions (degrees)."""
        mine = np.vstack([self.offsets[1:], self.end_offset[None]])
        theirs = np.vstack([model.offsets[1:], model.end_offset[None]])
        norms = np.linalg.norm(mine, axis=1) * np.linalg.norm(theirs, axis=1)
        cosine = np.where(norms > 0, np.sum(mine * theirs, axis=1) / np.maximum(norms, 1e-300), 1.0)
        return np.degrees(np.arccos(np.clip(cosine, -1.0, 1.0)))


def _bone_offset(motion: Motion, index: int) -> np.ndarray:
    """A joint's offset from its parent; position channels replace OFFSET (first frame's values)."""
    joint = motion.joints[index]
    if len(joint.position_columns) == 3 and motion.n_frames > 0:
        return motion.frames[0, joint.position_columns].astype(float)
    return np.asarray(joint.offset, dtype=float)


def _end_offset(motion: Motion, last, end_effector: str) -> np.ndarray:
    if end_effector == END_SITE:
        if last.end_site is None:
            raise BVHError(f"{motion.path}: joint {last.name!r} has no End Site to serve as end effector")
        return last.end_site
    child = motion.joint_index(end_effector)
    if motion.joints[child].parent != motion.joint_index(last.name):
        raise BVHError(
            f"{motion.path}: end effector {end_effector!r} is not a child of the last chain joint {last.name!r}"
        )
    return _bone_offset(motion, child)
