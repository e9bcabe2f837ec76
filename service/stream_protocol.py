"""The WebSocket stream's protocol: a message in, its answer out (encoded JSON).

``/v1/stream`` (service/routes/stream.py) only moves frames; what a message means is decided
here, in one place: reading it, checking its envelope (``id``, ``op``, ``model``), the
stream's own keys (``track``, ``reset``), the request's body (with the HTTP routes' schemas,
through :func:`~.bodies.validate`), its work against the budget, and answering it.

A message is one request object or an array of them; the answer is one answer object or an
array in the same order. A :class:`Session` serves one connection: it answers its messages one
after another, so answers come back in the order they were sent, and it keeps the connection's
tracks (see :mod:`.tracks`). A message asking for more work than the budget gets
``too_much_work`` answers; heavy messages (large arrays, long refinements) and large ones
(parsing) are handled on the heavy-work threads (see :mod:`.work`) so they do not hold up other
connections, and their work stops if the client disconnects meanwhile.

A bad message, or a bad request inside an array, gets an error answer (``id`` null when no id
could be read or echoed) and the connection stays open. During the start-up's background
warm-up a request that needs kernels still compiling waits for them within its deadline, else
gets a ``warming`` error answer (service/warmup.py); the messages after it wait their turn.

**Ids** are echoed exactly. The JSON parser reads an integer outside 64 bits as the nearest
float; such an id (rare: a float of integral value beyond ±2⁶³ somewhere in it) is read again
from the message's text, keeping the integer's digits, and echoed as written.
"""
from __future__ import annotations

import asyncio
import json
import logging

from typing import Annotated

import orjson
from pydantic import Field, TypeAdapter, ValidationError
from starlette.websockets import WebSocket

from . import codec, compute, metrics
from .bodies import check_batch_size, decode, plain_solve, validate
from .deps import OFFLOAD_BYTES
from .errors import ApiError, describe, from_validation, unknown_model
from .schemas import SolutionField
from .registry import ModelRegistry
from .settings import Settings
from .tracks import TrackedSolve, TrackTable, parse_track, valid_track_name
from .warmup import after_warm_up, needs, still_warming
from .work import ClientGone, Ticket, submit, too_much_work

log = logging.getLogger("iik.service")

_ENVELOPE = ("id", "op", "model")
# A track's frame is always refined: its work is that of a refinement, whatever its request says.
TRACKED_WORK = compute.DEFAULT_MAX_ITERATIONS
_, SOLVE = compute.OPERATIONS["solve"]  # what the general path answers an untracked solve with
# An id is echoed in its answer: one that could not be (nested past the encoder's depth), or
# that would make every answer huge, is refused (the answer's id is then null).
MAX_ID_CHARACTERS = 256
MAX_ID_BYTES = 1024
MAX_FIELDS_SEEN = 16
# Integers the parser keeps exact: beyond them it gives the nearest float.
_EXACT_INTS = (-(2 ** 63), 2 ** 64 - 1)


class Job:
    """One readable request: its id, the operation that answers it and the answer's ``fields``
    (None: all), or the error it got.

    A plain slotted class (not a frozen dataclass): one is built per request on the hot path.
    """

    __slots__ = ("id", "operation", "entry", "req", "work", "error", "fields")

    def __init__(self, request_id, operation=None, entry=None, req=None, work: int = 0,
                 error: ApiError | None = None, fields: tuple[str, ...] | None = None) -> None:
        self.id = request_id
        self.operation = operation
        self.entry = entry
        self.req = req
        self.work = work
        self.error = error
        self.fields = fields

    def answer(self) -> dict:
        if self.error is None:
            try:
                result = compute.guarded(self.operation, self.entry, self.req)
                return {"id": self.id, "result": result if self.fields is None else only(result, self.fields)}
            except ApiError as err:
                self.error = err
            except Exception:  # a bug, not the client's fault: logged, answered, connection kept
                log.exception("internal error answering a stream request (model %s)", self.entry.id)
                self.error = ApiError(500, "internal_error", "the service failed to answer; the error has been logged")
        metrics.ws_error(self.error.code)
        return {"id": self.id, "error": self.error.detail()}


class Session:
    """Turns one connection's messages into answers (encoded JSON text).

    With a ``websocket``, heavy work watches it: a message that arrives meanwhile waits in
    :attr:`incoming` for its turn, a disconnect stops the work.
    """

    def __init__(self, registry: ModelRegistry, settings: Settings, pool=None, websocket: WebSocket | None = None):
        self.registry = registry
        self.settings = settings
        self.tracks = TrackTable()
        self.pool = pool
        self.websocket = websocket
        self.incoming: asyncio.Future | None = None
        self.current: Job | list[Job] | None = None  # the message being answered, once parsed
        # The answer fields this connection has asked for (checked once), for its plain frames.
        self._fields_seen: dict[tuple, tuple[str, ...]] = {}

    async def receive(self) -> dict:
        if self.incoming is not None:
            incoming, self.incoming = self.incoming, None
            return await incoming
        return await self.websocket.receive()

    async def reply(self, text: str) -> bytes:
        limit = self.settings.ws_max_message_bytes
        # Characters first (bytes are at least as many); UTF-8 bytes only when they could differ.
        size = len(text) if len(text) > limit or 4 * len(text) <= limit else len(text.encode("utf-8", "replace"))
        if size > limit:
            return error_answer(None, ApiError(
                413, "message_too_large", f"the message has {size} bytes or more; the limit is {limit}"))
        self.current = None
        if size > OFFLOAD_BYTES and self.pool is not None:
            parsed = await self._offload(lambda ticket: self._parse_offloaded(text, ticket))
        else:
            parsed = self.parse(text)
        if isinstance(parsed, bytes):  # an error answer already
            return parsed
        self.current = parsed
        if not self.registry.warming.done:
            await self._after_warm_up(parsed)
        if type(parsed) is list:
            return await self._answer_all(parsed)
        if parsed.work <= compute.INLINE_WORK:  # the common case: answer right here
            return codec.dumps(parsed.answer())
        return await self._offload(lambda ticket: codec.dumps(parsed.answer()))

    def _parse_offloaded(self, text: str, ticket: Ticket):
        """:meth:`parse` on a heavy-work thread. A client that left while its message was parsed
        (a large one takes a second or more) stopped that work: counted as heavy work is, where
        it stops."""
        parsed = self.parse(text)
        if ticket.cancelled:
            metrics.refused("client_gone")
        return parsed

    async def _after_warm_up(self, parsed: Job | list[Job]) -> None:
        """Wait for the entry points the message's requests need that are still compiling; a
        request whose entry points are not ready within the deadline gets a ``warming`` error
        answer naming them (the others are answered)."""
        warming = self.registry.warming
        jobs = parsed if type(parsed) is list else [parsed]
        wanted = {}
        for job in jobs:
            if job.error is None:
                names = needs(job.req, tracked=type(job.operation) is TrackedSolve)
                if not warming.ready(names):
                    wanted[job] = names
        if not wanted:
            return
        every = tuple(dict.fromkeys(name for names in wanted.values() for name in names))
        try:
            await after_warm_up(warming, every, self.settings.request_timeout)
        except ApiError:
            for job, names in wanted.items():
                if not warming.ready(names):
                    job.error = still_warming(warming, names)

    def interrupted(self) -> bytes:
        """The answer to the message being computed when the server's shutdown grace ran out:
        ``shutting_down`` for each of its requests, with their ids."""
        err = ApiError(503, "shutting_down", "the server stopped before this request was answered; send it again")
        current = self.current
        if current is None:
            return error_answer(None, err)
        if type(current) is list:
            return codec.dumps([{"id": job.id, "error": err.detail()} for job in current])
        return codec.dumps({"id": current.id, "error": err.detail()})

    # --- reading a message -----------------------------------------------------------------------

    def parse(self, text: str) -> Job | list[Job] | bytes:
        """The message's jobs, or the encoded error answer of a message that has none."""
        try:
            data = decode(text, "the message")
        except ApiError as err:
            return error_answer(None, err)
        if type(data) is not list:
            job = self.prepare(data)
            if job.work > self.settings.work_budget:
                job = Job(job.id, error=too_much_work(job.work, self.settings.work_budget))
            if job.id is not None and type(job.id) is not int and type(job.id) is not str and rounded(job.id):
                job.id = exact_ids(text)[0]
            return job
        try:
            check_batch_size(data, self.settings.batch_limit, "message")
        except ApiError as err:
            return error_answer(None, err)
        jobs = [self.prepare(item) for item in data]
        total = sum(job.work for job in jobs)
        if total > self.settings.work_budget:
            refused = too_much_work(total, self.settings.work_budget, f"the message's {len(jobs)} requests")
            jobs = [Job(job.id, error=job.error or refused) for job in jobs]
        _echo_exactly(text, jobs)
        return jobs

    def prepare(self, item) -> Job:
        """Validate one request object; problems become an error job with whatever id it has."""
        job = self._plain_frame(item)
        if job is not None:
            return job
        if not isinstance(item, dict):
            return Job(None, error=ApiError(
                422, "invalid_request", "a request must be a JSON object with id, op and model"))
        request_id = item.get("id")
        if type(request_id) is not int and (type(request_id) is not str or len(request_id) > MAX_ID_CHARACTERS):
            problem = _id_problem(request_id)
            if problem is not None:
                return Job(None, error=ApiError(422, "invalid_request", f"id: {problem}",
                                                [{"field": "id", "message": problem}]))
        op, model_id = item.get("op"), item.get("model")
        if type(op) is not str or op not in compute.OPERATIONS:  # a list or object is not hashable
            known = ", ".join(compute.OPERATIONS)
            return Job(request_id, error=ApiError(422, "unknown_op", f"op must be one of {known}, got {describe(op)}"))
        if not isinstance(model_id, str):
            return Job(request_id, error=ApiError(422, "invalid_request", "model must be a string SKELETON/LIMB"))
        entry = self.registry.get(model_id)
        if entry is None:
            return Job(request_id, error=unknown_model(model_id, self.registry.ids))
        schema, operation = compute.OPERATIONS[op]
        body = {k: v for k, v in item.items() if k not in _ENVELOPE}
        try:
            track = parse_track(body) if op == "solve" else _no_track(op, body)
            fields = self._fields(body.pop("fields")) if "fields" in body else None
            req = validate(schema, body)
        except ApiError as err:
            return Job(request_id, error=err)
        work = compute.work_of(req)
        if track is not None:
            operation = self.tracks.frame(*track)
            work = max(work, TRACKED_WORK)
        metrics.ws_request(op, model_id)
        return Job(request_id, operation, entry, req, work, fields=fields)

    def _plain_frame(self, item) -> Job | None:
        """A rig's every frame, exactly ``{"id", "op": "solve", "model", "target": [x, y, z]}``
        plus, for a tracked one, ``"track"``, and optionally ``"fields"`` (keys in any order),
        with an int or short string id, a served model, a valid track name, a plain target and
        fields the connection has already seen, checked by hand: the job :meth:`prepare` would
        build for it.

        ``None`` for anything else (another key, ``reset``, a bad or missing value): the
        general path then answers it, its errors worded as ever. Skipping the generic checks
        and the copy of the request's fields took a tracked frame's preparation from ~4.1 µs
        to ~2.3 µs (in process, request counting included).
        """
        if type(item) is not dict or not 4 <= len(item) <= 6:
            return None
        request_id, model_id, name = item.get("id"), item.get("model"), item.get("track")
        if (item.get("op") != "solve" or type(model_id) is not str
                or type(request_id) is not int and (type(request_id) is not str or len(request_id) > MAX_ID_CHARACTERS)):
            return None
        extra, fields = len(item) - 4, None  # keys besides id, op, model and target
        if "fields" in item:
            fields = self._fields_seen.get(_key(item["fields"]))
            if fields is None:
                return None
            extra -= 1
        if extra == 0:
            if name is not None:
                return None
            operation, work = SOLVE, 1
        elif extra == 1:  # it must be the track
            if type(name) is not str:
                return None
            operation, work = self.tracks.next_frame(model_id, name), TRACKED_WORK
            if operation is None:
                if not valid_track_name(name):
                    return None
                operation = self.tracks.frame(name, False)
        else:
            return None
        entry = self.registry.get(model_id)
        if entry is None:
            return None
        req = plain_solve(item.get("target"))  # with the other keys present, the last is this one or none
        if req is None:
            return None
        metrics.ws_request("solve", model_id)
        return Job(request_id, operation, entry, req, max(compute.work_of(req), work), fields=fields)

    def _fields(self, value) -> tuple[str, ...]:
        """The answer fields a request asks for, checked; remembered for the connection's next
        plain frames (a few kinds at most: a rig asks for the same ones every frame)."""
        fields = answer_fields(value)
        key = _key(value)
        if key is not None and len(self._fields_seen) < MAX_FIELDS_SEEN:
            self._fields_seen[key] = fields
        return fields

    # --- answering -------------------------------------------------------------------------------

    async def _answer_all(self, jobs: list[Job]) -> bytes:
        """The array's answers, encoded (on the heavy-work threads, with the computing, when heavy)."""
        if sum(job.work for job in jobs) <= compute.INLINE_WORK or self.pool is None:
            return codec.dumps([job.answer() for job in jobs])

        def answer_all(ticket: Ticket) -> bytes:
            answers = []
            for job in jobs:
                try:
                    ticket.check()
                except ApiError as err:  # the deadline: the rest are answered with it
                    job.error = job.error or err
                answers.append(job.answer())
            return codec.dumps(answers)

        return await self._offload(answer_all)

    async def _offload(self, fn):
        """``fn(ticket)`` on the heavy-work threads, stopped if the client disconnects meanwhile."""
        ticket = Ticket(self.settings.request_timeout)
        future = submit(self.pool, fn, ticket)
        if self.websocket is None:
            return await future
        if self.incoming is None:
            self.incoming = asyncio.ensure_future(self.websocket.receive())
        try:
            done, _ = await asyncio.wait((future, self.incoming), return_when=asyncio.FIRST_COMPLETED)
            if future not in done and self.incoming.result()["type"] == "websocket.disconnect":
                raise ClientGone()
            return await future  # a message that came meanwhile waits in self.incoming
        except BaseException:
            ticket.cancel()
            raise


def error_answer(request_id, err: ApiError) -> bytes:
    """The encoded answer of a message (or a request) that got ``err``."""
    metrics.ws_error(err.code)
    return codec.dumps({"id": request_id, "error": err.detail()})


# --- answer fields ---------------------------------------------------------------------------------

_FIELD_LIST = TypeAdapter(Annotated[list[SolutionField], Field(min_length=1)])


def answer_fields(value) -> tuple[str, ...]:
    """``fields`` checked as a batch's are (Solution field names, at least one), each once, in
    the order asked; 422 naming the entry that is not one."""
    try:
        names = _FIELD_LIST.validate_python(value)
    except ValidationError as err:
        raise from_validation(err, ("fields",)) from None
    return tuple(dict.fromkeys(names))


def only(result: dict, fields: tuple[str, ...]) -> dict:
    """An answer holding only ``fields`` of each Solution in it (plus ``warnings`` where there
    are some): a Solution itself, or each of a candidates answer."""
    found = result.get("candidates")
    if type(found) is list:
        return {"candidates": [_only(solution, fields) for solution in found]}
    return _only(result, fields)


def _only(solution: dict, fields: tuple[str, ...]) -> dict:
    kept = {name: solution[name] for name in fields}
    warnings = solution.get("warnings")
    if warnings:
        kept["warnings"] = warnings
    return kept


def _key(value) -> tuple | None:
    """``fields`` as a dictionary key, or None when it is not a short list of strings."""
    if type(value) is not list or not 0 < len(value) <= 2 * len(SolutionField.__args__):
        return None
    for name in value:
        if type(name) is not str:
            return None
    return tuple(value)


def _no_track(op: str, fields: dict) -> None:
    if "track" in fields or "reset" in fields:
        field = "track" if "track" in fields else "reset"
        raise ApiError(422, "invalid_request", f"{field}: only a solve request can name a track, not {op}",
                       [{"field": field, "message": f"only a solve request can name a track, not {op}"}])


def _id_problem(value) -> str | None:
    """Why an id cannot be echoed, or None (only for ids other than ints and short strings)."""
    try:
        # Encoded where it will be: inside an answer object, inside an array answer.
        size = len(codec.dumps([{"id": value}])) - 9
    except TypeError:  # orjson's JSONEncodeError: nested deeper than it encodes
        return "is nested too deeply to be echoed; use a number or a short string"
    if size > MAX_ID_BYTES:
        return f"is {size} bytes of JSON, over the {MAX_ID_BYTES} an id may have; use a number or a short string"
    return None


# --- ids echoed exactly ------------------------------------------------------------------------

def rounded(value) -> bool:
    """Whether an id as parsed may hold an integer the parser rounded: a float of integral value
    outside the integers it keeps exact, anywhere in it (an id is at most MAX_ID_BYTES of JSON)."""
    if type(value) is float:
        # An integer the parser kept is an int: a float this large may be one it rounded.
        return value.is_integer() and abs(value) >= 2.0 ** 63
    if type(value) is list:
        return any(rounded(v) for v in value)
    if type(value) is dict:
        return any(rounded(v) for v in value.values())
    return False


def _echo_exactly(text: str, jobs: list[Job]) -> None:
    """Give the jobs of an array message whose ids may have been rounded their ids as written."""
    if any(job.id is not None and type(job.id) is not int and type(job.id) is not str and rounded(job.id)
           for job in jobs):
        exact = exact_ids(text)
        for job, request_id in zip(jobs, exact):
            if job.id is not None:
                job.id = request_id


def exact_ids(text: str) -> list:
    """The ids of the message's requests (one for an object, one per item of an array; None where
    an item has none) with every integer as written: one outside what the fast parser keeps
    exact becomes a fragment of its own digits, which the encoder writes back unchanged. Only for
    a message already read (valid JSON); the standard library's parser is slower, but it keeps
    integers whole."""
    data = json.loads(text, parse_int=_whole_int)
    items = data if type(data) is list else [data]
    return [item.get("id") if type(item) is dict else None for item in items]


def _whole_int(digits: str):
    value = int(digits)
    if _EXACT_INTS[0] <= value <= _EXACT_INTS[1]:
        return value
    return orjson.Fragment(digits.encode())
