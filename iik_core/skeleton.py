"""Limbs: a chain of BVH joints to an end effector, its posture vector and forward kinematics.

Limb space (see the service contract): the frame of the first chain joint's parent, translated
so that the first chain joint is the origin. The first joint's own rotation is therefore part of
the limb's posture, its parent's rotation is not.

Posture space. Captures wrap channels at ±180° and switch between the two Tait-Bryan branches
of a rotation (``(a, b, c)`` vs ``(a+180, 180-b, c+180)``) from one frame to the next. A posture
map measuring distances in raw channel values would see such frames as far apart although the
joint barely moved. :func:`continuous_dofs` therefore re-expresses every frame of a clip in the
representative nearest the previous frame (both branches, any multiple of 360°), then shifts
each channel of the clip by a whole number of turns so that its median lies in [-180, 180).
We chose this over quaternions or rotation vectors because the contract's posture vector *is*
the channel values: the map, the DOF range table and the answers all stay in that one space.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from .bvh import BVHError, Motion
from .rotations import axes_of, euler_to_matrix, nearest_euler

END_SITE = "end-site"
OFFSET_TOLERANCE = 0.01  # fraction of a bone's length two files of one skeleton may differ by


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
        local = self.local_rotations(dofs)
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
        """The chain's posture per frame with no artificial ±180° jumps (see the module notes)."""
        return continuous_dofs(self.raw_dofs(motion), self.dof_slices)

    def check_compatible(self, other: "Limb", path: str) -> None:
        """Refuse ``other`` (read from ``path``) when its chain differs from this one."""
        if other.channels != self.channels:
            raise BVHError(f"{path}: the chain's rotation channels differ from the first training file's")
        mine = np.vstack([self.offsets[1:], self.end_offset[None]])
        theirs = np.vstack([other.offsets[1:], other.end_offset[None]])
        names = list(self.joint_names[1:]) + [self.end_effector_label]
        for name, a, b in zip(names, mine, theirs):
            allowed = OFFSET_TOLERANCE * max(float(np.linalg.norm(a)), 1e-12)
            if float(np.linalg.norm(a - b)) > allowed:
                raise BVHError(
                    f"{path}: OFFSET of joint {name!r} differs from the first training file's by "
                    f"more than {OFFSET_TOLERANCE:.0%} of the bone's length"
                )


def continuous_dofs(raw: np.ndarray, dof_slices: tuple[slice, ...]) -> np.ndarray:
    """Re-express a clip's channel values frame by frame in the branch nearest the previous frame."""
    out = np.array(raw, dtype=float)
    for s in dof_slices:
        block = out[:, s]
        if block.shape[0] == 0 or block.shape[1] == 0:
            continue
        for t in range(1, block.shape[0]):
            block[t] = nearest_euler(block[t], block[t - 1])
        turns = np.floor((np.median(block, axis=0) + 180.0) / 360.0)
        out[:, s] = block - 360.0 * turns
    return out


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
