"""``GET /healthz`` (the process serves), ``GET /readyz`` (it has models to serve) and
``GET /metrics`` (Prometheus text, see :mod:`..metrics`).

``/healthz`` is liveness: 200 whenever the process answers, so an orchestrator restarts only a
stuck process. ``/readyz`` is readiness: 503 while no model is loaded (an empty or unreadable
models directory), so no traffic is sent to a server that could answer none of it.
"""
from __future__ import annotations

from fastapi import APIRouter
from fastapi.responses import Response
from starlette.requests import Request

from .. import metrics
from ..schemas import ErrorBody, Health

router = APIRouter(tags=["health"])

_OK = b'{"status":"ok"}'
_READY = b'{"status":"ready"}'
_NOT_READY = (b'{"error":{"code":"not_ready","message":"no model is loaded: the models directory holds none '
              b'that could be read (see the start-up log)"}}')


@router.get("/healthz", response_model=Health, summary="Liveness: the process answers")
async def healthz() -> Response:
    return Response(_OK, media_type="application/json")


@router.get("/readyz", response_model=Health, summary="Readiness: at least one model is loaded",
            responses={503: {"model": ErrorBody, "description": "no model is loaded"}})
async def readyz(request: Request) -> Response:
    if request.app.state.registry.entries:
        return Response(_READY, media_type="application/json")
    return Response(_NOT_READY, status_code=503, media_type="application/json")


@router.get("/metrics", summary="Prometheus metrics of this server process",
            responses={200: {"content": {"text/plain": {}}, "description": "Prometheus text format"}})
async def prometheus_metrics() -> Response:
    body, content_type = metrics.text()
    return Response(body, media_type=content_type)
