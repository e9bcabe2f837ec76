"""The four operations, shared by the HTTP routes and the WebSocket stream.

Each takes a model entry and a validated request and returns the contract's answer body as
plain dicts (built by ``iik_core.serialize``). The routes time these calls for
``Server-Timing``: search, refinement and assembling the dicts are inside, parsing and JSON
encoding are not.

Around the core calls this module does only unit bookkeeping, no IK: with ``limb_length`` the
request's lengths are scaled into the model's units and the answer's back (:class:`Scale`), and
a target far outside the limb's reach gets a ``warnings`` entry (a world-space or wrong-unit
target is the usual cause, and it would otherwise be only a silent ``reachable: false``).

Work that could hold the event loop for more than about a millisecond (big batches, long
refinements, large candidate searches) is run on the heavy-work threads instead (see
:mod:`.work`), so one heavy request does not delay the answers of every other connection; a
batch is computed in chunks, between which its deadline and its client are checked.
"""
from __future__ import annotations

import time
from collections.abc import Callable
from itertools import chain

import numpy as np
from iik_core.serialize import batch_to_dicts, limit_warning, solution_to_dict
from iik_core.solver import DEFAULT_MAX_ITERATIONS

from . import codec, columns, metrics, target_warnings
from .bodies import PlainSolve, check_batch_size, decode, validate
from .errors import ApiError
from .heavy import NoWorker
from .registry import ModelEntry
from .schemas import MAX_MAGNITUDE, BatchRequest, CandidatesRequest, RefineRequest, SolveRequest
from .work import ClientGone, Ticket, disconnected, offload, too_much_work

# Rough cost units (one unrefined solve or one refinement iteration ≈ 1–5 µs each). Above
# this, the work goes to a thread. A default single refine (≤ 100 iterations) stays inline.
INLINE_WORK = 600
# Work units per chunk of a batch: ~5-70 ms of computing between two checks of its ticket.
CHUNK_WORK = 20_000


# --- solve ---------------------------------------------------------------------------------------

def solve(entry: ModelEntry, req: SolveRequest) -> dict:
    """A Solution; tracked from ``req.previous`` when it is given."""
    if type(req) is PlainSolve:  # the hot path: a plain target, nothing to scale or weigh
        return _plain_answer(entry, req.target)
    previous = None if req.previous is None else _posture(entry, "previous", req.previous)
    refined = req.refine or previous is not None
    if not refined and req.orientation is None and req.hint is None and req.limb_length is None:
        return _plain_answer(entry, req.target)
    return _solved(entry, req, refined, previous)[0]


def solve_tracked(entry: ModelEntry, req: SolveRequest, previous) -> tuple[dict, object]:
    """A WebSocket track's frame: tracked from the track's last dofs ``previous`` (as the core
    returned them), or for its first frame (``previous`` None) the stateless refined answer,
    so what a track starts from does not depend on the request's ``refine`` flag. Returns the
    answer and the dofs to keep for the next frame."""
    if type(req) is PlainSolve and previous is not None:  # a rig's every frame: nothing to scale or weigh
        solution = entry.solver.track(req.target, previous)
        return _warn_if_off(entry, IDENTITY, req.target, req.target, _answer(entry, solution),
                            solution.reachable), solution.dofs
    if req.previous is not None:  # the request's own previous wins over the track's
        previous = _posture(entry, "previous", req.previous)
    return _solved(entry, req, True, previous)


def _solved(entry: ModelEntry, req, refined: bool, previous) -> tuple[dict, object]:
    scale = Scale.of(entry, req.limb_length)
    target = scale.point(req.target, "target")
    solution = entry.solver.solve(
        target, refined, scale.distance(req.tolerance), req.max_iterations,
        orientation=req.orientation, orientation_weight=req.orientation_weight,
        hint=scale.point(req.hint, "hint"), hint_weight=req.hint_weight, previous=previous, limits=req.limits,
    )
    return _finish(entry, scale, target, req.target, _answer(entry, solution), solution.reachable), solution.dofs


def _plain_answer(entry: ModelEntry, target) -> dict:
    """An unrefined answer to a plain target: its expected posture (the core's plain solve)."""
    solution = entry.solver.solve(target)
    answer = solution_to_dict(entry.limb, solution)
    x, y, z = target
    if not solution.reachable or x * x + y * y + z * z > entry.far_squared:  # a reachable target: two compares
        warning = target_warning(entry, target, target, IDENTITY, solution.reachable)
        if warning is not None:
            answer["warnings"] = [warning]
    return answer


def _answer(entry: ModelEntry, solution) -> dict:
    """A Solution dict; an answer that soft limits let leave a joint's region says so."""
    answer = solution_to_dict(entry.limb, solution)
    if solution.outside_joint >= 0:
        answer["warnings"] = [limit_warning(entry.limb, solution.outside_joint, solution.limit_excess_deg)]
    return answer


# --- batch -----------------------------------------------------------------------------------

def solve_batch(entry: ModelEntry, req: BatchRequest, ticket: Ticket | None = None, form: str = "json"):
    """The batch's answer: ``{"solutions": [...]}`` (all fields, or ``req.fields``), or with
    ``form="npy"`` the encoded ``.npy`` file (see :mod:`.columns`)."""
    npy_fields = columns.check_npy_fields(req.fields) if form == "npy" else None
    count = len(req.targets)
    orientations = _per_target(req.orientations, "orientations", count)
    hints = _per_target(req.hints, "hints", count)
    previous = None
    if req.previous is not None:
        if not req.sequence:
            raise _invalid("previous", "only applies with \"sequence\": true (the frame the sequence moves on from)")
        previous = _posture(entry, "previous", req.previous)
    if npy_fields is not None and not count:
        return columns.npy({}, npy_fields, 0, _shapes(entry))
    if not count:
        return {"solutions": []}  # the core's refined batch cannot stack zero answers
    scale = Scale.of(entry, req.limb_length)
    targets = scale.points(_stack(req.targets), "targets")
    if (npy_fields is None and req.fields is None and not req.refine and not req.sequence and scale is IDENTITY
            and orientations is None and hints is None):
        return _plain_answers(entry, req.targets, targets)
    if hints is not None:
        hints = [scale.point(h, f"hints[{i}]") for i, h in enumerate(hints)]
    first_untracked = req.sequence and previous is None
    batches = []
    step = max(1, CHUNK_WORK // max(1, work_of(req) // count))
    for start in range(0, count, step):
        if ticket is not None:
            ticket.check()
        part = slice(start, start + step)
        batch = entry.solver.solve_batch(
            targets[part], req.refine, scale.distance(req.tolerance), req.max_iterations,
            orientations=orientations and orientations[part], hints=hints and hints[part],
            orientation_weight=req.orientation_weight, hint_weight=req.hint_weight,
            sequence=req.sequence, previous=previous, limits=req.limits,
        )
        batches.append(batch)
        if req.sequence:  # the next chunk moves on from this one's last frame, as one track
            previous = batch.dofs[-1]
    if npy_fields is not None:
        return columns.npy(columns.columns(batches, scale, first_untracked), npy_fields, count, _shapes(entry))
    if req.fields is not None and "joints" not in req.fields:
        solutions = columns.rows(columns.columns(batches, scale, first_untracked), req.fields)
    else:
        solutions = list(chain.from_iterable(batch_to_dicts(entry.limb, batch) for batch in batches))
        if first_untracked:
            # The contract's "first frame untracked": it is the stateless answer (the batch's one
            # tracked flag covers the frames after it).
            solutions[0]["tracked"] = False
        scale.answers(solutions)
        if req.fields is not None:  # in the order asked, as the column path has them
            keep = list(dict.fromkeys(req.fields))
            solutions = [{k: s[k] for k in keep} for s in solutions]
    reachable = np.concatenate([batch.reachable for batch in batches])
    _warn_outside(entry, solutions, batches)
    _warn_each(entry, solutions, req.targets, targets, scale, reachable)
    return {"solutions": solutions}


def _warn_outside(entry: ModelEntry, solutions: list, batches: list) -> None:
    """The limit warning of every answer soft limits let leave a region (see :func:`_answer`)."""
    joints = [b.outside_joints for b in batches if b.outside_joints is not None]
    if not joints:
        return
    excesses = np.concatenate([b.limit_excesses for b in batches if b.limit_excesses is not None])
    outside = np.concatenate(joints)
    for i in np.flatnonzero(outside >= 0).tolist():
        solutions[i].setdefault("warnings", []).append(
            limit_warning(entry.limb, int(outside[i]), float(excesses[i])))


def _plain_answers(entry: ModelEntry, caller_targets, targets: np.ndarray) -> dict:
    """An unrefined batch of plain targets: their expected postures, in one compiled call."""
    batch = entry.solver.solve_batch(targets)
    solutions = batch_to_dicts(entry.limb, batch)
    _warn_each(entry, solutions, caller_targets, targets, IDENTITY, batch.reachable)
    return {"solutions": solutions}


def _shapes(entry: ModelEntry) -> dict[str, tuple]:
    return columns.shapes(entry.dof, len(entry.limb.joint_names) + 1)


# --- candidates and refine -------------------------------------------------------------------

def candidates(entry: ModelEntry, req: CandidatesRequest) -> dict:
    scale = Scale.of(entry, req.limb_length)
    target = scale.point(req.target, "target")
    found = entry.solver.candidates(
        target, req.max_candidates, scale.distance(req.max_distance),
        orientation=req.orientation, orientation_weight=req.orientation_weight,
        hint=scale.point(req.hint, "hint"), hint_weight=req.hint_weight,
    )
    answers = scale.answers([solution_to_dict(entry.limb, s) for s in found])
    return _warn_if_off(entry, scale, target, req.target, {"candidates": answers},
                        any(answer["reachable"] for answer in answers))


def refine(entry: ModelEntry, req: RefineRequest) -> dict:
    dofs = _posture(entry, "dofs", req.dofs)
    scale = Scale.of(entry, req.limb_length)
    target = scale.point(req.target, "target")
    solution = entry.solver.refine(
        target, dofs, scale.distance(req.tolerance), req.max_iterations,
        orientation=req.orientation, orientation_weight=req.orientation_weight,
        hint=scale.point(req.hint, "hint"), hint_weight=req.hint_weight, limits=req.limits,
    )
    return _finish(entry, scale, target, req.target, _answer(entry, solution), solution.reachable)


OPERATIONS: dict[str, tuple[type, Callable[[ModelEntry, object], dict]]] = {
    "solve": (SolveRequest, solve),
    "candidates": (CandidatesRequest, candidates),
    "refine": (RefineRequest, refine),
}


# --- scale and warnings ------------------------------------------------------------------------

class Scale:
    """Lengths between the caller's units (``limb_length``) and the model's.

    ``to_model`` = model limb length / caller's limb length. Targets, hints, ``tolerance`` and
    ``max_distance`` are multiplied by it on the way in; positions, end effectors and errors
    are divided on the way out. Angles (dofs, orientations) do not change with size.
    """

    __slots__ = ("to_model", "to_caller", "caller_length")

    def __init__(self, model_length: float, caller_length: float | None) -> None:
        self.caller_length = caller_length
        if caller_length is None or caller_length == model_length:
            self.to_model = self.to_caller = None
        else:
            self.to_model = model_length / caller_length
            self.to_caller = caller_length / model_length

    @classmethod
    def of(cls, entry: ModelEntry, caller_length: float | None) -> "Scale":
        return IDENTITY if caller_length is None else cls(entry.limb.limb_length, caller_length)

    def point(self, value, field: str):
        if value is None or self.to_model is None:
            return value
        scaled = [v * self.to_model for v in value]
        if not all(abs(v) <= MAX_MAGNITUDE for v in scaled):
            raise self._overflow(field)
        return scaled

    def points(self, values: np.ndarray, field: str) -> np.ndarray:
        if self.to_model is None:
            return values
        with np.errstate(over="ignore"):  # an overflow is refused just below, by name
            scaled = values * self.to_model
        if not np.all(np.abs(scaled) <= MAX_MAGNITUDE):
            raise self._overflow(field)
        return scaled

    def distance(self, value: float | None) -> float | None:
        if value is None or self.to_model is None:
            return value
        return min(value * self.to_model, MAX_MAGNITUDE)

    def answer(self, solution: dict) -> dict:
        """One Solution dict's lengths back in the caller's units (in place)."""
        k = self.to_caller
        if k is not None:
            positions = [[x * k, y * k, z * k] for x, y, z in solution["positions"]]
            solution["positions"], solution["end_effector"] = positions, positions[-1]
            solution["error"] = solution["error"] * k
        return solution

    def answers(self, solutions: list[dict]) -> list[dict]:
        if self.to_caller is not None:
            for solution in solutions:
                self.answer(solution)
        return solutions

    def _overflow(self, field: str) -> ApiError:
        return _invalid("limb_length", f"{self.caller_length:g} puts {field} beyond ±{MAX_MAGNITUDE:g} model units "
                                       "once scaled to the model's limb length")


IDENTITY = Scale(1.0, None)


def target_warning(entry: ModelEntry, model_target, caller_target, scale: Scale, reachable: bool) -> str | None:
    """The warning for a target out of reach or far (see :mod:`.target_warnings`, which words it)."""
    return target_warnings.target_warning(entry.model, model_target, caller_target, reachable,
                                          scale.caller_length, scale.to_caller)


def _finish(entry: ModelEntry, scale: Scale, model_target, caller_target, solution: dict, reachable: bool) -> dict:
    return _warn_if_off(entry, scale, model_target, caller_target, scale.answer(solution), reachable)


def _warn_if_off(entry: ModelEntry, scale: Scale, model_target, caller_target, answer: dict, reachable: bool) -> dict:
    warning = target_warning(entry, model_target, caller_target, scale, reachable)
    if warning is not None:
        answer.setdefault("warnings", []).append(warning)
    return answer


def _warn_each(entry: ModelEntry, solutions: list, caller_targets, targets: np.ndarray, scale: Scale,
               reachable: np.ndarray) -> None:
    """:func:`target_warning` for a batch: only the targets out of reach or far are looked at."""
    suspect = ~np.asarray(reachable, dtype=bool) | (np.einsum("ij,ij->i", targets, targets) > entry.far_squared)
    for i in np.flatnonzero(suspect).tolist():
        warning = target_warning(entry, targets[i].tolist(), caller_targets[i], scale, bool(reachable[i]))
        if warning is not None:
            solutions[i].setdefault("warnings", []).append(warning)


# --- checks that need the model or the whole body -----------------------------------------------

def _posture(entry: ModelEntry, field: str, dofs: list[float]) -> list[float]:
    if len(dofs) != entry.dof:
        raise ApiError(
            422, "invalid_request",
            f"{field}: model {entry.id} has {entry.dof} DOF, got {len(dofs)} values",
            [{"field": field, "message": f"must hold {entry.dof} numbers, got {len(dofs)}"}],
        )
    return dofs


def _per_target(values: list | None, field: str, count: int) -> list | None:
    if values is not None and len(values) != count:
        raise _invalid(field, f"must hold one entry per target ({count}), got {len(values)}")
    return values


def _invalid(field: str, problem: str) -> ApiError:
    return ApiError(422, "invalid_request", f"{field}: {problem}", [{"field": field, "message": problem}])


# --- running -----------------------------------------------------------------------------------

def work_of(req) -> int:
    """Estimated cost of a request in :data:`INLINE_WORK` units."""
    if type(req) is PlainSolve:  # the frame-rate case first
        return 1
    if isinstance(req, CandidatesRequest):
        return 20 * req.max_candidates
    iterations = 1
    if (isinstance(req, RefineRequest) or req.refine or req.previous is not None
            or isinstance(req, BatchRequest) and req.sequence):
        iterations = DEFAULT_MAX_ITERATIONS if req.max_iterations is None else max(req.max_iterations, 1)
    count = len(req.targets) if isinstance(req, BatchRequest) else 1
    return count * iterations


def guarded(operation: Callable, entry: ModelEntry, req, *extra) -> dict:
    """``operation(entry, req, *extra)``, with the core's ValueError reported as a 422.

    The core refuses shapes and values it cannot use; the schemas catch those first, this
    keeps any that slip through a client error rather than a 500.
    """
    try:
        return operation(entry, req, *extra)
    except ValueError as err:
        raise ApiError(422, "invalid_request", (str(err).splitlines() or ["invalid request"])[0][:300]) from None


def encoded_timed(operation: Callable, entry: ModelEntry, req, *extra) -> tuple[bytes, float]:
    """The encoded answer and the seconds it took to compute and assemble it (not to encode)."""
    start = time.perf_counter()
    result = guarded(operation, entry, req, *extra)
    seconds = time.perf_counter() - start
    return (result if type(result) is bytes else codec.dumps(result)), seconds  # bytes: encoded already


async def run(operation: Callable, call, *extra) -> tuple[bytes, float]:
    """Answer a compute route's ``call`` inline or, when heavy, in a heavy-work process (see
    :mod:`.heavy`) or on the heavy-work threads (stopped at its deadline or when its client
    disconnects); returns (the encoded answer, compute seconds). ``extra`` goes to a batch after
    its ticket (its form). A ``call`` without a request object (``req`` None) has a body the
    route left unread for a heavy-work process."""
    if call.req is not None and call.work <= INLINE_WORK:
        return encoded_timed(operation, call.entry, call.req, *((None, *extra) if extra else ()))
    request = call.request
    settings = request.app.state.settings
    heavy = request.app.state.heavy
    if heavy is not None and heavy.serves(call.entry):
        answered = await _in_a_process(heavy, operation, call, extra[0] if extra else "json", settings)
        if answered is not None:
            return answered
    if call.req is None:  # no worker took it after all (one died, or its model changed): read it here
        call.req = await offload(request.app.state.pool, lambda _: _parsed(operation, call.raw, settings),
                                 Ticket(settings.request_timeout))
        call.work = work_of(call.req)
    entry, req = call.entry, call.req
    chunked = operation is solve_batch

    def job(ticket: Ticket) -> tuple[bytes, float]:
        ticket.check()  # it may have waited for a thread past its deadline
        if chunked:
            return encoded_timed(operation, entry, req, ticket, *extra)
        return encoded_timed(operation, entry, req)

    return await offload(request.app.state.pool, job, Ticket(settings.request_timeout), request.receive)


_ROUTE_OF = {solve: "solve", solve_batch: "solve/batch", candidates: "candidates", refine: "refine"}
_SCHEMA_OF = {solve: SolveRequest, solve_batch: BatchRequest, candidates: CandidatesRequest, refine: RefineRequest}


async def _in_a_process(heavy, operation: Callable, call, form: str, settings) -> tuple[bytes, float] | None:
    """The route's answer computed in a heavy-work process: its bytes and compute seconds, or
    its error raised here as the route would raise it; None when no worker took the job (it is
    then the threads')."""
    head = {"route": _ROUTE_OF[operation], "model": call.entry.id, "form": form}
    deadline = time.monotonic() + settings.request_timeout
    try:
        reply, body = await heavy.run(head, call.raw, deadline, disconnected(call.request.receive))
    except NoWorker:
        return None
    except ClientGone:
        metrics.refused("client_gone")
        raise
    if reply.get("gone"):
        raise ClientGone()
    if reply["status"] != 200:
        code, message, fields, headers = reply["error"]
        raise ApiError(reply["status"], code, message, fields, headers)
    return body, reply["seconds"]


def _parsed(operation: Callable, raw: bytes, settings):
    data = decode(raw)
    if operation is solve_batch:
        check_batch_size(data, settings.batch_limit)
    req = validate(_SCHEMA_OF[operation], data)
    work = work_of(req)
    if work > settings.work_budget:
        raise too_much_work(work, settings.work_budget)
    return req


def _stack(targets: list[list[float]]) -> np.ndarray:
    # fromiter over the flattened list is ~2x faster than np.asarray on a list of lists.
    flat = np.fromiter(chain.from_iterable(targets), dtype=np.float64, count=3 * len(targets))
    return flat.reshape(-1, 3)
