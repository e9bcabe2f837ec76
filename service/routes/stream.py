"""``/v1/stream``: the WebSocket for targets at frame rate.

A message is one request object or an array of them; the answer is one answer object or an
array in the same order. Each connection is served by its own task and answers its messages
one after another, so answers come back in the order they were sent while other connections
go on independently. Heavy messages (large arrays, long refinements) are computed in the
thread pool so they do not hold up other connections.

A ``solve`` request may name a ``"track"`` (see :mod:`..tracks`): the connection keeps each
track's last answer and answers its next frame as tracked from it.

A bad message, or a bad request inside an array, gets an error answer (``id`` null when no id
could be read) and the connection stays open. Messages larger than the configured limit are
answered with a ``message_too_large`` error without being parsed; frames above the transport's
hard limit (4× that) close the connection with code 1009.
"""
from __future__ import annotations

import logging

from fastapi import APIRouter, WebSocket
from starlette.concurrency import run_in_threadpool
from starlette.websockets import WebSocketDisconnect

from .. import codec, compute
from ..bodies import check_batch_size, decode, validate
from ..deps import RegistryDep, SettingsDep
from ..errors import ApiError, describe, unknown_model
from ..registry import ModelRegistry
from ..settings import Settings
from ..tracks import TrackTable, parse_track

router = APIRouter(tags=["stream"])
log = logging.getLogger("iik.service")

_ENVELOPE = ("id", "op", "model")


class Job:
    """One readable request: its id and the operation that answers it, or the error it got.

    A plain slotted class (not a frozen dataclass): one is built per request on the hot path.
    """

    __slots__ = ("id", "operation", "entry", "req", "work", "error")

    def __init__(self, request_id, operation=None, entry=None, req=None, work: int = 0,
                 error: ApiError | None = None) -> None:
        self.id = request_id
        self.operation = operation
        self.entry = entry
        self.req = req
        self.work = work
        self.error = error

    def answer(self) -> dict:
        if self.error is None:
            try:
                return {"id": self.id, "result": compute.guarded(self.operation, self.entry, self.req)}
            except ApiError as err:
                self.error = err
            except Exception:  # a bug, not the client's fault: logged, answered, connection kept
                log.exception("internal error answering a stream request (model %s)", self.entry.id)
                self.error = ApiError(500, "internal_error", "the service failed to answer; the error has been logged")
        return {"id": self.id, "error": self.error.detail()}


class Session:
    """Turns one connection's messages into answers (encoded JSON text)."""

    def __init__(self, registry: ModelRegistry, settings: Settings) -> None:
        self.registry = registry
        self.settings = settings
        self.tracks = TrackTable()

    async def reply(self, text: str) -> bytes:
        if len(text) > self.settings.ws_max_message_bytes:
            return _error(None, ApiError(
                413, "message_too_large",
                f"the message has {len(text)} characters; the limit is {self.settings.ws_max_message_bytes}"))
        try:
            data = decode(text, "the message")
        except ApiError as err:
            return _error(None, err)
        if type(data) is list:
            try:
                check_batch_size(data, self.settings.batch_limit, "message")
            except ApiError as err:
                return _error(None, err)
            jobs = [self.prepare(item) for item in data]
            return codec.dumps(await _answer_all(jobs))
        job = self.prepare(data)
        if job.work <= compute.INLINE_WORK:  # the common case: answer right here
            return codec.dumps(job.answer())
        return codec.dumps(await run_in_threadpool(job.answer))

    def prepare(self, item) -> Job:
        """Validate one request object; problems become an error job with whatever id it has."""
        if not isinstance(item, dict):
            return Job(None, error=ApiError(
                422, "invalid_request", "a request must be a JSON object with id, op and model"))
        request_id = item.get("id")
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
        fields = {k: v for k, v in item.items() if k not in _ENVELOPE}
        try:
            track = parse_track(fields) if op == "solve" else _no_track(op, fields)
            req = validate(schema, fields)
        except ApiError as err:
            return Job(request_id, error=err)
        work = compute.work_of(req)
        if track is not None:
            operation = self.tracks.frame(*track)
            work = max(work, compute.DEFAULT_MAX_ITERATIONS)  # a track's frame is always refined
        return Job(request_id, operation, entry, req, work)


def _no_track(op: str, fields: dict) -> None:
    if "track" in fields or "reset" in fields:
        field = "track" if "track" in fields else "reset"
        raise ApiError(422, "invalid_request", f"{field}: only a solve request can name a track, not {op}",
                       [{"field": field, "message": f"only a solve request can name a track, not {op}"}])


async def _answer_all(jobs: list[Job]) -> list[dict]:
    if sum(job.work for job in jobs) <= compute.INLINE_WORK:
        return [job.answer() for job in jobs]
    return await run_in_threadpool(lambda: [job.answer() for job in jobs])


@router.websocket("/v1/stream")
async def stream(websocket: WebSocket, registry: RegistryDep, settings: SettingsDep) -> None:
    await websocket.accept()
    session = Session(registry, settings)
    try:
        while True:
            message = await websocket.receive()
            if message["type"] == "websocket.disconnect":
                return
            text = _text_of(message)
            reply = await session.reply(text) if text is not None else _error(
                None, ApiError(422, "invalid_message", "binary frames must hold UTF-8 JSON text"))
            await websocket.send({"type": "websocket.send", "text": reply.decode()})
    except (WebSocketDisconnect, OSError):
        return  # the client left while we were answering


def _text_of(message: dict) -> str | None:
    text = message.get("text")
    if text is not None:
        return text
    # Binary frames are accepted when they hold UTF-8 JSON: some engines' sockets only send binary.
    try:
        return (message.get("bytes") or b"").decode("utf-8")
    except UnicodeDecodeError:
        return None


def _error(request_id, err: ApiError) -> bytes:
    return codec.dumps({"id": request_id, "error": err.detail()})


