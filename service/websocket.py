"""The WebSocket transport: uvicorn's sans-I/O protocol (``websockets`` parsing), guarded.

uvicorn's protocol already holds back a client that sends messages without reading the
answers: it stops reading the socket while a message waits for the application, and the
application waits for the socket to drain before it sends the next answer. Control frames pass
beside that: the parser answers every ping with a pong at once, written whatever the socket's
state, and parses every control frame of a chunk before anything else runs. A client that
sends pings and never reads grew the server by ~100 MB a connection every 10 s, and a chunk of
tiny frames held the event loop for tens of milliseconds (every other rig waited). So here:

- **Control frames** (pings and pongs) have a budget per connection: ``CONTROL_BURST`` at
  once, refilled at ``CONTROL_RATE`` a second (a keep-alive pings every few seconds at most:
  the ``websockets`` client every 20 s). A ping arriving while the socket's write buffer is
  over its high-water mark (the client does not read its pongs) also ends the connection.
  Either way it is closed at once (``abort``: a close frame could not reach a peer that does
  not read), its pending pongs freed, with a warning logged at most once per 10 s.
- **Parsing in slices**: a chunk of more than ``SLICE_BYTES`` is handed to the parser a slice
  at a time, so that a flood is noticed, and its connection closed, after at most one slice.
- **Fragments**: a message of more than ``MAX_FRAGMENTS`` frames closes the connection (1008):
  each fragment costs the event loop a parse, and no client needs thousands.
- **Invalid UTF-8** in a text frame closes the connection with 1007, as RFC 6455 requires,
  with a one-line warning (rate-limited) instead of uvicorn's ERROR and traceback. (A binary
  frame that is not UTF-8 JSON gets an error answer: see service/routes/stream.py.)
- **Draining**: on shutdown uvicorn sends close 1012 at once, dropping the answers of the
  messages it had already read. Here the connection stops reading, answers every message it
  has read (the application sends one answer per message), then closes with 1012 ("service
  restart"), the code that tells a client to reconnect, e.g. to another replica.
- **Idle streams**: a stream that has sent no message for ``IIK_STREAM_IDLE_TIMEOUT`` seconds,
  with every message answered, is closed with 1001 ("going away"): an open stream holds a
  descriptor, buffers and a task, and one client once held 15,000 idle ones. Pings and pongs do
  not count as activity (a client library answers pings by itself). The clients reconnect when
  they next send. On a full server a stream quiet for ``IIK_IDLE_TIMEOUT`` is closed sooner,
  with 1013 ("try again later"), to make room (service/connections.py).
"""
from __future__ import annotations

import logging

from uvicorn.protocols.utils import ClientDisconnected
from uvicorn.protocols.websockets.websockets_sansio_impl import WebSocketsSansIOProtocol
from websockets.frames import Opcode

from . import connections
from .logs import WS_BAD_UTF8, WS_FLOOD, WS_FRAGMENTS

log = logging.getLogger("iik.service")

CONTROL_BURST = 32
CONTROL_RATE = 8.0  # control frames a second, after the burst
SLICE_BYTES = 4096
MAX_FRAGMENTS = 1024
RESTART = 1012
GOING_AWAY = 1001  # closed for being idle
TRY_AGAIN_LATER = 1013  # closed to make room on a full server


def _peer(protocol) -> str:
    client = protocol.client
    return f"{client[0]}:{client[1]}" if client else "a client"


class GuardedWebSocketProtocol(WebSocketsSansIOProtocol):
    """uvicorn's ``websockets-sansio`` protocol with the guards of the module's notes."""

    idle_timeout = 60.0  # IIK_STREAM_IDLE_TIMEOUT, set by configure() in each server process

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self._control_tokens = float(CONTROL_BURST)
        self._control_time = self.loop.time()
        self._fragments = 0
        self._unanswered = 0  # messages handed to the application and not yet answered
        self._draining = False
        self._heard = self.loop.time()  # when the client's last message (or the handshake) came
        self._idle_timer = None

    # --- idle streams ----------------------------------------------------------------------------
    def _opened(self) -> None:
        """The handshake is accepted: the stream counts among the open ones and its idle timer runs."""
        self._heard = self.loop.time()
        connections.STREAMS[self] = None
        self._idle_timer = self.loop.call_later(self.idle_timeout, self._check_idle)

    def quiet_for(self) -> float:
        """Seconds since the client's last message; 0 while one is being answered."""
        return 0.0 if self._unanswered > 0 else self.loop.time() - self._heard

    def _check_idle(self) -> None:
        self._idle_timer = None
        if self.close_sent or self.transport.is_closing():
            return
        quiet = self.quiet_for()
        if quiet >= self.idle_timeout:
            self._close_handshake(GOING_AWAY, f"idle for {self.idle_timeout:g} s")
            return
        wait = self.idle_timeout - quiet if self._unanswered <= 0 else self.idle_timeout
        self._idle_timer = self.loop.call_later(wait, self._check_idle)

    def shed(self) -> None:
        """Close this idle stream to make room on a full server, counted out at once (its
        connection_lost comes on a later turn of the loop)."""
        self._close_handshake(TRY_AGAIN_LATER, "the server is full")
        self.transport.close()
        self.connections.discard(self)

    def connection_lost(self, exc) -> None:
        connections.STREAMS.pop(self, None)
        if self._idle_timer is not None:
            self._idle_timer.cancel()
            self._idle_timer = None
        self.connections.add(self)  # uvicorn's remove() must find it, even once shed
        super().connection_lost(exc)

    # --- reading -------------------------------------------------------------------------------
    def data_received(self, data: bytes) -> None:
        if len(data) <= SLICE_BYTES:
            super().data_received(data)
            return
        view = memoryview(data)
        for start in range(0, len(data), SLICE_BYTES):
            if self.transport.is_closing():
                return
            super().data_received(bytes(view[start:start + SLICE_BYTES]))

    def handle_events(self) -> None:
        for event in self.conn.events_received():
            if self.transport.is_closing():
                return  # closed for a flood: what is left of the chunk is not looked at
            self._handle_event(event)

    def _handle_event(self, event) -> None:
        opcode = getattr(event, "opcode", None)
        if opcode is None:  # the handshake request
            self.handle_connect(event)
        elif opcode is Opcode.TEXT:
            self._fragments = 1
            self.handle_text(event)
        elif opcode is Opcode.BINARY:
            self._fragments = 1
            self.handle_bytes(event)
        elif opcode is Opcode.CONT:
            self._fragments += 1
            if self._fragments > MAX_FRAGMENTS:
                self._abort(1008, "too many fragments")
                log.warning(WS_FRAGMENTS + " %d frames (from %s)", MAX_FRAGMENTS, _peer(self))
                return
            self.handle_cont(event)
        elif opcode is Opcode.CLOSE:
            self.handle_close(event)
        elif self._control_allowed(opcode is Opcode.PING):
            if opcode is Opcode.PING:
                self.handle_ping()
            else:
                self.handle_pong(event)

    def _control_allowed(self, ping: bool) -> bool:
        now = self.loop.time()
        self._control_tokens = min(CONTROL_BURST, self._control_tokens + (now - self._control_time) * CONTROL_RATE)
        self._control_time = now
        self._control_tokens -= 1.0
        unread = ping and not self.writable.is_set()  # its pong would go on a buffer already full
        if self._control_tokens >= 0 and not unread:
            return True
        self._abort(1008, "too many control frames")
        log.warning(WS_FLOOD + " %d a second (a burst of %d%s; from %s)", CONTROL_RATE, CONTROL_BURST,
                    ", pongs unread" if unread else "", _peer(self))
        return False

    def _abort(self, code: int, reason: str) -> None:
        """End the connection now, without waiting to send anything to a peer that may not read."""
        self.stop_keepalive()
        self.close_sent = True
        self.queue.put_nowait({"type": "websocket.disconnect", "code": code, "reason": reason})
        self.transport.abort()

    def send_receive_event_to_app(self) -> None:
        data = self.frames[0] if len(self.frames) == 1 else b"".join(self.frames)
        self.frames = []
        if self.close_sent:
            return  # past the application's close: discarded, as uvicorn does
        if self.curr_msg_data_type == "text":
            try:
                message = {"type": "websocket.receive", "text": data.decode()}
            except UnicodeDecodeError:
                log.warning(WS_BAD_UTF8 + " (close code 1007; from %s)", _peer(self))
                self.conn.send_close(1007, "invalid UTF-8 in a text frame")
                self.handle_parser_exception()
                return
        else:
            message = {"type": "websocket.receive", "bytes": data}
        self.queue.put_nowait(message)
        self._unanswered += 1
        self._heard = self.loop.time()
        if not self.read_paused:
            self.read_paused = True
            self.transport.pause_reading()

    async def receive(self):
        message = await self.queue.get()
        if self.read_paused and self.queue.empty() and not self._draining:
            self.read_paused = False
            self.transport.resume_reading()
        return message

    # --- answering and draining ------------------------------------------------------------------
    async def send(self, message) -> None:
        if self.close_sent and self.initial_response is None and message["type"] in ("websocket.send", "websocket.close"):
            # Closed by this side (a flood, invalid UTF-8, a restart) while the application was
            # answering: for it, the client has gone (uvicorn would raise a RuntimeError).
            if message["type"] == "websocket.close":
                return
            raise ClientDisconnected()
        await super().send(message)
        kind = message["type"]
        if kind == "websocket.send":
            self._unanswered -= 1
            if self._draining and self._unanswered <= 0:
                self._close_for_restart()
        elif kind == "websocket.accept" and not self.close_sent:
            self._opened()

    def shutdown(self) -> None:
        connections.mark_draining()
        if self.close_sent or not self.handshake_complete or self.initial_response is not None:
            super().shutdown()  # not an open WebSocket: uvicorn's own handling
            return
        self.stop_keepalive()
        self._draining = True
        if not self.read_paused:  # what the client sends from now on is not read
            self.read_paused = True
            self.transport.pause_reading()
        if self._unanswered <= 0:
            self._close_for_restart()

    def _close_for_restart(self) -> None:
        self._close_handshake(RESTART, "service restart")

    def _close_handshake(self, code: int, reason: str) -> None:
        """The closing handshake with ``code``: the close frame, then reading again (what the
        client still sends is dropped) until its close frame comes back or ``close_timeout``
        passes. Closing the socket at once, with unread bytes from the client in it, would reset
        the connection instead: the client would see an error, not the code."""
        if self.close_sent or self.transport.is_closing():
            return
        self.stop_keepalive()
        self.queue.put_nowait({"type": "websocket.disconnect", "code": code})
        self.conn.send_close(code, reason)
        self.transport.write(b"".join(self.conn.data_to_send()))
        self.close_sent = True
        if self.read_paused:
            self.read_paused = False
            self.transport.resume_reading()
        self.close_timer = self.loop.call_later(self.close_timeout, self.transport.close)
