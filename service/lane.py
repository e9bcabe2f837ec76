"""The compute lane: ``POST /v1/models/S/L/solve``, ``.../candidates`` and ``.../refine`` with a
small, valid body, answered before the web framework's routing.

These are what a game engine sends every frame: a bare target, or a target with the options of
its foot or hand IK (``refine``, ``orientation``, ``hint``, ``previous``, ``limb_length``, ...).
Their answers take from a few tens of microseconds (a plain target's expected posture) to a few
hundred (a refinement), while FastAPI's
middleware, routing, dependency and response machinery around them take about a hundred on the
reference machine. The lane reads such a request straight from the ASGI messages, validates its
body as the route does (:func:`~.bodies.validate`: the same schema, the same request object),
calls the same compute function, and answers with the same bytes, the same headers and the same
metrics as the route would. Validating with the route's own code rather than a check of its own
costs one to five microseconds a request (measured in process) and leaves one definition of
what is valid.

Anything else passes to the application untouched, so that the route answers (or refuses) it as
ever, in its own words:

* other paths and methods, an unknown model, a body sent in parts, without a Content-Length or
  larger than :data:`MAX_BODY` bytes (or than the body limit, if that is smaller);
* a body that is not valid JSON or that the validation refuses: every error answer is the route's;
* a request whose work is over :data:`~.compute.INLINE_WORK` (the route runs it on the heavy-work
  threads, with its deadline and disconnect watch) or over the work budget (the route's 413);
* a request the compute function refuses (a ``previous`` of the wrong length, a ``limb_length``
  scaling a target out of bounds): the route computes it again and answers the same refusal;
* while the background warm-up runs, a request needing an entry point still compiling
  (service/warmup.py), so that the warm-up gate holds it.

The body the lane read is replayed to the application. With CORS configured the lane is not
installed: the CORS middleware must see every request.
"""
from __future__ import annotations

import re

from . import codec, compute, metrics
from .bodies import _plain_solve, declared_length, validate
from .schemas import CandidatesRequest, RefineRequest, SolveRequest
from .warmup import needs

# A plain solve's body is about 40 bytes, an engine's refined 6-DOF frame with its last posture
# about 400; anything much larger is a batch sent to the wrong route, or not worth the lane.
MAX_BODY = 4096
_COMPUTE_PATH = re.compile(r"/v1/models/([^/]+/[^/]+)/(solve|candidates|refine)")
_JSON = b"application/json"
# Per route: the schema of its body and the compute function the route calls.
_ROUTES = {
    "solve": (SolveRequest, compute.solve),
    "candidates": (CandidatesRequest, compute.candidates),
    "refine": (RefineRequest, compute.refine),
}


def with_lane(app):
    """The ASGI application to serve: ``app`` (the service's FastAPI application) behind the
    lane, or ``app`` itself when CORS is configured."""
    settings = app.state.settings
    if settings.cors_origins:
        return app
    return ComputeLane(app, app.state.registry, settings.max_body_bytes, settings.work_budget)


class ComputeLane:
    """ASGI wrapper of the service application (``app``) serving its ``registry``'s models,
    under the application's body limit and work budget (bytes and work units; see Settings)."""

    def __init__(self, app, registry, max_body_bytes: int, work_budget: int) -> None:
        self.app = app
        self.registry = registry
        self.max_body = min(MAX_BODY, max_body_bytes)
        # What the lane computes itself: light work (heavy work goes to the route's threads)
        # within the budget (over it, the route's 413).
        self.max_work = min(compute.INLINE_WORK, work_budget)

    def __getattr__(self, name: str):
        # The application's own attributes (its state, its routes) stay reachable through the lane.
        return getattr(self.app, name)

    async def __call__(self, scope, receive, send) -> None:
        if scope["type"] == "http" and scope["method"] == "POST":
            found = _COMPUTE_PATH.fullmatch(scope["path"])
            if found is not None:
                entry = self.registry.get(found[1])
                length = declared_length(scope)  # a chunked body (no length) is left to the route
                if entry is not None and length is not None and length <= self.max_body:
                    message = await receive()
                    if await self._answered(found[2], entry, message, send):
                        return
                    receive = _replay(message, receive)
        await self.app(scope, receive, send)

    async def _answered(self, route: str, entry, message: dict, send) -> bool:
        """Whether ``message`` held a whole request the lane takes, now answered."""
        if message["type"] != "http.request" or message.get("more_body", False):
            return False
        try:
            data = codec.loads(message.get("body", b""))
        except codec.JSONDecodeError:
            return False
        schema, operation = _ROUTES[route]
        req = _plain_solve(data) if route == "solve" else None  # the most frequent body first
        try:
            if req is None:
                req = validate(schema, data)
                warming = self.registry.warming
                if not warming.done and not warming.ready(needs(req)):  # the warm-up gate holds it
                    return False
                if compute.work_of(req) > self.max_work:
                    return False
            body, seconds = compute.encoded_timed(operation, entry, req)
        except Exception:  # noqa: BLE001 - a refusal (or a fault): the route answers, and logs, it in its own words
            return False
        metrics.answered(route, entry.id, seconds)
        await send({"type": "http.response.start", "status": 200, "headers": [
            (b"content-length", str(len(body)).encode()), (b"content-type", _JSON),
            (b"server-timing", f"solve;dur={seconds * 1000:.3f}".encode()),
        ]})
        await send({"type": "http.response.body", "body": body})
        return True


def _replay(message: dict, receive):
    """``receive`` with ``message`` put back in front."""
    pending = [message]

    async def replayed():
        if pending:
            return pending.pop()
        return await receive()

    return replayed
