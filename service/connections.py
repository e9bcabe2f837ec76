"""Connections are bounded: no socket can hold a file descriptor for long without sending a
request, and a full server sheds its idle connections before it refuses a working one.

uvicorn closes a kept-alive connection ``timeout_keep_alive`` seconds after its last answer,
but never one that has not finished sending a request: a socket that sends nothing, drips its
headers, or declares a body longer than it sends would stay open forever, and about 20,000 of
them exhaust the process's file descriptors. :class:`Guard` adds the missing timers to either
of uvicorn's HTTP protocols (:class:`GuardedHttpToolsProtocol`, :class:`GuardedH11Protocol`),
one per connection and phase:

- *headers*: from the connection's start (or its first byte after an answer) to the end of
  the request's headers, at most ``header_timeout`` seconds;
- *body*: from the end of the headers to the end of the body, at most ``body_timeout``;
- while the app computes the answer no timer runs (``request_timeout`` bounds the work).

``max_connections`` bounds every connection of the process, WebSocket streams included (an
upgrade used to pass uvicorn's own limit, and 15,000 idle streams then filled the process's
descriptors). When that many are open, a new connection first closes a stream that has sent
nothing for ``idle_timeout`` seconds (:func:`shed_idle_streams`, with close code 1013 "try again
later"), else the connection that has waited longest without a request (a kept-alive one waits
less than ``idle_timeout``, or uvicorn closes it: the stream is the quieter of the two).
If nothing could be closed, :func:`full` is true and the request, or the upgrade, is refused
with the service's JSON 503 ``server_full`` by service/edge.py (uvicorn's own refusal, which
this replaces, is plain text). :func:`raise_fd_limit` lifts the descriptor soft limit to the
hard one at start.

A request's header block (request line and headers) is limited to ``max_header_bytes``: the C
parser would otherwise keep accumulating a header value for as long as the client sends it (a
64 MB header was read whole and answered). :class:`GuardedHttpToolsProtocol` feeds the parser
no more than the limit's worth of bytes while a header block is open, so a longer one is
refused with 431 after at most that much has been stored. On the h11 fallback h11's own limit
(set to the same number) refuses it with 400.

uvicorn answers a request it cannot parse (including raw non-ASCII bytes in the path) with a
plain-text 400 and logs a line each time; here the answer is the service's JSON error and the
log line is rate-limited (see service/logs.py).

:func:`draining` tells whether this process has begun its graceful shutdown (uvicorn asks every
connection to shut down, see service/websocket.py for the WebSocket side): ``/readyz`` then
answers 503 on any connection still open.
"""
from __future__ import annotations

import weakref

import logging
import resource
import time

from . import codec

from uvicorn.protocols.http.h11_impl import H11Protocol

try:  # the C parser, from uvicorn's standard extras; h11 (pure Python) serves where it is missing
    from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol
except ImportError:  # pragma: no cover - depends on the installation
    HttpToolsProtocol = None

log = logging.getLogger("iik.service")

_HEADERS, _BODY, _WORKING, _WEBSOCKET = "headers", "body", "working", "websocket"
# Set once this process has begun its graceful shutdown (or uvicorn's lame-duck period).
_DRAINING = False


def draining() -> bool:
    """Whether this server process is shutting down: it answers what is in flight, takes nothing new."""
    return _DRAINING


def mark_draining() -> None:
    global _DRAINING
    _DRAINING = True


def json_error_response(status: int, reason: bytes, code: str, message: str) -> bytes:
    """A complete HTTP/1.1 answer with the service's JSON error body, closing the connection:
    for the few answers given before any request reaches the application."""
    body = codec.dumps({"error": {"code": code, "message": message}})
    return (b"HTTP/1.1 %d %s\r\ncontent-type: application/json\r\ncontent-length: %d\r\nconnection: close\r\n\r\n"
            % (status, reason, len(body)) + body)
# Connections waiting for a request, oldest first (a dict keeps insertion order): the ones
# closed first when the server is full. One server per process, so one table.
_IDLE: dict = {}
# Open WebSocket streams (service/websocket.py registers them), in the order the shedding scan
# looks at them next. A stream is a GuardedWebSocketProtocol: ``quiet_for()``, ``shed()``.
STREAMS: dict = {}
SHED_SCAN = 64  # streams looked at, at most, per connection made on a full server
# uvicorn's sets of this process's open connections and request tasks (the same objects for
# every connection: one server per process), bound by the first connection made.
_OPEN: set = set()
_TASKS: set = set()
# Streams shed to make room whose tasks have not ended yet (a stream object goes with its task).
_SHED: weakref.WeakSet = weakref.WeakSet()


def full() -> bool:
    """Whether more connections (or request tasks) are open than ``max_connections``: the
    request that asks is then refused (service/edge.py)."""
    limit = Guard.max_connections
    return limit is not None and (len(_OPEN) > limit or len(_TASKS) - len(_SHED) > limit)


def shed_idle_streams(count: int, quiet_for: float) -> int:
    """Close up to ``count`` streams that have sent nothing for ``quiet_for`` seconds; how many.

    Looks at :data:`SHED_SCAN` streams at most, moving each busy one it passes to the back, so
    that a full server of busy rigs pays a bounded scan per new connection and the next scan
    looks at others."""
    closed = 0
    for _ in range(min(SHED_SCAN, len(STREAMS))):
        if closed >= count:
            break
        stream = next(iter(STREAMS))
        del STREAMS[stream]
        if stream.quiet_for() >= quiet_for:
            stream.shed()
            # Counted out now, as a shed kept-alive connection is: its connection_lost and the end
            # of its task come on later turns of the loop, and the request that made room for
            # itself would still count them.
            _OPEN.discard(stream)
            _SHED.add(stream)
            closed += 1
        else:
            STREAMS[stream] = None
    return closed


class Guard:
    """Header and body timeouts and idle-connection shedding, mixed into a uvicorn HTTP protocol.

    Both of uvicorn's protocols keep the request in ``self.cycle`` (``response_complete``,
    ``more_body``) and call ``on_response_complete`` after an answer, which is all this needs.
    """

    # Set by configure() in each server process (uvicorn gets the class by name, not an instance).
    header_timeout = 10.0
    body_timeout = 30.0
    idle_timeout = 5.0
    max_connections: int | None = None
    max_header_bytes = 16 * 1024

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self._phase: str | None = None
        self._guard = None

    def connection_made(self, transport) -> None:
        global _OPEN, _TASKS
        super().connection_made(transport)
        _OPEN, _TASKS = self.connections, self.tasks
        self._shed_idle()
        self._watch()

    def data_received(self, data: bytes) -> None:
        super().data_received(data)
        self._watch()

    def on_response_complete(self) -> None:
        super().on_response_complete()
        if not self.transport.is_closing():
            self._watch()

    def handle_websocket_upgrade(self, *event) -> None:  # h11 passes its event, httptools nothing
        self._enter(_WEBSOCKET)  # the WebSocket protocol takes over the transport and its timers
        super().handle_websocket_upgrade(*event)

    def connection_lost(self, exc) -> None:
        if self._phase != _WEBSOCKET:
            self._enter(None)
        super().connection_lost(exc)

    # --- shutdown ----------------------------------------------------------------------------
    def shutdown(self) -> None:
        mark_draining()  # a request still arriving on this connection learns it from /readyz
        super().shutdown()

    def retire(self, within: float) -> None:  # uvicorn's lame-duck period (releases that have one)
        mark_draining()
        getattr(super(), "retire", lambda within: None)(within)

    # --- requests that cannot be parsed --------------------------------------------------------
    def send_400_response(self, msg: str) -> None:
        """The JSON error instead of uvicorn's plain text, naming what is wrong where it can tell."""
        if self.transport.is_closing():  # answered already (e.g. 431)
            return
        if not getattr(self, "_request_line", b"").isascii():
            message = ("the request's path holds bytes that are not ASCII: percent-encode them "
                       "(e.g. %C3%A9 for \u00e9)")
        else:
            message = "the request is not valid HTTP/1.1 and could not be read"
        self.transport.write(json_error_response(400, b"Bad Request", "invalid_http", message))
        self.transport.close()

    # --- phases ------------------------------------------------------------------------------
    def _watch(self) -> None:
        if self._phase == _WEBSOCKET:  # the transport is no longer ours
            return
        cycle = self.cycle
        if cycle is None or cycle.response_complete:
            phase = _HEADERS
        elif cycle.more_body:
            phase = _BODY
        else:
            phase = _WORKING
        if phase != self._phase:
            self._enter(phase)

    def _enter(self, phase: str | None) -> None:
        if self._guard is not None:
            self._guard.cancel()
            self._guard = None
        if self._phase == _HEADERS:
            _IDLE.pop(self, None)
        self._phase = phase
        if phase == _HEADERS:
            _IDLE[self] = time.monotonic()
            self._guard = self.loop.call_later(self.header_timeout, self._expire, phase)
        elif phase == _BODY:
            self._guard = self.loop.call_later(self.body_timeout, self._expire, phase)

    def _expire(self, phase: str) -> None:
        if phase == self._phase and not self.transport.is_closing():
            # Closing wakes a route waiting for the body: it sees a disconnect and stops.
            self.transport.close()

    def _shed_idle(self) -> None:
        limit = self.max_connections
        if limit is None:
            return
        over = len(self.connections) - limit
        if over > 0 and STREAMS:  # the quietest first: a stream shed has sent nothing for idle_timeout
            over -= shed_idle_streams(over, self.idle_timeout)  # (a kept-alive connection waits less)
        while over > 0 and _IDLE:
            oldest = next(iter(_IDLE))
            _IDLE.pop(oldest)
            oldest._phase = None
            if not oldest.transport.is_closing():
                oldest.transport.close()
            # Counted out now: its connection_lost comes on a later turn of the loop, and the
            # request of the connection just made (read on this turn with uvloop) would
            # otherwise still count it and get 503.
            oldest.connections.discard(oldest)
            over -= 1


class GuardedH11Protocol(Guard, H11Protocol):
    """uvicorn's h11 protocol (pure Python), guarded; h11 limits the header block itself
    (``h11_max_incomplete_event_size``, set to ``max_header_bytes`` in service/cli.py)."""


if HttpToolsProtocol is not None:
    class GuardedHttpToolsProtocol(Guard, HttpToolsProtocol):
        """uvicorn's httptools protocol (C parser), guarded, with the header-block limit.

        ``_head_open`` is true from the end of one request (or the connection's start) to the end
        of the next one's headers; meanwhile the parser is fed at most ``max_header_bytes`` + 1
        bytes of that block (counted in ``_head_bytes``), so a longer block is refused after
        that much, however much the client sends. At the end of the headers their parsed size
        is checked too: it catches a block that began inside a chunk the counting could not split.
        """

        def __init__(self, *args, **kwargs) -> None:
            super().__init__(*args, **kwargs)
            self._head_open = True
            self._head_bytes = 0
            self._refused = False
            self._request_line = b""  # the start of the header block being read, for send_400_response

        def data_received(self, data: bytes) -> None:
            limit = self.max_header_bytes
            if self._head_open and self._head_bytes == 0:
                self._request_line = data[:1024].split(b"\r\n", 1)[0]
            while self._head_open and not self._refused and self._phase != _WEBSOCKET:
                room = limit + 1 - self._head_bytes
                if len(data) <= room:
                    break
                part, data = data[:room], data[room:]
                self._head_bytes += len(part)
                super().data_received(part)
                if self.transport.is_closing():
                    return
                if self._head_open and self._head_bytes > limit:
                    self._refuse_headers()
                    return
            if self._refused or self.transport.is_closing():
                return
            if self._head_open:
                self._head_bytes += len(data)
            super().data_received(data)

        def on_headers_complete(self) -> None:
            self._head_open = False
            self._head_bytes = 0
            size = len(self.url) + sum(len(name) + len(value) + 4 for name, value in self.headers)
            if size > self.max_header_bytes:
                self._refuse_headers()
                return
            super().on_headers_complete()

        def handle_websocket_upgrade(self) -> None:
            if not self._refused:  # a refused handshake's headers were answered with 431
                super().handle_websocket_upgrade()

        def on_body(self, body: bytes) -> None:
            if not self._refused:
                super().on_body(body)

        def on_message_complete(self) -> None:
            if self._refused:
                return
            super().on_message_complete()
            self._head_open = True
            self._head_bytes = 0

        def _refuse_headers(self) -> None:
            self._refused = True
            self._head_open = False
            cycle = self.cycle
            if cycle is not None and not cycle.response_complete:
                # A request before it (pipelined) is still being answered: answers go in order,
                # so the 431 follows that answer (nothing more is read meanwhile).
                self.flow.pause_reading()
                return
            self._send_431()

        def on_response_complete(self) -> None:
            super().on_response_complete()
            if self._refused:
                self._send_431()

        def _send_431(self) -> None:
            if not self.transport.is_closing():
                self.transport.write(json_error_response(
                    431, b"Request Header Fields Too Large", "headers_too_large",
                    f"the request's header block exceeds {self.max_header_bytes} bytes"))
                self.transport.close()
else:  # pragma: no cover - depends on the installation
    GuardedHttpToolsProtocol = None


def configure(settings) -> None:
    """This process's connection limits, from its settings (on the mixin: both protocols read them)."""
    Guard.header_timeout = settings.header_timeout
    Guard.body_timeout = settings.body_timeout
    Guard.idle_timeout = settings.idle_timeout
    Guard.max_connections = settings.max_connections
    Guard.max_header_bytes = settings.max_header_bytes
    from .websocket import GuardedWebSocketProtocol  # here: that module imports this one

    GuardedWebSocketProtocol.idle_timeout = settings.stream_idle_timeout


def raise_fd_limit() -> tuple[int, int]:
    """Lift the soft limit on open files to the hard limit; returns (soft, hard) as now set."""
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    if hard == resource.RLIM_INFINITY or soft < hard:
        target = hard if hard != resource.RLIM_INFINITY else max(soft, 1_048_576)
        try:
            resource.setrlimit(resource.RLIMIT_NOFILE, (target, hard))
            soft = target
        except (ValueError, OSError) as err:  # some sandboxes refuse; the server still runs
            log.warning("could not raise the open-files limit from %d to %d: %s", soft, target, err)
    return soft, hard
