"""The DOF range table: per-DOF [min, max] (degrees) learned from the training postures.

An optional JSON override file replaces ranges, either as a full list or per joint and channel::

    {"dof_ranges": [[-60, 40], [-30, 30], ...]}          # one [lo, hi] per DOF, in DOF order
    {"joints": {"RightKnee": {"Xrotation": [0, 150]}}}    # only the named channels change

Both keys may be given; the per-joint entries are applied after the list.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .skeleton import Limb


class RangeFileError(ValueError):
    """An unreadable or inconsistent override file; the message names the file and the field."""


@dataclass(frozen=True)
class DofRanges:
    lo: np.ndarray  # (dof,)
    hi: np.ndarray  # (dof,)
    source: str = "data"

    @classmethod
    def from_data(cls, postures: np.ndarray) -> "DofRanges":
        postures = np.asarray(postures, dtype=float)
        return cls(postures.min(axis=0), postures.max(axis=0), "data")

    def contains(self, dofs: np.ndarray, slack: float = 1e-9) -> np.ndarray:
        """Per posture (``(..., dof)``): whether every DOF lies inside its range."""
        dofs = np.asarray(dofs, dtype=float)
        return np.all((dofs >= self.lo - slack) & (dofs <= self.hi + slack), axis=-1)

    def outside_share(self, dofs: np.ndarray, slack: float = 1e-6) -> float:
        """Share of individual DOF values outside their range."""
        dofs = np.asarray(dofs, dtype=float)
        outside = (dofs < self.lo - slack) | (dofs > self.hi + slack)
        return float(outside.mean()) if outside.size else 0.0

    def as_list(self) -> list[list[float]]:
        return [[float(a), float(b)] for a, b in zip(self.lo, self.hi)]

    def with_override(self, path: str | Path, limb: Limb) -> "DofRanges":
        """These ranges with the entries of the JSON file at ``path`` applied."""
        document = _read_json(path)
        lo, hi = self.lo.copy(), self.hi.copy()
        if "dof_ranges" in document:
            pairs = document["dof_ranges"]
            if not isinstance(pairs, list) or len(pairs) != limb.dof:
                raise RangeFileError(f"{path}: 'dof_ranges' must list {limb.dof} [lo, hi] pairs")
            for i, pair in enumerate(pairs):
                lo[i], hi[i] = _pair(pair, path, f"dof_ranges[{i}]")
        for joint, channels in document.get("joints", {}).items():
            if joint not in limb.joint_names:
                raise RangeFileError(f"{path}: joint {joint!r} is not in the chain {', '.join(limb.joint_names)}")
            j = limb.joint_names.index(joint)
            if not isinstance(channels, dict):
                raise RangeFileError(f"{path}: joints.{joint} must map channel names to [lo, hi]")
            for channel, pair in channels.items():
                if channel not in limb.channels[j]:
                    raise RangeFileError(
                        f"{path}: joint {joint!r} has no channel {channel!r} (it has {', '.join(limb.channels[j])})"
                    )
                k = limb.dof_slices[j].start + limb.channels[j].index(channel)
                lo[k], hi[k] = _pair(pair, path, f"joints.{joint}.{channel}")
        unknown = set(document) - {"dof_ranges", "joints"}
        if unknown:
            raise RangeFileError(f"{path}: unknown field(s) {', '.join(sorted(unknown))}")
        return DofRanges(lo, hi, f"data+{Path(path).name}")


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
