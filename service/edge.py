"""The outermost layer of the application: API keys, and work cut off by a shutdown.

:class:`Edge` wraps the whole ASGI application, the plain-solve lane included (see
service/lane.py), so nothing is answered before it has looked at the request:

- with keys configured (service/keys.py), a request that needs a key and has no valid one is
  refused here: HTTP 401 ``unauthorized`` in the service's JSON error shape (with
  ``WWW-Authenticate: Bearer``); a WebSocket upgrade is refused with the same HTTP answer, so
  no connection opens. Slowed and refused-at-once failures are described in service/keys.py.
- a graceful shutdown whose grace (``IIK_SHUTDOWN_TIMEOUT``) ends before a request's work does
  cancels that request's task. uvicorn would log the cancellation with a traceback and answer
  a plain-text 500; here an HTTP request gets 503 ``shutting_down`` with ``Retry-After`` (send
  it again, to this server once restarted or to another replica), and the cancellation is not
  logged. (The WebSocket route answers its in-flight message itself: service/routes/stream.py.)

With keys off the cost is one ``try`` around the application call.
"""
from __future__ import annotations

import asyncio

from . import codec, metrics
from .keys import FAILURE_DELAY, Keys, bearer, matches, take_query_key

_JSON = (b"content-type", b"application/json")
_CHALLENGE = (b"www-authenticate", b'Bearer realm="iik"')


def _error(code: str, message: str) -> bytes:
    return codec.dumps({"error": {"code": code, "message": message}})


_MISSING = _error("unauthorized", "this server needs an API key: send it as Authorization: Bearer <key> "
                                  "(a WebSocket may send ?key=<key> instead)")
_WRONG = _error("unauthorized", "the API key is not valid for this server")
_TOO_MANY = _error("too_many_attempts", "too many requests with a missing or wrong key from this address; "
                                        "wait and send a valid key")
_SHUTTING_DOWN = _error("shutting_down", "the server stopped before this request was answered; send it again")


def wrap(app, keys: Keys | None):
    """``app`` behind the edge; its attributes (``state``, routes) stay reachable."""
    return Edge(app, keys)


class Edge:
    def __init__(self, app, keys: Keys | None) -> None:
        self.app = app
        self.keys = keys
        self.cors = bool(getattr(getattr(app, "state", None), "settings", None)
                         and app.state.settings.cors_origins)

    def __getattr__(self, name: str):
        return getattr(self.app, name)

    async def __call__(self, scope, receive, send) -> None:
        keys = self.keys
        if keys is not None and scope["type"] != "lifespan" and not await self._admitted(keys, scope, send):
            return
        try:
            await self.app(scope, receive, send)
        except asyncio.CancelledError:
            if scope["type"] == "http":
                await _cut_off(send)
            # A cancelled WebSocket answered its message already (or had none in flight).

    async def _admitted(self, keys: Keys, scope, send) -> bool:
        """Whether the request may go on; if not, it has been answered."""
        query_key = take_query_key(scope) if scope.get("query_string") else None
        digests = keys.wanted(scope["path"])
        if digests is None:
            return True
        if self.cors and scope["type"] == "http" and scope["method"] == "OPTIONS":
            return True  # a CORS preflight carries no key; the request it announces will
        key = bearer(scope["headers"])
        if key is None and scope["type"] == "websocket":
            key = query_key
        client = scope.get("client")
        address = client[0] if client else ""
        failures = keys.failures
        if key is not None and failures.saturated(address):
            metrics.unauthorized("too_many_attempts")
            await _refuse(scope, send, 429, _TOO_MANY, [(b"retry-after", b"%d" % round(1 + FAILURE_DELAY))])
            return False
        if key and matches(digests, key):
            return True
        reason = "missing" if key is None else "wrong"
        metrics.unauthorized(reason)
        delay = failures.failed(address)
        if delay:
            failures.delayed(address, +1)
            try:
                await asyncio.sleep(delay)
            finally:
                failures.delayed(address, -1)
        await _refuse(scope, send, 401, _MISSING if key is None else _WRONG, [_CHALLENGE])
        return False


async def _refuse(scope, send, status: int, body: bytes, headers: list) -> None:
    head = [_JSON, (b"content-length", b"%d" % len(body)), *headers]
    if scope["type"] == "http":
        await send({"type": "http.response.start", "status": status, "headers": head})
        await send({"type": "http.response.body", "body": body})
    elif "websocket.http.response" in (scope.get("extensions") or {}):
        await send({"type": "websocket.http.response.start", "status": status, "headers": head})
        await send({"type": "websocket.http.response.body", "body": body})
    else:  # a server without the denial-response extension: it answers 403 itself
        await send({"type": "websocket.close", "code": 1008})


async def _cut_off(send) -> None:
    try:
        await send({"type": "http.response.start", "status": 503, "headers": [
            _JSON, (b"content-length", b"%d" % len(_SHUTTING_DOWN)), (b"retry-after", b"1"), (b"connection", b"close")]})
        await send({"type": "http.response.body", "body": _SHUTTING_DOWN})
    except (RuntimeError, OSError):
        pass  # the answer had begun, or the client has gone: uvicorn closes the connection
