"""``POST /v1/admin/reload``: reload the models and the API keys now, in every worker.

What SIGHUP does (service/reload.py), answered with what changed: this process reloads at once
(on a thread: the event loop goes on serving) and answers; with ``--workers N`` it then asks the
supervisor to pass SIGHUP to every worker, so that the others reload too (and this one looks
once more, finding nothing new). ``iik reload`` calls it.

It needs an API key like every ``/v1`` route when keys are on (service/edge.py). With keys off
it answers only a client on this machine: a server open to a network would otherwise let anyone
on it make every worker read its folders and key files again.
"""
from __future__ import annotations

import asyncio
import ipaddress
import os

from fastapi import APIRouter
from fastapi.responses import Response
from starlette.requests import Request

from .. import codec
from ..errors import ApiError
from ..schemas import ErrorBody

router = APIRouter(prefix="/v1/admin", tags=["admin"])


_REFUSALS = {
    403: {"model": ErrorBody, "description": "keys are off and the client is not on the server's machine"},
    503: {"model": ErrorBody, "description": "the server was not started by iik serve and does not reload"},
}


@router.post("/reload", responses=_REFUSALS,
             summary="Reload the models from the models folders and the API keys from their files, in every worker")
async def reload_now(request: Request) -> Response:
    reloader = getattr(request.app.state, "reloader", None)
    if reloader is None:
        raise ApiError(503, "reload_unavailable", "this server does not reload (it was not started by iik serve)")
    settings = request.app.state.settings
    if settings.api_keys_file is None and not _from_this_machine(request):
        raise ApiError(403, "forbidden", "with API keys off, only a client on the server's own machine may reload it "
                                         "(set IIK_API_KEYS_FILE, or send SIGHUP to the server there)")
    changes, keys = await asyncio.to_thread(reloader.reload_all, "POST /v1/admin/reload")
    told = reloader.tell_other_workers()
    registry = request.app.state.registry
    body = {"models": {**changes.as_json(), "served": registry.ids}, "keys": keys, "pid": os.getpid(),
            "workers": "all" if told else "this one",
            "summary": f"{changes.describe()}; {len(registry.entries)} model(s) serve"}
    return Response(codec.dumps(body), media_type="application/json")


def _from_this_machine(request: Request) -> bool:
    client = request.client
    if client is None:
        return False
    try:
        return ipaddress.ip_address(client.host).is_loopback
    except ValueError:
        return False
