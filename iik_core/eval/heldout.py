"""Held-out clips for ``iik eval``: read on the model's chain, replayed on the model's bones.

For a clip of the model's actor the truth is the captured posture itself; for another actor's
clip (other bone lengths) it is the posture the model's limb takes with those rotations, and the
output says so (:func:`actor_notes`). The true end-effector position (limb space) becomes the
target.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

@dataclass(frozen=True)
class HeldOutClip:
    path: Path
    name: str
    sha256: str
    frame_time: float
    coords: np.ndarray  # (n_frames, size): the clip's postures, posture coordinates
    dofs: np.ndarray  # (n_frames, dof): the same as channel values in the model's order, frame to frame continuous
    positions: np.ndarray  # (n_frames, n_joints + 1, 3): limb-space truth on the model's bones, end effector last
    bone_scale: float = 1.0  # the clip's limb length over the model's

    @property
    def targets(self) -> np.ndarray:
        return self.positions[:, -1, :]


BONE_SCALE_NOTE = 0.01  # a clip whose limb differs from the model's by more is another actor's


def load_heldout(model, paths) -> tuple[list[HeldOutClip], list[str]]:
    """Read the held-out clips; warnings for clips that were part of the model's training data
    and notes for clips of another actor (replayed on the model's bones)."""
    from ..bvh import BVHError, read_bvh
    from ..skeleton import Limb

    limb, space = model.limb, model.space
    trained = {c.sha256: c.name for c in model.clips}
    clips, warnings = [], []
    for path in paths:
        motion = read_bvh(path)
        own = Limb.from_motion(motion, list(limb.joint_names), limb.end_effector)
        scale = own.transfer_to(limb, str(path))
        if motion.n_frames == 0:
            raise BVHError(f"{path}: the clip holds no frame")
        coords = own.space.from_channels(own.raw_dofs(motion))
        positions = limb.forward_local(space.local_rotations(coords))
        clips.append(HeldOutClip(Path(path), Path(path).name, motion.sha256, motion.frame_time,
                                 coords, space.continuous(coords), positions, float(scale)))
        if motion.sha256 in trained:
            warnings.append(
                f"held-out clip {path} is the model's training clip {trained[motion.sha256]} "
                f"(same sha256 {motion.sha256[:12]}…): its scores measure recall of training data, "
                "not generalisation to new motion"
            )
    return clips, warnings


def actor_notes(clips: list[HeldOutClip]) -> list[str]:
    """What the output says of clips of another actor: their truth is replayed on the model's bones."""
    return [f"{c.path} is another actor's clip (its limb is {c.bone_scale:.3g} times the model's): its rotations "
            "are replayed on the model's bones, and that posture is the truth scored against"
            for c in clips if abs(c.bone_scale - 1.0) > BONE_SCALE_NOTE]


def evenly(count: int, limit: int | None) -> np.ndarray:
    """At most ``limit`` indices of ``range(count)``, evenly spaced (all when ``limit`` is None)."""
    if limit is None or limit >= count:
        return np.arange(count)
    return np.unique(np.round(np.linspace(0, count - 1, max(limit, 1))).astype(np.int64))
