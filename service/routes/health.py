"""``GET /healthz``: the process serves (models are loaded before the socket accepts)."""
from __future__ import annotations

from fastapi import APIRouter
from fastapi.responses import Response

from ..schemas import Health

router = APIRouter(tags=["health"])

_OK = b'{"status":"ok"}'


@router.get("/healthz", response_model=Health, summary="Liveness and readiness")
async def healthz() -> Response:
    return Response(_OK, media_type="application/json")
