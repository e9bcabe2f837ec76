"""Dependencies the routes declare, as ``Annotated`` aliases.

All are ``async``: FastAPI runs plain ``def`` dependencies in the thread pool, a hop that would
cost more than the work they do. The compute routes take one dependency each, reading the
request alone (no sub-dependencies): on the hot path each resolved dependency counts.
"""
from __future__ import annotations

from typing import Annotated, Generic, TypeVar

from fastapi import Depends
from pydantic import BaseModel
from starlette.requests import HTTPConnection, Request

from .bodies import PlainSolve, check_batch_size, decode, read_body, validate
from .compute import work_of
from .errors import unknown_model
from .registry import ModelEntry, ModelRegistry
from .schemas import BatchRequest, CandidatesRequest, RefineRequest, SolveRequest
from .settings import Settings
from .warmup import after_warm_up, needs
from .work import Ticket, offload, too_much_work

Body = TypeVar("Body", bound=BaseModel)


async def get_settings(conn: HTTPConnection) -> Settings:
    return conn.app.state.settings


async def get_registry(conn: HTTPConnection) -> ModelRegistry:
    return conn.app.state.registry


SettingsDep = Annotated[Settings, Depends(get_settings)]
RegistryDep = Annotated[ModelRegistry, Depends(get_registry)]


async def get_model(request: Request) -> ModelEntry:
    # Reads the path parameters and the registry itself rather than through sub-dependencies:
    # every dependency FastAPI resolves costs ~30-60 µs, more than solving a target.
    params = request.path_params
    model_id = f"{params['skeleton']}/{params['limb']}"
    entry = request.app.state.registry.get(model_id)
    if entry is None:
        raise unknown_model(model_id, request.app.state.registry.ids)
    return entry


ModelDep = Annotated[ModelEntry, Depends(get_model)]


class Call(Generic[Body]):
    """What a compute route needs: the model it asked for, its validated body, the body's
    estimated work and the request (for heavy work: its app and its disconnect).

    A plain slotted class rather than a dataclass: one is built per request on the hot path.
    """

    __slots__ = ("entry", "req", "work", "request", "raw")

    def __init__(self, entry: ModelEntry, req: Body | None, work: int, request: Request, raw: bytes = b"") -> None:
        self.entry, self.req, self.work, self.request, self.raw = entry, req, work, request, raw


# Bodies larger than this are read, validated and answered in a heavy-work process
# (service/heavy.py), or parsed and validated on a heavy-work thread where there is none: a
# megabyte of JSON, or 200,000 keys, would otherwise hold every other connection up while it is read.
OFFLOAD_BYTES = 64 * 1024


def compute_call(schema: type[BaseModel]):
    """One dependency per compute route: the model (404 first), then the body read and validated,
    then its work against the budget (413 ``too_much_work`` before any is done), then, during
    the start-up's background warm-up, the wait for its kernels (see service/warmup.py).

    A single dependency rather than two: on the hot path each one FastAPI resolves costs
    ~25 µs, about what solving a target costs.
    """

    def parse(raw: bytes, settings: Settings):
        data = decode(raw)
        if schema is BatchRequest:
            check_batch_size(data, settings.batch_limit)
        return validate(schema, data)

    async def resolve(request: Request) -> Call:
        entry = await get_model(request)
        settings = request.app.state.settings
        raw = await read_body(request, settings.max_body_bytes)
        if len(raw) <= OFFLOAD_BYTES:
            req = parse(raw, settings)
        else:
            heavy = request.app.state.heavy
            if heavy is not None and heavy.serves(entry):  # read, validated and answered there
                return Call(entry, None, 0, request, raw)
            req = await offload(request.app.state.pool, lambda _: parse(raw, settings), Ticket(settings.request_timeout))
        if type(req) is PlainSolve:  # the frame-rate case: one unit of work
            return Call(entry, req, 1, request)
        work = work_of(req)
        if work > settings.work_budget:
            raise too_much_work(work, settings.work_budget)
        warming = request.app.state.registry.warming
        if not warming.done:
            await after_warm_up(warming, needs(req), settings.request_timeout)
        return Call(entry, req, work, request, raw)

    resolve.__name__ = f"resolve_{schema.__name__}"
    return Depends(resolve)


SolveCall = Annotated[Call[SolveRequest], compute_call(SolveRequest)]
BatchCall = Annotated[Call[BatchRequest], compute_call(BatchRequest)]
CandidatesCall = Annotated[Call[CandidatesRequest], compute_call(CandidatesRequest)]
RefineCall = Annotated[Call[RefineRequest], compute_call(RefineRequest)]
