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

When ``max_connections`` are open, a new connection closes the connection that has waited
longest without a request; if none is idle, uvicorn's ``limit_concurrency`` (the same number)
answers 503. :func:`raise_fd_limit` lifts the descriptor soft limit to the hard one at start.
"""
from __future__ import annotations

import logging
import resource
import time

from uvicorn.protocols.http.h11_impl import H11Protocol

try:  # the C parser, from uvicorn's standard extras; h11 (pure Python) serves where it is missing
    from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol
except ImportError:  # pragma: no cover - depends on the installation
    HttpToolsProtocol = None

log = logging.getLogger("iik.service")

_HEADERS, _BODY, _WORKING, _WEBSOCKET = "headers", "body", "working", "websocket"
# Connections waiting for a request, oldest first (a dict keeps insertion order): the ones
# closed first when the server is full. One server per process, so one table.
_IDLE: dict = {}


class Guard:
    """Header and body timeouts and idle-connection shedding, mixed into a uvicorn HTTP protocol.

    Both of uvicorn's protocols keep the request in ``self.cycle`` (``response_complete``,
    ``more_body``) and call ``on_response_complete`` after an answer, which is all this needs.
    """

    # Set by configure() in each server process (uvicorn gets the class by name, not an instance).
    header_timeout = 10.0
    body_timeout = 30.0
    max_connections: int | None = None

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self._phase: str | None = None
        self._guard = None

    def connection_made(self, transport) -> None:
        super().connection_made(transport)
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
        over = len(self.connections) - limit + 1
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
    """uvicorn's h11 protocol (pure Python), guarded."""


if HttpToolsProtocol is not None:
    class GuardedHttpToolsProtocol(Guard, HttpToolsProtocol):
        """uvicorn's httptools protocol (C parser), guarded."""
else:  # pragma: no cover - depends on the installation
    GuardedHttpToolsProtocol = None


def configure(settings) -> None:
    """This process's connection limits, from its settings (on the mixin: both protocols read them)."""
    Guard.header_timeout = settings.header_timeout
    Guard.body_timeout = settings.body_timeout
    Guard.max_connections = settings.max_connections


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
