"""The expected posture for a target: a density-weighted local-linear regression over the map.

Many postures put the end effector on one point (the knee or elbow swivels about the line to
it), and which one the person took is unknown. The answer wrong by the least on average is the
*expected* posture: the mean of the data's postures that reach near the target, weighted by how
common each is. The map alone cannot give it: it is uniform in posture space by design, so a
neuron seen once counts as much as one seen a thousand times. So each neuron keeps its
**density**, the number of training postures it won (:func:`neuron_density`, stored in the
model file), and an answer starts from:

1. **Neighbours.** The ``k + 1`` neurons whose end effectors lie nearest the target (with an
   orientation or a hint, the ``k + 1`` of least combined cost, :mod:`.costs`). The
   ``(k + 1)``-th sets the kernel's width ``h``: the kernel adapts to how densely the map covers
   the target's surroundings, wide at the edge of the data, narrow where the data is rich.
2. **Weights.** ``density × (1 − u)²`` with ``u = d² / h²`` (the squared cost ratio for a goal):
   a biweight kernel, so a neuron enters and leaves the neighbourhood with a weight of zero and
   the estimate moves continuously with the target.
3. **Local-linear regression.** Around the weighted rotation mean ``m`` of the neighbours
   (:func:`~.posture.blend`), each neighbour's posture is written as its turn from ``m`` (a
   rotation vector per ball joint, the wrapped angles per hinge), and fitted as an affine
   function of its end effector's offset from the target, ``y ≈ a + B (p − t) / h``, by weighted
   least squares with a ridge on ``B``. The estimate is ``m`` turned by ``a``: the fit's value
   at the target itself. A plain weighted mean (``a`` of a constant fit) is biased wherever the
   neighbours' end effectors do not surround the target evenly, at the edge of the data above
   all; the affine term removes that first-order bias.

What chose the parameters (every shared split, scored after the same refinement, inner-joint
error in % of the limb length; docs/how-it-works.md has the table): a constant fit of the 32
nearest weighted by density gave 5.48 / 7.60 / 7.43 on the CMU leg, CMU arm and DeepMimic leg,
against 6.42 / 8.94 / 8.90 for the nearest training frame; the local-linear fit gave 4.9-5.0 /
7.05-7.3 / 7.2. See :data:`NEIGHBOURS` and :data:`RIDGE`.

Everything here is compiled: the estimate is computed for every target, and the whole of it
(search, weights, mean, fit) costs a few microseconds.
"""
from __future__ import annotations

import numba
import numpy as np

from . import flat as fx
from .costs import least_costs
from .limits import project
from .nearest import k_nearest_in
from .posture import BALL, blend, nearest_row, qmul, qnormalise, wrap180

NEIGHBOURS = 32  # neurons in the regression (the (k+1)-th sets the kernel width)
RIDGE = 0.01  # the affine term's ridge, relative to the weights' sum (offsets are in units of h)
_TINY = 1e-300


def neuron_density(weights: np.ndarray, samples: np.ndarray, kinds: np.ndarray, cstart: np.ndarray) -> np.ndarray:
    """Per neuron, the number of ``samples`` (training postures) nearest to it in posture
    distance: how much of the data it stands for. ``float64`` counts, every neuron at least
    one frame's worth (a neuron born at a posture stood for it once)."""
    won = _winners(np.ascontiguousarray(samples, dtype=np.float64), np.ascontiguousarray(weights, dtype=np.float64),
                   kinds, cstart)
    counts = np.bincount(won, minlength=weights.shape[0]).astype(np.float64)
    return np.maximum(counts, 1.0)


@numba.njit(cache=True, nogil=True)
def _winners(samples, weights, kinds, cstart):
    n = weights.shape[0]
    d2 = np.empty(n)
    out = np.empty(samples.shape[0], dtype=np.int64)
    for s in range(samples.shape[0]):
        out[s] = nearest_row(samples[s], weights, n, kinds, cstart, d2)[0]
    return out


@numba.njit(cache=True, nogil=True)
def nearest_neighbours(tree, target, k, rows, u):
    """The ``k + 1`` neurons whose end effectors lie nearest ``target`` (``tree``: the KD-tree's
    arrays and its order) into ``rows`` (neuron indices, nearest first, ``k + 1`` long) and their
    kernel argument ``u = d² / h²`` (``h`` the ``(k+1)``-th distance). Returns ``(count, h)``:
    fewer than ``k + 1`` on a map that small."""
    points, dim, split, left, right, start, end, order = tree
    m = min(k + 1, points.shape[0])
    d2 = np.empty(m)
    found = np.empty(m, dtype=np.int64)
    k_nearest_in(points, dim, split, left, right, start, end, target, d2, found)
    h2 = max(d2[m - 1], _TINY)
    for i in range(m):
        rows[i] = order[found[i]]
        u[i] = d2[i] / h2
    return m, np.sqrt(h2)


@numba.njit(cache=True, nogil=True)
def expected_posture(weights, density, ee, rows, u, m, target, h, ridge, kinds, cstart, out):
    """The estimate of the module notes from ``m`` neighbours ``rows[:m]`` with kernel arguments
    ``u[:m]`` into ``out``; ``h`` scales the end-effector offsets of the affine term (0: a
    constant fit, the weighted mean alone). Returns the neighbour of largest weight."""
    w = np.empty(m)
    best, most = rows[0], -1.0
    total = 0.0
    for i in range(m):
        a = max(0.0, 1.0 - u[i])
        w[i] = density[rows[i]] * np.sqrt(a)
        total += w[i]
        if w[i] > most:
            best, most = rows[i], w[i]
    if total <= 0.0 or m < 2:  # a map of one neuron, or every weight zero: the nearest itself
        for c in range(out.shape[0]):
            out[c] = weights[rows[0], c]
        return rows[0]
    mean = np.empty(out.shape[0])
    blend(weights, rows[:m], w, kinds, cstart, mean)
    if h <= 0.0 or m < 5:
        for c in range(out.shape[0]):
            out[c] = mean[c]
        return best
    # The weighted affine fit: the normal equations of [1, x/h] are 4×4 whatever the limb, and
    # every output column (a tangent coordinate about the mean) shares them.
    dims = 0
    for j in range(kinds.shape[0]):
        dims += 3 if kinds[j] == BALL else cstart[j + 1] - cstart[j]
    gram = np.zeros((4, 4))
    rhs = np.zeros((4, dims))
    y = np.empty(dims)
    a = np.empty(4)
    a[0] = 1.0
    inverse_h = 1.0 / h
    for i in range(m):
        wi = w[i]
        if wi <= 0.0:
            continue
        r = rows[i]
        for k in range(3):
            a[k + 1] = (ee[r, k] - target[k]) * inverse_h
        _tangent(weights[r], mean, kinds, cstart, y)
        for p in range(4):
            wp = wi * a[p]
            for q in range(p, 4):
                gram[p, q] += wp * a[q]
            for c in range(dims):
                rhs[p, c] += wp * y[c]
    for p in range(4):
        for q in range(p):
            gram[p, q] = gram[q, p]
    for p in range(1, 4):
        gram[p, p] += ridge * total
    intercept = _first_row_of_solution(gram, rhs, dims)
    _turned(mean, intercept, kinds, cstart, out)
    return best


@numba.njit(cache=True, nogil=True)
def _tangent(q, mean, kinds, cstart, y):
    """``y`` ← posture ``q``'s turn from ``mean``: per ball twice the vector part of ``mean⁻¹ · q``
    (``2 sin(θ/2)`` along the axis: the rotation vector to within 1 % up to 28°, and no
    arctangent), per hinge its wrapped channel differences (degrees). Each output column is
    fitted alone, so their units need not agree."""
    col = 0
    for j in range(kinds.shape[0]):
        a, b = cstart[j], cstart[j + 1]
        if kinds[j] == BALL:
            w, x, yy, z = qmul(mean[a], -mean[a + 1], -mean[a + 2], -mean[a + 3], q[a], q[a + 1], q[a + 2], q[a + 3])
            if w < 0.0:
                x, yy, z = -x, -yy, -z
            y[col], y[col + 1], y[col + 2] = 2.0 * x, 2.0 * yy, 2.0 * z
            col += 3
        else:
            for c in range(a, b):
                y[col] = wrap180(q[c] - mean[c])
                col += 1


@numba.njit(cache=True, nogil=True)
def _turned(mean, v, kinds, cstart, out):
    """``out`` ← ``mean`` with each joint turned by its tangent coordinates ``v`` (the inverse of
    :func:`_tangent`'s chart; a ball's turn is capped at half a turn)."""
    col = 0
    for j in range(kinds.shape[0]):
        a, b = cstart[j], cstart[j + 1]
        if kinds[j] == BALL:
            dx, dy, dz = 0.5 * v[col], 0.5 * v[col + 1], 0.5 * v[col + 2]
            s2 = dx * dx + dy * dy + dz * dz
            if s2 > 1.0:
                s = np.sqrt(s2)
                dx, dy, dz, s2 = dx / s, dy / s, dz / s, 1.0
            w, x, y, z = qmul(mean[a], mean[a + 1], mean[a + 2], mean[a + 3], np.sqrt(1.0 - s2), dx, dy, dz)
            out[a], out[a + 1], out[a + 2], out[a + 3] = qnormalise(w, x, y, z)
            col += 3
        else:
            for c in range(a, b):
                out[c] = wrap180(mean[c] + v[col])
                col += 1


@numba.njit(cache=True, nogil=True)
def _first_row_of_solution(gram, rhs, dims):
    """Row 0 of ``gram⁻¹ · rhs`` for the 4×4 symmetric positive definite ``gram`` (Cholesky; both
    overwritten): the fit's intercept, one value per output column."""
    for j in range(4):
        s = gram[j, j]
        for k in range(j):
            s -= gram[j, k] * gram[j, k]
        d = np.sqrt(max(s, _TINY))
        gram[j, j] = d
        for i in range(j + 1, 4):
            s = gram[i, j]
            for k in range(j):
                s -= gram[i, k] * gram[j, k]
            gram[i, j] = s / d
    out = np.empty(dims)
    for c in range(dims):
        for i in range(4):
            s = rhs[i, c]
            for k in range(i):
                s -= gram[i, k] * rhs[k, c]
            rhs[i, c] = s / gram[i, i]
        for i in range(3, -1, -1):
            s = rhs[i, c]
            for k in range(i + 1, 4):
                s -= gram[k, i] * rhs[k, c]
            rhs[i, c] = s / gram[i, i]
        out[c] = rhs[0, c]
    return out


# --- whole estimates ---------------------------------------------------------------------------

@numba.njit(cache=True, nogil=True)
def estimate_near(tree, ee, weights, density, k, ridge, kinds, cstart, target, out):
    """The expected posture for a plain target into ``out`` (neighbours by end-effector
    distance); returns the neuron of largest weight."""
    rows, u = np.empty(k + 1, dtype=np.int64), np.empty(k + 1)
    m, h = nearest_neighbours(tree, target, k, rows, u)
    return expected_posture(weights, density, ee, rows, u, m, target, h, ridge, kinds, cstart, out)


@numba.njit(cache=True, nogil=True)
def estimate_by_cost(rows, costs, m, ee, weights, density, ridge, kinds, cstart, target, out):
    """The expected posture for a target with an orientation or hint into ``out``, from its
    ``m`` neighbours of least combined cost (:func:`~.costs.least_costs`: ``rows[:m]``, their
    ``costs``, least first): the kernel argument is the cost over the last one's, the affine
    term's offsets are scaled by the farthest neighbour's end-effector distance. Returns the
    neuron of largest weight."""
    u = np.empty(m)
    edge = max(costs[m - 1], _TINY)
    h2 = 0.0
    for i in range(m):
        u[i] = costs[i] / edge
        r = rows[i]
        h2 = max(h2, (ee[r, 0] - target[0]) ** 2 + (ee[r, 1] - target[1]) ** 2 + (ee[r, 2] - target[2]) ** 2)
    return expected_posture(weights, density, ee, rows, u, m, target, np.sqrt(h2), ridge, kinds, cstart, out)


@numba.njit(cache=True, nogil=True)
def estimate(fl, it, kin, target, out):
    """The expected posture of a plain target from a solver's buffers (:mod:`.flat`; ``kin``
    their kinematics), projected into the joint regions, into ``out``; returns the neuron of
    largest weight."""
    neuron = estimate_near(fx.tree(fl, it), fx.f2(fl, it, fx.F_END_EFFECTORS), fx.f2(fl, it, fx.F_WEIGHTS),
                           fx.f1(fl, it, fx.F_DENSITY), int(fx.scalar(fl, it, fx.S_NEIGHBOURS)),
                           fx.scalar(fl, it, fx.S_RIDGE), kin[2], kin[3], target, out)
    project(out, kin[2], kin[3], kin[4], kin[5], kin[7], kin[8], kin[9])
    return neuron


@numba.njit(cache=True, nogil=True)
def estimate_for_goal(fl, it, kin, target, goal_q, w_o, hint, w_h, out):
    """:func:`estimate` for a target with an orientation (``goal_q``, weight ``w_o``) and/or a
    hint (weight ``w_h``): the neighbours and kernel of the combined cost (:mod:`.costs`)."""
    k = int(fx.scalar(fl, it, fx.S_NEIGHBOURS))
    rows, costs = np.empty(k + 1, dtype=np.int64), np.empty(k + 1)
    ee = fx.f2(fl, it, fx.F_END_EFFECTORS)
    m = least_costs(ee, fx.f2(fl, it, fx.F_ORIENTATIONS), fx.f2(fl, it, fx.F_INNER), target, goal_q, w_o, hint, w_h,
                    fx.scalar(fl, it, fx.S_POSITION_SCALE), fx.scalar(fl, it, fx.S_ORIENTATION_SCALE),
                    fx.scalar(fl, it, fx.S_HINT_SCALE), rows, costs)
    neuron = estimate_by_cost(rows, costs, m, ee, fx.f2(fl, it, fx.F_WEIGHTS), fx.f1(fl, it, fx.F_DENSITY),
                              fx.scalar(fl, it, fx.S_RIDGE), kin[2], kin[3], target, out)
    project(out, kin[2], kin[3], kin[4], kin[5], kin[7], kin[8], kin[9])
    return neuron
