"""The four operations, shared by the HTTP routes and the WebSocket stream.

Each takes a model entry and a validated request and returns the contract's answer body as
plain dicts (built by ``iik_core.serialize``). The routes time these calls for
``Server-Timing``: search, refinement and assembling the dicts are inside, parsing and JSON
encoding are not.

Work that could hold the event loop for more than about a millisecond (big batches, long
refinements, large candidate searches) is run in the thread pool instead, so one heavy request
does not delay the answers of every other connection.
"""
from __future__ import annotations

import time
from collections.abc import Callable
from itertools import chain

import numpy as np
from starlette.concurrency import run_in_threadpool

from iik_core.serialize import batch_to_dicts, solution_to_dict
from iik_core.solver import DEFAULT_MAX_ITERATIONS

from .bodies import PlainSolve
from .errors import ApiError
from .registry import ModelEntry
from .schemas import BatchRequest, CandidatesRequest, RefineRequest, SolveRequest

# Rough cost units (one unrefined solve or one refinement iteration ≈ 1–5 µs each). Above
# this, the work goes to a thread. A default single refine (≤ 100 iterations) stays inline.
INLINE_WORK = 600


def solve(entry: ModelEntry, req: SolveRequest) -> dict:
    if not req.refine:  # the hot path: the neuron's answer is encoded already
        return entry.neuron_answer(*entry.solver.lookup(req.target))
    solution = entry.solver.solve(req.target, req.refine, req.tolerance, req.max_iterations)
    return solution_to_dict(entry.limb, solution)


def solve_batch(entry: ModelEntry, req: BatchRequest) -> dict:
    if not req.targets:
        return {"solutions": []}  # the core's refined batch cannot stack zero answers
    targets = _stack(req.targets)
    batch = entry.solver.solve_batch(targets, req.refine, req.tolerance, req.max_iterations)
    return {"solutions": batch_to_dicts(entry.limb, batch)}


def candidates(entry: ModelEntry, req: CandidatesRequest) -> dict:
    found = entry.solver.candidates(req.target, req.max_candidates, req.max_distance)
    return {"candidates": [solution_to_dict(entry.limb, s) for s in found]}


def refine(entry: ModelEntry, req: RefineRequest) -> dict:
    if len(req.dofs) != entry.dof:
        raise ApiError(
            422, "invalid_request",
            f"dofs: model {entry.id} has {entry.dof} DOF, got {len(req.dofs)} values",
            [{"field": "dofs", "message": f"must hold {entry.dof} numbers, got {len(req.dofs)}"}],
        )
    solution = entry.solver.refine(req.target, req.dofs, req.tolerance, req.max_iterations)
    return solution_to_dict(entry.limb, solution)


OPERATIONS: dict[str, tuple[type, Callable[[ModelEntry, object], dict]]] = {
    "solve": (SolveRequest, solve),
    "candidates": (CandidatesRequest, candidates),
    "refine": (RefineRequest, refine),
}


def work_of(req) -> int:
    """Estimated cost of a request in :data:`INLINE_WORK` units."""
    if type(req) is PlainSolve:  # the frame-rate case first
        return 1
    if isinstance(req, CandidatesRequest):
        return 20 * req.max_candidates
    iterations = 1
    if isinstance(req, RefineRequest) or getattr(req, "refine", False):
        iterations = DEFAULT_MAX_ITERATIONS if req.max_iterations is None else max(req.max_iterations, 1)
    count = len(req.targets) if isinstance(req, BatchRequest) else 1
    return count * iterations


def guarded(operation: Callable, entry: ModelEntry, req) -> dict:
    """``operation(entry, req)``, with the core's ValueError reported as a 422.

    The core refuses shapes and values it cannot use; the schemas catch those first, this
    keeps any that slip through a client error rather than a 500.
    """
    try:
        return operation(entry, req)
    except ValueError as err:
        raise ApiError(422, "invalid_request", (str(err).splitlines() or ["invalid request"])[0][:300]) from None


def run_timed(operation: Callable, entry: ModelEntry, req) -> tuple[dict, float]:
    """The answer and the seconds it took to compute and assemble it."""
    start = time.perf_counter()
    result = guarded(operation, entry, req)
    return result, time.perf_counter() - start


async def run(operation: Callable, entry: ModelEntry, req) -> tuple[dict, float]:
    """Run inline or, when heavy, in the thread pool; returns (answer, compute seconds)."""
    if work_of(req) <= INLINE_WORK:
        return run_timed(operation, entry, req)
    return await run_in_threadpool(run_timed, operation, entry, req)


def _stack(targets: list[list[float]]) -> np.ndarray:
    # fromiter over the flattened list is ~2x faster than np.asarray on a list of lists.
    flat = np.fromiter(chain.from_iterable(targets), dtype=np.float64, count=3 * len(targets))
    return flat.reshape(-1, 3)
