"""The plain-solve lane: ``POST /v1/models/S/L/solve`` with ``{"target": [x, y, z]}``, answered
before the web framework's routing.

That request is what a game engine sends every frame, and its answer is ready-made (the
neuron's encoded posture, see :meth:`~.registry.ModelEntry.neuron_answer`): looking it up takes
a few microseconds, while FastAPI's middleware, routing, dependency and response machinery
around it take about a hundred on the reference machine. The lane answers it straight from the
ASGI messages, with the same bytes, the same headers and the same metrics as the route would.

Anything else passes to the application untouched: other paths and methods, an unknown model, a
body that is not exactly a plain solve (options, bad JSON, NaN, a missing or wrong target), a
body sent in parts or larger than :data:`MAX_BODY` bytes. The body the lane read is replayed to
the application, so the route then answers (or refuses) it as ever. With CORS configured the
lane is not installed: the CORS middleware must see every request.
"""
from __future__ import annotations

import re

from . import codec, compute, metrics
from .bodies import _plain_solve, declared_length

# A plain solve's body is about 40 bytes; anything much larger is not one.
MAX_BODY = 512
_SOLVE_PATH = re.compile(r"/v1/models/([^/]+/[^/]+)/solve")
_JSON = b"application/json"


def with_lane(app):
    """The ASGI application to serve: ``app`` (the service's FastAPI application) behind the
    lane, or ``app`` itself when CORS is configured."""
    if app.state.settings.cors_origins:
        return app
    return PlainSolveLane(app, app.state.registry)


class PlainSolveLane:
    """ASGI wrapper of the service application (``app``) serving its ``registry``'s models."""

    def __init__(self, app, registry) -> None:
        self.app = app
        self.registry = registry

    def __getattr__(self, name: str):
        # The application's own attributes (its state, its routes) stay reachable through the lane.
        return getattr(self.app, name)

    async def __call__(self, scope, receive, send) -> None:
        if scope["type"] == "http" and scope["method"] == "POST":
            found = _SOLVE_PATH.fullmatch(scope["path"])
            if found is not None:
                entry = self.registry.get(found[1])
                length = declared_length(scope)  # a chunked body (no length) is left to the route
                if entry is not None and length is not None and length <= MAX_BODY:
                    message = await receive()
                    if await self._answered(entry, message, send):
                        return
                    receive = _replay(message, receive)
        await self.app(scope, receive, send)

    async def _answered(self, entry, message: dict, send) -> bool:
        """Whether ``message`` held a whole plain solve, now answered."""
        if message["type"] != "http.request" or message.get("more_body", False):
            return False
        try:
            data = codec.loads(message.get("body", b""))
        except codec.JSONDecodeError:
            return False
        req = _plain_solve(data)
        if req is None:
            return False
        try:
            body, seconds = compute.encoded_timed(compute.solve, entry, req)
        except Exception:  # noqa: BLE001 - the route answers (and logs) whatever went wrong, in its own words
            return False
        metrics.answered("solve", entry.id, seconds)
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
