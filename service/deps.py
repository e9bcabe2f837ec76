"""Dependencies the routes declare, as ``Annotated`` aliases.

All are ``async``: FastAPI runs plain ``def`` dependencies in the thread pool, a hop that would
cost more than the work they do. The compute routes take one dependency each, reading the
request alone (no sub-dependencies): on the hot path each resolved dependency counts.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated, Generic, TypeVar

from fastapi import Depends
from pydantic import BaseModel
from starlette.requests import HTTPConnection, Request

from .bodies import check_batch_size, decode, read_body, validate
from .errors import unknown_model
from .registry import ModelEntry, ModelRegistry
from .schemas import BatchRequest, CandidatesRequest, RefineRequest, SolveRequest
from .settings import Settings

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


@dataclass(frozen=True)
class Call(Generic[Body]):
    """What a compute route needs: the model it asked for and its validated body."""

    entry: ModelEntry
    req: Body


def compute_call(schema: type[BaseModel]):
    """One dependency per compute route: the model (404 first), then the body read and validated.

    A single dependency rather than two: on the hot path each one FastAPI resolves costs
    ~25 µs, about what solving a target costs.
    """

    async def resolve(request: Request) -> Call:
        entry = await get_model(request)
        settings = request.app.state.settings
        data = decode(await read_body(request, settings.max_body_bytes))
        if schema is BatchRequest:
            check_batch_size(data, settings.batch_limit)
        return Call(entry, validate(schema, data))

    resolve.__name__ = f"resolve_{schema.__name__}"
    return Depends(resolve)


SolveCall = Annotated[Call[SolveRequest], compute_call(SolveRequest)]
BatchCall = Annotated[Call[BatchRequest], compute_call(BatchRequest)]
CandidatesCall = Annotated[Call[CandidatesRequest], compute_call(CandidatesRequest)]
RefineCall = Annotated[Call[RefineRequest], compute_call(RefineRequest)]
