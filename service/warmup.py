"""Requests during the start-up's background warm-up (see service/registry.py).

Only the map lookup (plain solves and plain batches) is compiled before the service serves;
refinement, 6-DOF, tracking and candidates compile on a background thread meanwhile. A request
that needs those kernels must not call one that is still compiling: the call would hold the
event loop (or a heavy-work thread) for the seconds the compiler takes.

So a request is read and validated as ever (a plain one, or one with an error, is answered at
once whatever its size), and only then, if it needs the background kernels
(:func:`needs_kernels`), it waits for the warm-up to end, asynchronously, as long as its
deadline (``IIK_REQUEST_TIMEOUT``) allows. When the warm-up is expected to last past that
deadline, or is still running when it passes, the request is refused with 503 ``warming``
(HTTP, with ``Retry-After``) or a ``warming`` error answer (WebSocket), which say how long the
rest of the warm-up should take. The body is always read first, so a client sending a large
body is never left with its body unread (and cut off by the body timeout) while it waits.
"""
from __future__ import annotations

import math

from .bodies import PlainSolve
from .errors import ApiError
from .registry import Warming
from .schemas import BatchRequest, CandidatesRequest, RefineRequest


def needs_kernels(req) -> bool:
    """Whether answering the validated request ``req`` runs a kernel of the background warm-up."""
    if type(req) is PlainSolve:
        return False
    if isinstance(req, (CandidatesRequest, RefineRequest)):
        return True
    if isinstance(req, BatchRequest):
        return bool(req.refine or req.sequence or req.previous is not None or req.orientations is not None
                    or req.hints is not None)
    return bool(req.refine or req.previous is not None or req.orientation is not None or req.hint is not None)


async def after_warm_up(warming: Warming, timeout: float) -> None:
    """Return once the warm-up is over; raise 503 ``warming`` if that is not within ``timeout`` s."""
    if warming.done:
        return
    if warming.estimate() > timeout or not await warming.wait(timeout):
        raise still_warming(warming)


def still_warming(warming: Warming) -> ApiError:
    seconds = max(1, math.ceil(warming.estimate()))
    pending = ", ".join(warming.pending) or "the last step"
    return ApiError(503, "warming", f"the server is still compiling what this request needs ({pending}); "
                                    f"send it again in about {seconds} s (GET /readyz lists what is still warming)",
                    headers={"Retry-After": str(seconds)})
