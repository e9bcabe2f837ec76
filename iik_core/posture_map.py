"""The Uniform Posture Map (UPM): a self-organising map that grows from real postures.

Training rule, after Lee & Chung (2002), read top to bottom:

Postures are rotations (:mod:`.posture`): a neuron's weights are posture coordinates, the
distance between two postures is the posture space's (each joint's rotation angle, degrees),
and "moving ``W`` toward ``X`` by ``η``" turns each joint along its shortest rotation toward
``X``'s (for a ball, the normalised quaternion ``W + η (X − W)`` with ``X`` in ``W``'s hemisphere;
for a hinge, the wrapped angle difference). So the map is the same whatever the channels of
its clips encode: another Tait-Bryan branch, whole turns, another Euler order.

1. The first sample becomes the first neuron.
2. For every sample ``X`` of a pass (visited in a fixed pseudo-random order): find the winner
   ``W``, the neuron nearest ``X``.

   * If every neuron is farther than the radius ``R``, a new neuron is born with weights ``X``
     (existing neurons untouched). Once ``max_neurons`` is reached the sample updates its winner
     instead.
   * Otherwise the winner moves toward the sample by ``η``, and so do its neighbours (below) up
     to ``k`` links away, by ``η · decay^d`` at ``d`` links.

3. After each pass lower ``η`` by ``learning_rate_step`` and ``k`` by ``neighbourhood_step``;
   stop when ``η`` reaches zero. The paper's run: ``R = 10°``, ``η₀ = 0.7`` lowered by 0.1,
   neighbourhood 5 lowered by 1, at most 1700 neurons.

The neighbour relation is a graph grown with the map: a new neuron is linked to its nearest
existing neuron and to up to ``links_per_birth - 1`` further ones lying within ``2R`` of it
(neurons whose radius-``R`` balls touch the new one's). Similar postures are therefore next to
each other, and the graph is connected.

Why the map never invents an impossible in-between posture: every neuron is born *at* a real
posture, a winner is within ``R`` of its sample and only moves closer to it, and a neighbour's
move is applied only when it lands within ``R`` of the sample that caused it. So after every
step each neuron lies within ``R`` of some real posture. :func:`audit` checks this after training
(it can fail only for winners updated after the neuron cap was reached).

Determinism: the visiting order comes from ``numpy.random.default_rng(seed)`` and the kernel is
plain sequential floating point (no fast-math, no threads), so the same data and parameters give
the same map bit for bit.
"""
from __future__ import annotations

import sys
import time
from dataclasses import asdict, dataclass

import numba
import numpy as np

from .posture import BALL, PostureSpace, distance2, nearest_row, qnormalise, within, wrap180

MAX_DEGREE = 64  # links kept per neuron; further links are dropped (the graph stays connected)


# The default cap on a map's size. A neuron costs its posture, its FK table row, its density and
# links: 0.5-1 kB in memory for the shipped limbs, so 20,000 neurons hold a model under 20 MB,
# and a lookup stays in the microseconds (the search is a KD-tree). Training time grows with the
# map (each training posture is matched against the neurons): a data set that reaches the bound
# is one where the radius is small for its variety, and the training output says so.
NEURON_BOUND = 20_000


@dataclass(frozen=True)
class UPMParams:
    """Training options; the defaults are the paper's."""

    radius: float = 10.0
    learning_rate: float = 0.7
    learning_rate_step: float = 0.1
    neighbourhood: int = 5
    neighbourhood_step: int = 1
    # None: sized from the data, one neuron per training posture at most, up to NEURON_BOUND.
    max_neurons: int | None = None
    neighbour_decay: float = 0.5
    links_per_birth: int = 3
    seed: int = 0

    def __post_init__(self) -> None:
        checks = [
            (self.radius > 0, "radius must be positive"),
            (0 < self.learning_rate <= 1, "learning_rate must be in (0, 1]"),
            (self.learning_rate_step > 0, "learning_rate_step must be positive"),
            (self.neighbourhood >= 0, "neighbourhood must be >= 0"),
            (self.neighbourhood_step >= 0, "neighbourhood_step must be >= 0"),
            (self.max_neurons is None or self.max_neurons >= 1, "max_neurons must be >= 1"),
            (0 <= self.neighbour_decay <= 1, "neighbour_decay must be in [0, 1]"),
            (1 <= self.links_per_birth <= MAX_DEGREE, f"links_per_birth must be in [1, {MAX_DEGREE}]"),
        ]
        for ok, message in checks:
            if not ok:
                raise ValueError(message)

    def cap(self, samples: int) -> int:
        """The most neurons the map may grow for ``samples`` training postures: ``max_neurons``,
        or by default one per posture up to :data:`NEURON_BOUND`."""
        return self.max_neurons if self.max_neurons is not None else max(1, min(samples, NEURON_BOUND))

    def schedule(self) -> list[tuple[float, int]]:
        """``(η, neighbourhood)`` per pass, ending before η reaches zero."""
        passes, p = [], 0
        while True:
            eta = round(self.learning_rate - p * self.learning_rate_step, 12)
            if eta <= 0:
                return passes
            passes.append((eta, max(0, self.neighbourhood - p * self.neighbourhood_step)))
            p += 1

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class PostureMap:
    """A trained map: neuron postures and their neighbour graph (CSR)."""

    weights: np.ndarray  # (n_neurons, size) posture coordinates
    graph_indptr: np.ndarray  # (n_neurons + 1,) int64
    graph_indices: np.ndarray  # (n_links,) int64, each link stored both ways
    params: UPMParams

    @property
    def n_neurons(self) -> int:
        return self.weights.shape[0]

    def neighbours(self, neuron: int) -> np.ndarray:
        return self.graph_indices[self.graph_indptr[neuron] : self.graph_indptr[neuron + 1]]


def train_upm(samples: np.ndarray, space: PostureSpace, params: UPMParams = UPMParams(),
              progress: bool | None = None) -> PostureMap:
    """Train a UPM on ``samples`` ``(n_samples, size)`` (coordinates of ``space``). See the
    module notes."""
    samples = np.ascontiguousarray(samples, dtype=np.float64)
    if samples.ndim != 2 or samples.shape[0] == 0:
        raise ValueError("training needs at least one posture")
    if not np.all(np.isfinite(samples)):
        raise ValueError("training postures contain NaN or infinite values")
    rng = np.random.default_rng(params.seed)
    cap = params.cap(samples.shape[0])
    weights = np.zeros((cap, samples.shape[1]))
    adjacency = np.full((cap, MAX_DEGREE), -1, dtype=np.int64)
    degree = np.zeros(cap, dtype=np.int64)
    weights[0] = samples[0]
    n = 1
    schedule = params.schedule()
    bar = _Progress(len(schedule), progress)
    for eta, reach in schedule:
        order = rng.permutation(samples.shape[0]).astype(np.int64)
        n = _train_pass(
            samples, order, weights, adjacency, degree, n, eta, reach,
            params.radius, params.neighbour_decay, params.links_per_birth, space.kinds, space.coord_start,
        )
        bar.step(n)
    bar.close()
    indptr, indices = _to_csr(adjacency[:n], degree[:n])
    return PostureMap(weights[:n].copy(), indptr, indices, params)


@numba.njit(cache=True)
def _train_pass(samples, order, weights, adjacency, degree, n, eta, reach, radius, decay, links, kinds, cstart):
    cap = weights.shape[0]
    r2 = radius * radius
    d2 = np.empty(cap)
    depth = np.full(cap, -1, dtype=np.int64)
    queue = np.empty(cap, dtype=np.int64)
    moved = np.empty(samples.shape[1])
    for s in range(order.shape[0]):
        x = samples[order[s]]
        winner, best = nearest_row(x, weights, n, kinds, cstart, d2)
        if best > r2 and n < cap:
            _give_birth(x, weights, adjacency, degree, d2, n, winner, r2, links, kinds, cstart)
            n += 1
            continue
        _moved_toward(weights[winner], x, eta, kinds, cstart, moved)
        for k in range(moved.shape[0]):
            weights[winner, k] = moved[k]
        if reach > 0 and decay > 0:
            _update_neighbours(x, weights, adjacency, degree, winner, eta, reach, decay, r2, depth, queue, kinds,
                               cstart, moved)
    return n


@numba.njit(cache=True)
def _moved_toward(w, x, eta, kinds, cstart, out):
    """``out`` ← ``w`` moved a share ``eta`` toward ``x``, joint by joint (see the module notes)."""
    for j in range(kinds.shape[0]):
        a, b = cstart[j], cstart[j + 1]
        if kinds[j] == BALL:
            sign = 1.0
            if w[a] * x[a] + w[a + 1] * x[a + 1] + w[a + 2] * x[a + 2] + w[a + 3] * x[a + 3] < 0.0:
                sign = -1.0
            out[a], out[a + 1], out[a + 2], out[a + 3] = qnormalise(
                w[a] + eta * (sign * x[a] - w[a]), w[a + 1] + eta * (sign * x[a + 1] - w[a + 1]),
                w[a + 2] + eta * (sign * x[a + 2] - w[a + 2]), w[a + 3] + eta * (sign * x[a + 3] - w[a + 3]))
        else:
            for c in range(a, b):
                out[c] = wrap180(w[c] + eta * wrap180(x[c] - w[c]))


@numba.njit(cache=True)
def _give_birth(x, weights, adjacency, degree, d2, n, nearest, r2, links, kinds, cstart):
    for k in range(x.shape[0]):
        weights[n, k] = x[k]
    _link(adjacency, degree, n, nearest)
    touching = 4.0 * r2  # (2R)^2: the two neurons' radius-R balls overlap
    # d2 holds lower bounds where the search could drop a neuron early: exact where it matters
    for i in range(n):
        if d2[i] <= touching:
            d2[i] = distance2(x, weights[i], kinds, cstart)
    for _ in range(links - 1):
        pick, pick_d = -1, touching
        for i in range(n):
            if d2[i] <= pick_d and not _linked(adjacency, degree, n, i):
                pick, pick_d = i, d2[i]
        if pick < 0:
            break
        _link(adjacency, degree, n, pick)


@numba.njit(cache=True)
def _linked(adjacency, degree, a, b):
    for j in range(degree[a]):
        if adjacency[a, j] == b:
            return True
    return False


@numba.njit(cache=True)
def _link(adjacency, degree, a, b):
    if degree[a] < adjacency.shape[1] and degree[b] < adjacency.shape[1]:
        adjacency[a, degree[a]] = b
        degree[a] += 1
        adjacency[b, degree[b]] = a
        degree[b] += 1


@numba.njit(cache=True)
def _update_neighbours(x, weights, adjacency, degree, winner, eta, reach, decay, r2, depth, queue, kinds, cstart,
                       moved):
    """Breadth-first over the graph up to ``reach`` links, moving neighbours that stay valid."""
    head, tail = 0, 1
    queue[0] = winner
    depth[winner] = 0
    while head < tail:
        node = queue[head]
        head += 1
        d = depth[node]
        if d >= reach:
            continue
        rate = eta * decay ** (d + 1)
        for j in range(degree[node]):
            other = adjacency[node, j]
            if depth[other] >= 0:
                continue
            depth[other] = d + 1
            queue[tail] = other
            tail += 1
            _moved_toward(weights[other], x, rate, kinds, cstart, moved)
            if within(x, moved, kinds, cstart, r2):
                for k in range(moved.shape[0]):
                    weights[other, k] = moved[k]
    for q in range(tail):
        depth[queue[q]] = -1


def _to_csr(adjacency: np.ndarray, degree: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    indptr = np.zeros(len(degree) + 1, dtype=np.int64)
    np.cumsum(degree, out=indptr[1:])
    rows = [np.sort(adjacency[i, : degree[i]]) for i in range(len(degree))]
    indices = np.concatenate(rows).astype(np.int64) if rows else np.zeros(0, dtype=np.int64)
    return indptr, indices


def audit(posture_map: PostureMap, samples: np.ndarray, space: PostureSpace) -> dict:
    """Validity figures: each neuron's distance to its nearest training posture (degrees)."""
    distance = nearest_distances(posture_map.weights, samples, space)
    radius = posture_map.params.radius
    return {
        "neurons": int(posture_map.n_neurons),
        "radius": float(radius),
        "max_distance_to_data": float(distance.max()),
        "mean_distance_to_data": float(distance.mean()),
        "neurons_beyond_radius": int(np.count_nonzero(distance > radius * (1 + 1e-9))),
        "valid": bool(np.all(distance <= radius * (1 + 1e-9))),
        "cap": int(posture_map.params.cap(samples.shape[0])),
        "reached_cap": bool(posture_map.n_neurons >= posture_map.params.cap(samples.shape[0])),
    }


def nearest_distances(points: np.ndarray, data: np.ndarray, space: PostureSpace) -> np.ndarray:
    """Per posture of ``points``, the posture distance to the nearest of ``data`` (degrees)."""
    out = np.empty(points.shape[0])
    _nearest_distances(np.ascontiguousarray(points, dtype=np.float64), np.ascontiguousarray(data, dtype=np.float64),
                       space.kinds, space.coord_start, out)
    return np.sqrt(out)


@numba.njit(cache=True)
def _nearest_distances(points, data, kinds, cstart, out):
    d2 = np.empty(data.shape[0])
    for i in range(points.shape[0]):
        if data.shape[0] == 0:
            out[i] = np.inf
            continue
        out[i] = nearest_row(points[i], data, data.shape[0], kinds, cstart, d2)[1]


LINE_EVERY_S = 5.0


class _Progress:
    """Training progress on stderr: a one-line bar on a terminal; with ``enabled`` True and no
    terminal (a log, CI), a plain line after a pass at most every ``LINE_EVERY_S`` seconds (a
    short training says nothing); silent for ``enabled`` None off a terminal and for False."""

    def __init__(self, total: int, enabled: bool | None) -> None:
        self.total, self.done = total, 0
        terminal = sys.stderr.isatty()
        self.bar = bool(enabled is not False and terminal)
        self.lines = bool(enabled and not terminal)
        self.start = time.perf_counter()
        self.printed = 0.0

    def step(self, neurons: int) -> None:
        self.done += 1
        seconds = time.perf_counter() - self.start
        if self.bar:
            filled = int(30 * self.done / max(self.total, 1))
            sys.stderr.write(f"\rtraining [{'#' * filled}{'.' * (30 - filled)}] pass {self.done}/{self.total}"
                             f"  {neurons} neurons  {seconds:.1f}s")
            sys.stderr.flush()
        elif self.lines and seconds - self.printed >= LINE_EVERY_S:
            self.printed = seconds
            print(f"training: pass {self.done}/{self.total}, {neurons} neurons, {seconds:.1f} s", file=sys.stderr,
                  flush=True)

    def close(self) -> None:
        if self.bar:
            sys.stderr.write("\n")
            sys.stderr.flush()
