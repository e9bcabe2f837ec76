"""A small static KD-tree over 3-D points, compiled with numba.

Why not ``scipy.spatial.cKDTree``: its per-call overhead (~50 µs for one query on this
machine) is larger than the whole budget for answering a target. This tree answers a single
nearest-neighbour query in about a microsecond and batches in a compiled loop; it stays
sub-linear, so maps of 100k neurons remain fast.

Build: recursive median split on the widest axis down to leaves of at most ``leaf_size``
points. Query: depth-first with the distance to the splitting plane as the pruning bound.
"""
from __future__ import annotations

import math

import numba
import numpy as np

LEAF_SIZE = 8
_STACK = 256


class NearestIndex:
    """Nearest-neighbour and radius queries over fixed points ``(n, 3)``."""

    def __init__(self, points: np.ndarray, leaf_size: int = LEAF_SIZE) -> None:
        points = np.ascontiguousarray(points, dtype=np.float64)
        if points.ndim != 2 or points.shape[0] == 0:
            raise ValueError("a nearest-neighbour index needs at least one point")
        self.n = points.shape[0]
        order, nodes = _build(points, leaf_size)
        self._order = order
        self._points = np.ascontiguousarray(points[order])
        self._arrays = (self._points, *nodes)

    @property
    def arrays(self) -> tuple:
        """The tree's arrays, for compiled callers of :func:`nearest_in` (indices into the
        tree's own point order; map them back with :attr:`order`)."""
        return self._arrays

    @property
    def order(self) -> np.ndarray:
        return self._order

    def query(self, target: np.ndarray) -> tuple[float, int]:
        """Distance to and index of the point nearest ``target`` ``(3,)``."""
        d2, i = nearest_in(*self._arrays, np.asarray(target, dtype=np.float64))
        return math.sqrt(d2), int(self._order[i])

    def query_batch(self, targets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Distances and indices of the nearest points for ``targets`` ``(m, 3)``."""
        targets = np.ascontiguousarray(targets, dtype=np.float64).reshape(-1, 3)
        d2, i = _nearest_batch(*self._arrays, targets)
        return np.sqrt(d2), self._order[i]

    def query_k(self, target: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Distances and indices of the ``min(k, n)`` points nearest ``target``, nearest first."""
        if k < 1:
            raise ValueError("k must be at least 1")
        k = min(int(k), self.n)
        d2, found = np.empty(k), np.empty(k, dtype=np.int64)
        k_nearest_in(*self._arrays, np.asarray(target, dtype=np.float64), d2, found)
        return np.sqrt(d2), self._order[found]

    def query_radius(self, target: np.ndarray, radius: float) -> np.ndarray:
        """Indices of every point within ``radius`` of ``target`` (unordered)."""
        radius = float(radius)
        # radius * radius, not radius ** 2: the product overflows to inf (every point) where the
        # power raises OverflowError.
        found = _within(*self._arrays, np.asarray(target, dtype=np.float64), radius * radius)
        return self._order[found]


def _build(points: np.ndarray, leaf_size: int):
    """Arrays of a median-split tree; node 0 is the root, leaves have ``dim == -1``."""
    order = np.arange(points.shape[0])
    dim, split, left, right, start, end = [], [], [], [], [], []

    def new_node(lo: int, hi: int) -> int:
        for column in (dim, split, left, right):
            column.append(-1)
        start.append(lo)
        end.append(hi)
        return len(start) - 1

    pending = [new_node(0, points.shape[0])]
    while pending:
        node = pending.pop()
        lo, hi = start[node], end[node]
        if hi - lo <= leaf_size:
            continue
        block = points[order[lo:hi]]
        axis = int(np.argmax(block.max(axis=0) - block.min(axis=0)))
        mid = (hi - lo) // 2
        part = np.argpartition(block[:, axis], mid)
        order[lo:hi] = order[lo:hi][part]
        dim[node], split[node] = axis, float(points[order[lo + mid], axis])
        left[node], right[node] = new_node(lo, lo + mid), new_node(lo + mid, hi)
        pending += [left[node], right[node]]
    as_int = lambda values: np.array(values, dtype=np.int64)  # noqa: E731
    return order, (as_int(dim), np.array(split, dtype=np.float64), as_int(left), as_int(right),
                   as_int(start), as_int(end))


@numba.njit(cache=True, nogil=True)
def nearest_in(points, dim, split, left, right, start, end, t):
    """Squared distance and tree-order index of the point nearest ``t`` (compiled callers)."""
    best, best_i = np.inf, 0
    nodes = np.empty(_STACK, dtype=np.int64)
    bounds = np.empty(_STACK)
    nodes[0], bounds[0], top = 0, 0.0, 1
    while top > 0:
        top -= 1
        node, bound = nodes[top], bounds[top]
        if bound >= best:
            continue
        axis = dim[node]
        if axis < 0:
            for i in range(start[node], end[node]):
                d = (points[i, 0] - t[0]) ** 2 + (points[i, 1] - t[1]) ** 2 + (points[i, 2] - t[2]) ** 2
                if d < best:
                    best, best_i = d, i
            continue
        gap = t[axis] - split[node]
        near, far = (left[node], right[node]) if gap < 0 else (right[node], left[node])
        nodes[top], bounds[top] = far, max(bound, gap * gap)
        nodes[top + 1], bounds[top + 1] = near, bound
        top += 2
    return best, best_i


@numba.njit(cache=True, nogil=True)
def k_nearest_in(points, dim, split, left, right, start, end, t, out_d2, out_index):
    """The ``k = out_d2.shape[0]`` points nearest ``t`` (k at most the tree's size): their
    squared distances and tree-order indices, nearest first, into ``out_d2``/``out_index``.
    The points found so far are kept sorted by insertion; a node is pruned once its bound
    reaches the k-th distance found. Ties keep the earlier point in tree order."""
    k = out_d2.shape[0]
    count = 0
    nodes = np.empty(_STACK, dtype=np.int64)
    bounds = np.empty(_STACK)
    nodes[0], bounds[0], top = 0, 0.0, 1
    while top > 0:
        top -= 1
        node, bound = nodes[top], bounds[top]
        if count == k and bound >= out_d2[k - 1]:
            continue
        axis = dim[node]
        if axis < 0:
            for i in range(start[node], end[node]):
                d = (points[i, 0] - t[0]) ** 2 + (points[i, 1] - t[1]) ** 2 + (points[i, 2] - t[2]) ** 2
                if count == k and d >= out_d2[k - 1]:
                    continue
                j = count if count < k else k - 1
                while j > 0 and out_d2[j - 1] > d:
                    out_d2[j], out_index[j] = out_d2[j - 1], out_index[j - 1]
                    j -= 1
                out_d2[j], out_index[j] = d, i
                if count < k:
                    count += 1
            continue
        gap = t[axis] - split[node]
        near, far = (left[node], right[node]) if gap < 0 else (right[node], left[node])
        nodes[top], bounds[top] = far, max(bound, gap * gap)
        nodes[top + 1], bounds[top + 1] = near, bound
        top += 2
    return count


@numba.njit(cache=True, nogil=True)
def _nearest_batch(points, dim, split, left, right, start, end, targets):
    m = targets.shape[0]
    d2 = np.empty(m)
    index = np.empty(m, dtype=np.int64)
    for k in range(m):
        d2[k], index[k] = nearest_in(points, dim, split, left, right, start, end, targets[k])
    return d2, index


@numba.njit(cache=True, nogil=True)
def _within(points, dim, split, left, right, start, end, t, r2):
    found = []
    nodes = np.empty(_STACK, dtype=np.int64)
    nodes[0], top = 0, 1
    while top > 0:
        top -= 1
        node = nodes[top]
        axis = dim[node]
        if axis < 0:
            for i in range(start[node], end[node]):
                d = (points[i, 0] - t[0]) ** 2 + (points[i, 1] - t[1]) ** 2 + (points[i, 2] - t[2]) ** 2
                if d <= r2:
                    found.append(i)
            continue
        gap = t[axis] - split[node]
        if gap < 0 or gap * gap <= r2:
            nodes[top] = left[node]
            top += 1
        if gap >= 0 or gap * gap <= r2:
            nodes[top] = right[node]
            top += 1
    out = np.empty(len(found), dtype=np.int64)
    for k in range(len(found)):
        out[k] = found[k]
    return out
