"""``GET /healthz`` (the process serves), ``GET /readyz`` (it has models to serve) and
``GET /metrics`` (Prometheus text, see :mod:`..metrics`).

``/healthz`` is liveness: 200 whenever the process answers, so an orchestrator restarts only a
stuck process. ``/readyz`` is readiness: 503 while no model is loaded (an empty or unreadable
models directory), so no traffic is sent to a server that could answer none of it.

A server is ready as soon as it serves, while the background warm-up (see service/registry.py)
may still be compiling: plain solves are answered at full speed, any other request is answered
too, once the compiler is done (it waits, it does not fail). While that lasts the answer lists
the steps still warming, ``{"status": "ready", "warming": ["refine", ...]}``, for a client or
orchestrator that would rather wait for them; afterwards it is ``{"status": "ready"}``.

Once the process has begun its graceful shutdown (SIGTERM) it is no longer ready: ``/readyz``
answers 503 ``draining`` on any connection still open, while the work in flight is answered
(see service/connections.py and service/websocket.py); new connections are refused.
"""
from __future__ import annotations

from fastapi import APIRouter
from fastapi.responses import Response
from pydantic import BaseModel, Field
from starlette.requests import Request

from .. import codec, connections, metrics
from ..schemas import ErrorBody, Health

router = APIRouter(tags=["health"])


class Readiness(BaseModel):
    status: str = Field(examples=["ready"])
    warming: list[str] | None = Field(
        None, examples=[["refine", "6-DOF", "tracking", "candidates"]],
        description="present during the start-up's background warm-up: the kinds of request whose kernels are "
                    "still compiling (such requests wait for them; plain solves do not)")


_OK = b'{"status":"ok"}'
_READY = b'{"status":"ready"}'
_NOT_READY = (b'{"error":{"code":"not_ready","message":"no model is loaded: the models directory holds none '
              b'that could be read (see the start-up log)"}}')
_DRAINING = (b'{"error":{"code":"draining","message":"the server is shutting down: it answers the work in flight '
             b'and takes no more"}}')


@router.get("/healthz", response_model=Health, summary="Liveness: the process answers")
async def healthz() -> Response:
    return Response(_OK, media_type="application/json")


@router.get("/readyz", response_model=Readiness, summary="Readiness: at least one model is loaded",
            responses={503: {"model": ErrorBody, "description": "no model is loaded, or the server is shutting down"}})
async def readyz(request: Request) -> Response:
    registry = request.app.state.registry
    if connections.draining():
        return Response(_DRAINING, status_code=503, media_type="application/json", headers={"Connection": "close"})
    if not registry.entries:
        return Response(_NOT_READY, status_code=503, media_type="application/json")
    warming = registry.warming.pending
    if not warming:
        return Response(_READY, media_type="application/json")
    return Response(codec.dumps({"status": "ready", "warming": warming}), media_type="application/json")


@router.get("/metrics", summary="Prometheus metrics of this server process",
            responses={200: {"content": {"text/plain": {}}, "description": "Prometheus text format"}})
async def prometheus_metrics() -> Response:
    body, content_type = metrics.text()
    return Response(body, media_type=content_type)
