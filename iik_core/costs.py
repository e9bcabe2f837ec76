"""The combined cost of a posture-map neuron for a target with an orientation and a hint (see
:mod:`.solver`'s notes): one compiled scan over the whole map, used by
the solver's estimates, its candidates and tracking.
"""
from __future__ import annotations

import numba
import numpy as np

HINT_DISTANCE_SCALE = 0.1  # share of the hint's distance from the first joint


@numba.njit(cache=True, nogil=True)
def goal_costs(ee, orientations, inner, target, goal_q, w_o, hint, w_h, position_scale, orientation_scale,
               hint_scale):
    """Per neuron: squared, scaled, weighted end-effector distance + orientation angle + hint
    angle."""
    out = np.empty(ee.shape[0])
    _scan(ee, orientations, inner, target, goal_q, w_o, hint, w_h, position_scale, orientation_scale, hint_scale,
          out, np.empty(0, dtype=np.int64))
    return out


@numba.njit(cache=True, nogil=True)
def least_costs(ee, orientations, inner, target, goal_q, w_o, hint, w_h, position_scale, orientation_scale,
                hint_scale, rows, costs):
    """The ``m = rows.shape[0]`` neurons of least :func:`goal_costs` into ``rows`` and their
    costs into ``costs``, least first; returns how many (fewer on a smaller map). Every cost is
    computed (a scan the compiler vectorises; pruning against the m-th least so far, as a
    search for the single least can, gains little, since that cost admits most of the
    neighbourhood), then the m least are kept in a max-heap and sorted."""
    every = goal_costs(ee, orientations, inner, target, goal_q, w_o, hint, w_h, position_scale, orientation_scale,
                       hint_scale)
    return smallest(every, rows, costs)


@numba.njit(cache=True, nogil=True)
def smallest(values, rows, out):
    """The ``m = rows.shape[0]`` least ``values`` (indices into ``rows``, values into ``out``),
    least first, equal values in index order; returns ``min(m, len(values))``."""
    n, m = values.shape[0], min(rows.shape[0], values.shape[0])
    count = 0
    for i in range(n):  # a max-heap of the m least so far, keyed (value, index)
        v = values[i]
        if count < m:
            j = count
            count += 1
            while j > 0:
                p = (j - 1) >> 1
                if out[p] > v or (out[p] == v and rows[p] > i):
                    break
                out[j], rows[j] = out[p], rows[p]
                j = p
            out[j], rows[j] = v, i
        elif v < out[0]:
            _sift_down(out, rows, m, v, i)
    for e in range(count - 1, 0, -1):  # heap sort: the largest to the end
        v, i = out[e], rows[e]
        out[e], rows[e] = out[0], rows[0]
        _sift_down(out, rows, e, v, i)
    return count


@numba.njit(cache=True, nogil=True, inline="always")
def _sift_down(out, rows, size, v, i):
    """Put (v, i) at the root of the max-heap ``out[:size]`` and sift it down."""
    j = 0
    while True:
        c = 2 * j + 1
        if c >= size:
            break
        if c + 1 < size and (out[c + 1] > out[c] or (out[c + 1] == out[c] and rows[c + 1] > rows[c])):
            c += 1
        if out[c] < v or (out[c] == v and rows[c] < i):
            break
        out[j], rows[j] = out[c], rows[c]
        j = c
    out[j], rows[j] = v, i


@numba.njit(cache=True, nogil=True)
def _scan(ee, orientations, inner, target, goal_q, w_o, hint, w_h, position_scale, orientation_scale, hint_scale,
          out, keep):
    """Every neuron's cost into ``out``; or with ``keep`` not empty, the ``keep.shape[0]`` least
    into ``keep`` (neurons) and ``out`` (their costs), sorted, returning their count. One loop
    body for both, written inline: a compiled call per neuron would cost more than the neuron's
    arithmetic."""
    n = ee.shape[0]
    # The hint is judged about the axis from the first joint (the origin) to the target.
    axis_norm = np.sqrt(target[0] ** 2 + target[1] ** 2 + target[2] ** 2)
    use_hint = w_h > 0.0 and axis_norm > 1e-12
    a = target / max(axis_norm, 1e-300)
    h = hint - (hint[0] * a[0] + hint[1] * a[1] + hint[2] * a[2]) * a
    h_norm = np.sqrt(h[0] ** 2 + h[1] ** 2 + h[2] ** 2)
    use_hint = use_hint and h_norm > 1e-12
    hint_distance2 = max(hint[0] ** 2 + hint[1] ** 2 + hint[2] ** 2, 1e-300)
    m = keep.shape[0]
    prune = m > 0
    count, bound = 0, np.inf
    for i in range(n):
        d2 = (ee[i, 0] - target[0]) ** 2 + (ee[i, 1] - target[1]) ** 2 + (ee[i, 2] - target[2]) ** 2
        cost = d2 / (position_scale * position_scale)
        if prune and cost >= bound:
            continue
        if w_o > 0.0:
            # 4 sin²(θ/2) = 4 (1 - cos²(θ/2)): the squared angle θ² for small angles, monotonic
            # up to half a turn, and no arccos per neuron.
            dot = (orientations[i, 0] * goal_q[0] + orientations[i, 1] * goal_q[1]
                   + orientations[i, 2] * goal_q[2] + orientations[i, 3] * goal_q[3])
            cost += w_o * 4.0 * (1.0 - min(1.0, dot * dot)) / (orientation_scale * orientation_scale)
        if use_hint:
            k0, k1, k2 = inner[i, 0], inner[i, 1], inner[i, 2]
            along = k0 * a[0] + k1 * a[1] + k2 * a[2]
            k0, k1, k2 = k0 - along * a[0], k1 - along * a[1], k2 - along * a[2]
            k_norm = np.sqrt(k0 * k0 + k1 * k1 + k2 * k2)
            if k_norm > 1e-12:
                # 2 (1 - cos φ): φ² for small angles, monotonic up to half a turn
                c = (k0 * h[0] + k1 * h[1] + k2 * h[2]) / (k_norm * h_norm)
                cost += w_h * 2.0 * (1.0 - c) / (hint_scale * hint_scale)
            # The knee's distance to the hint relative to the hint's own distance: strong for a
            # hint where the knee can be, fading for a pole far out (there only the side counts).
            r2 = ((inner[i, 0] - hint[0]) ** 2 + (inner[i, 1] - hint[1]) ** 2
                  + (inner[i, 2] - hint[2]) ** 2) / hint_distance2
            cost += w_h * r2 / (HINT_DISTANCE_SCALE * HINT_DISTANCE_SCALE)
        if not prune:
            out[i] = cost
            continue
        if cost >= bound:
            continue
        j = min(count, m - 1)  # insertion into the sorted m least
        while j > 0 and out[j - 1] > cost:
            out[j], keep[j] = out[j - 1], keep[j - 1]
            j -= 1
        out[j], keep[j] = cost, i
        count = min(count + 1, m)
        if count == m:
            bound = out[m - 1]
    return count
