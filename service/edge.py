"""The outermost layer of the application: connection limits, API keys, and work cut off by a
shutdown.

:class:`Edge` wraps the whole ASGI application, the plain-solve lane included (see
service/lane.py), so nothing is answered before it has looked at the request:

- a server with more connections open than ``IIK_MAX_CONNECTIONS`` (service/connections.py:
  idle ones could not be closed to make room) refuses the request, or the WebSocket upgrade,
  with 503 ``server_full`` and ``Retry-After: 1``; ``/healthz`` is still answered, so that a
  liveness probe does not restart a server that is only busy;
- a client address with ``IIK_MAX_STREAMS_PER_ADDRESS`` streams open gets 429
  ``too_many_streams`` for one more (the address is the peer's, or the one a trusted proxy
  names: see ``IIK_FORWARDED_ALLOW_IPS``);

- with keys configured (service/keys.py), a request that needs a key and has no valid one is
  refused here: HTTP 401 ``unauthorized`` in the service's JSON error shape (with
  ``WWW-Authenticate: Bearer``); a WebSocket upgrade is refused with the same HTTP answer, so
  no connection opens. Slowed and refused-at-once failures are described in service/keys.py.
- a WebSocket upgrade from a page of another origin than this server's own and those of
  ``IIK_CORS_ORIGINS`` is refused, 403 ``forbidden_origin`` (a browser sends the page's
  ``Origin``; other clients send none and are not concerned); a POST from such a page whose
  body is not declared JSON (``text/plain``, a form: what a page may send without a CORS
  preflight) to a compute route is refused, 415 ``unsupported_media_type``, before its body is
  read. A client that names no ``Origin`` (curl, an engine) is no browser page and may omit the
  type, as ``curl -d`` does;
- every HTTP answer gets the security headers of service/headers.py;
- a graceful shutdown whose grace (``IIK_SHUTDOWN_TIMEOUT``) ends before a request's work does
  cancels that request's task. uvicorn would log the cancellation with a traceback and answer
  a plain-text 500; here an HTTP request gets 503 ``shutting_down`` with ``Retry-After`` (send
  it again, to this server once restarted or to another replica), and the cancellation is not
  logged. (The WebSocket route answers its in-flight message itself: service/routes/stream.py.)

With keys off the cost is one ``try`` around the application call.
"""
from __future__ import annotations

import asyncio
from hashlib import sha256

from . import codec, connections, headers, metrics
from .keys import FAILURE_DELAY, Keys, take_query_key, take_subprotocol_key

_JSON = (b"content-type", b"application/json")
_CHALLENGE = (b"www-authenticate", b'Bearer realm="iik"')


def _error(code: str, message: str) -> bytes:
    return codec.dumps({"error": {"code": code, "message": message}})


_MISSING = _error("unauthorized", "this server needs an API key: send it as Authorization: Bearer <key> "
                                  "(a browser's WebSocket may offer the subprotocols iik and iik-key.<base64url key>)")
_WRONG = _error("unauthorized", "the API key is not valid for this server")
_TOO_MANY = _error("too_many_attempts", "too many requests with a missing or wrong key from this address; "
                                        "wait and send a valid key")
_FORBIDDEN_ORIGIN = _error("forbidden_origin", "a page of this origin may not open a stream here: only this "
                                                "server's own pages and the origins of IIK_CORS_ORIGINS may")
# The routes that take a body (a POST anywhere else is answered 405 by the application).
_COMPUTE_ROUTES = ("/solve", "/solve/batch", "/candidates", "/refine")
_NOT_JSON = _error("unsupported_media_type", "the body must be JSON, sent with Content-Type: application/json")
_VALID_REMEMBERED = 256  # valid keys whose hash is remembered (all forgotten past this many)
_SHUTTING_DOWN = _error("shutting_down", "the server stopped before this request was answered; send it again")


def wrap(app, keys: Keys | None):
    """``app`` behind the edge; its attributes (``state``, routes) stay reachable."""
    return Edge(app, keys)


class Edge:
    def __init__(self, app, keys: Keys | None) -> None:
        self.app = app
        self.keys = keys
        settings = app.state.settings
        self.cors = bool(settings.cors_origins)
        self.origins = frozenset(origin.encode("latin-1") for origin in settings.cors_origins)
        self.any_origin = "*" in settings.cors_origins
        self._valid: dict[bytes, bytes] = {}  # a valid key's bytes -> its SHA-256
        self.max_streams = settings.max_streams_per_address
        self._streams: dict[str, int] = {}  # client address -> its open streams
        self._full = _error("server_full", f"the server has as many connections open as it takes "
                                           f"({settings.max_connections}, IIK_MAX_CONNECTIONS); try again shortly")
        self._too_many_streams = _error(
            "too_many_streams", f"this client address has {self.max_streams} streams open, the most the server "
                                f"takes from one address (IIK_MAX_STREAMS_PER_ADDRESS); close one first")

    def __getattr__(self, name: str):
        return getattr(self.app, name)

    async def __call__(self, scope, receive, send) -> None:
        kind = scope["type"]
        if kind == "lifespan":
            await self.app(scope, receive, send)
            return
        if kind == "http":
            send = _with_headers(send, headers.for_path(scope["path"]))
        if connections.full() and scope["path"] != "/healthz":
            metrics.refused_connection("server_full")
            await _refuse(scope, send, 503, self._full, [(b"retry-after", b"1"), (b"connection", b"close")])
            return
        if kind == "websocket":
            if not self._origin_allowed(scope):
                metrics.refused_connection("forbidden_origin")
                await _refuse(scope, send, 403, _FORBIDDEN_ORIGIN, [])
                return
        elif scope["method"] == "POST" and scope["path"].endswith(_COMPUTE_ROUTES) and not _json_body(scope) \
                and not self._origin_allowed(scope):
            await _refuse(scope, send, 415, _NOT_JSON, [(b"connection", b"close")])
            return
        keys = self.keys
        if keys is not None:
            refusal = self._refusal(keys, scope)
            if refusal is not None:
                await self._refuse_after(keys, scope, send, *refusal)
                return
        if kind == "websocket":
            await self._stream(scope, receive, send)
            return
        try:
            await self.app(scope, receive, send)
        except asyncio.CancelledError:
            await _cut_off(send)

    def _origin_allowed(self, scope) -> bool:
        """Whether a WebSocket upgrade may go on: it names no ``Origin`` (not a browser's), or
        its page came from this server (the viewer), or from an origin of IIK_CORS_ORIGINS."""
        origin = host = None
        for name, value in scope["headers"]:
            if name == b"origin":
                origin = value
            elif name == b"host":
                host = value
        if origin is None or self.any_origin or origin in self.origins:
            return True
        return host is not None and origin.partition(b"://")[2].lower() == host.lower()

    async def _stream(self, scope, receive, send) -> None:
        """A WebSocket connection, counted against its address's share while it is open."""
        client = scope.get("client")
        address = client[0] if client else ""
        streams = self._streams
        open_now = streams.get(address, 0)
        if open_now >= self.max_streams:
            metrics.refused_connection("too_many_streams")
            await _refuse(scope, send, 429, self._too_many_streams, [(b"retry-after", b"1")])
            return
        streams[address] = open_now + 1
        try:
            await self.app(scope, receive, send)
        except asyncio.CancelledError:
            pass  # a cancelled WebSocket answered its message already (or had none in flight)
        finally:
            left = streams[address] - 1
            if left:
                streams[address] = left
            else:
                del streams[address]

    def _refusal(self, keys: Keys, scope) -> tuple | None:
        """None when the request may go on, else (its reason, the client's address).

        Plain code rather than calls into service/keys.py: this runs before every request,
        and each call costs about what the check itself does. Every key is checked, whatever
        its address has failed before: a right key is served, always (service/keys.py says
        why a look-up of its SHA-256 among the stored digests leaks nothing).
        """
        path = scope["path"]
        query_key = take_query_key(scope) if scope.get("query_string") else None
        if path.startswith("/v1/"):  # every API path (none is open): the hot path
            digests = keys.api
        else:
            digests = keys.wanted(path)
        if digests is None:
            return None
        key = None
        for name, value in scope["headers"]:
            if name == b"authorization":  # "Bearer <key>" (the scheme in any case); else a wrong key
                key = value[7:].strip() if value[:7].lower() == b"bearer " else b""
                break
        if scope["type"] == "websocket":
            offered = take_subprotocol_key(scope)
            if key is None:
                key = offered if offered is not None else query_key
        if key:
            # The SHA-256 of a key that was valid before is remembered (it is the same on every
            # request of a rig); any other key is hashed.
            known = self._valid
            offered = known.get(key)
            if offered is None:
                offered = sha256(key).digest()
            if offered in digests:
                if len(known) >= _VALID_REMEMBERED:
                    known.clear()
                known[key] = offered
                return None
        if self.cors and scope["type"] == "http" and scope["method"] == "OPTIONS":
            return None  # a CORS preflight carries no key; the request it announces will
        client = scope.get("client")
        address = client[0] if client else ""
        failures = keys.failures
        if failures.table and failures.saturated(address):
            return "too_many_attempts", address
        return ("missing" if key is None else "wrong"), address

    async def _refuse_after(self, keys: Keys, scope, send, reason: str, address: str) -> None:
        """Answer a refused request: at once, or after the delay of a slowed address."""
        metrics.unauthorized(reason)
        if reason == "too_many_attempts":
            await _refuse(scope, send, 429, _TOO_MANY, [(b"retry-after", b"%d" % round(1 + FAILURE_DELAY))])
            return
        failures = keys.failures
        delay = failures.failed(address)
        if delay:
            failures.delayed(address, +1)
            try:
                await asyncio.sleep(delay)
            finally:
                failures.delayed(address, -1)
        await _refuse(scope, send, 401, _MISSING if reason == "missing" else _WRONG, [_CHALLENGE])


def _json_body(scope) -> bool:
    """Whether a POST says its body is JSON (``application/json``, or a ``+json`` type).

    Checked before anything reads the body: a browser page of any site may send a POST of
    ``text/plain``, a form, or a body of no type without asking the server first (no CORS
    preflight), and none of those must be computed."""
    for name, value in scope["headers"]:
        if name == b"content-type":
            media = value.partition(b";")[0].strip().lower()
            return media == b"application/json" or (media.startswith(b"application/") and media.endswith(b"+json"))
    return False


def _with_headers(send, extra: list):
    """``send`` that adds ``extra`` (service/headers.py) to the answer's headers."""
    async def sending(message) -> None:
        if message["type"] == "http.response.start":
            message["headers"] = [*message.get("headers", ()), *extra]
        await send(message)

    return sending


async def _refuse(scope, send, status: int, body: bytes, extra: list) -> None:
    head = [_JSON, (b"content-length", b"%d" % len(body)), *extra]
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
