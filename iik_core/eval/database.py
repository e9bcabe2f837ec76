"""The motion-database baselines of ``iik eval``: what a technical animator would build instead
of a map, from the same training frames.

* ``frame``: the training frame whose end effector lies nearest the target (motion matching in
  its plainest form);
* ``frame+refine``: that frame, then the model's own refinement (``Solver.refine``), so that it
  differs from ``iik+refine`` only in where refinement starts;
* ``knn-mean+refine``: the ``K_MEAN`` nearest training frames by end-effector distance ``d``,
  weighted ``w = exp(-2 (d / d_K)²)`` and averaged joint by joint as a rotation mean
  (:func:`~iik_core.posture.blend`), then refined the same way: the trivial estimator of the
  expected posture, the bar the map's own estimate must clear.

The frames come from the model file (``training_postures``, written by ``iik train``) or from
the clips given with ``--train``; their end effectors are computed once on the model's bones.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..nearest import NearestIndex
from ..posture import blend

K_MEAN = 16


class FrameDatabase:
    """The training frames of one model, searchable by end-effector position."""

    def __init__(self, model, postures: np.ndarray) -> None:
        postures = np.ascontiguousarray(postures, dtype=np.float64)
        if postures.ndim != 2 or postures.shape[1] != model.space.size or len(postures) == 0:
            raise ValueError(f"training postures must have shape (n, {model.space.size}), got {postures.shape}")
        self.model = model
        self.postures = postures
        ends = model.limb.forward_local(model.space.local_rotations(postures))[:, -1]
        self.end_effectors = np.ascontiguousarray(ends)
        self._index = NearestIndex(self.end_effectors)

    @classmethod
    def of(cls, model, train: list[Path] | None = None) -> "FrameDatabase | None":
        """From ``train`` clips when given (read as the model's chain), else from the model
        file's copy; None when neither exists."""
        if train:
            from ..model import load_training_data

            data = load_training_data(list(train), list(model.limb.joint_names), model.limb.end_effector)
            return cls(model, data.coords)  # rotations of the same chain: the model's coordinates
        if model.training_postures is None:
            return None
        return cls(model, model.training_postures)

    def __len__(self) -> int:
        return len(self.postures)

    def nearest_frame(self, target) -> np.ndarray:
        """The coordinates of the frame whose end effector lies nearest ``target``."""
        _, i = self._index.query(np.asarray(target, dtype=np.float64))
        return self.postures[i]

    def knn_mean(self, target, k: int = K_MEAN) -> np.ndarray:
        """The rotation mean of the ``k`` frames nearest ``target`` (module notes)."""
        target = np.asarray(target, dtype=np.float64)
        k = min(k, len(self.postures))
        d2 = np.sum((self.end_effectors - target) ** 2, axis=1)
        rows = np.argpartition(d2, k - 1)[:k] if k < len(d2) else np.arange(len(d2))
        rows = rows[np.argsort(d2[rows])]
        d = np.sqrt(d2[rows])
        width = max(d[-1], 1e-12)
        weights = np.exp(-2.0 * (d / width) ** 2)
        out = np.empty(self.model.space.size)
        blend(self.postures, np.ascontiguousarray(rows, dtype=np.int64), weights, self.model.space.kinds,
              self.model.space.coord_start, out)
        return out
