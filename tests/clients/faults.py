"""Faults for the clients' tests: a replica to kill or restart, and a relay that sees the wire.

``Replica`` is one real ``iik serve`` on a fixed loopback port, which a test kills (SIGKILL),
or stops with SIGTERM, and starts again on the same port.

``Relay`` is a TCP relay on loopback in front of a replica. It passes every byte both ways
unchanged and records, per client connection, the head of every HTTP request (the WebSocket
upgrade's included) and every WebSocket message the client sent, unmasked and parsed. That is
how the tests see what went over the wire: the ``Authorization`` header, the ids of the frames
sent again after a reconnect, their ``reset``. It can also

- hold: at the n-th WebSocket message from now, stop passing that connection's messages on and
  run an action in a thread (the test kills or restarts the replica there), so the message held
  surely has no answer when the connection goes;
- answer the next HTTP requests (or WebSocket upgrades) itself, with a response given as bytes
  (a 503 and its ``Retry-After``, as a draining replica or a load balancer answers; a 401), or
  by dropping the connection (``None``), then pass requests on again.

While the replica is down, a connection to the relay is accepted and reset at once: the client
sees its connection fail, as it would against the replica's closed port.
"""
from __future__ import annotations

import asyncio
import json
import signal
import subprocess
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from support import service_helpers

UPSTREAM_LOST = (ConnectionResetError, BrokenPipeError, asyncio.IncompleteReadError)
PASS = b"pass"  # in answer_next: this request goes on to the replica


class Replica:
    """One ``iik serve`` on a port that stays the same across restarts."""

    def __init__(self, root: Path) -> None:
        helpers = service_helpers()
        root.mkdir(parents=True, exist_ok=True)
        self.models_dir = helpers.make_models_dir(root)
        self.port = helpers.free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.log_path = root / "replica.log"
        self.process: subprocess.Popen | None = None
        self.exit_codes: list[int] = []  # of each stop, in order (SIGKILL: -9)

    def start(self) -> None:
        helpers = service_helpers()
        with self.log_path.open("ab") as log:
            self.process = subprocess.Popen(
                [*helpers.iik_command(), "serve", "--models-dir", str(self.models_dir), "--port", str(self.port)],
                stdout=log, stderr=subprocess.STDOUT, cwd=self.models_dir.parent)
        server = helpers.Server(self.url, self.process, self.log_path, self.models_dir)
        helpers.wait_ready(server)
        helpers.wait_warm(server)  # tracked frames would wait for the warm-up anyway; this keeps runs alike

    def kill(self) -> None:
        self.process.send_signal(signal.SIGKILL)
        self.exit_codes.append(self.process.wait(timeout=60))

    def terminate(self) -> None:
        """SIGTERM: the server drains (closing each stream with 1012) and exits."""
        self.process.send_signal(signal.SIGTERM)
        self.exit_codes.append(self.process.wait(timeout=120))

    def running(self) -> bool:
        return self.process is not None and self.process.poll() is None

    def stop(self) -> None:
        if self.running():
            self.process.kill()
            self.process.wait(timeout=60)

    def log(self) -> str:
        return self.log_path.read_text(errors="replace") if self.log_path.exists() else ""


@dataclass
class Connection:
    """What one client connection to the relay carried from the client."""

    index: int
    refused: bool = False  # the replica was down: the connection was reset at once
    requests: list[dict] = field(default_factory=list)  # {"method", "path", "headers", "at", "relay_answered"}
    messages: list = field(default_factory=list)  # the client's WebSocket messages, parsed JSON, in order
    held_from: int | None = None  # index in ``messages`` from which none was passed on

    @property
    def upgraded(self) -> bool:
        return any(r["headers"].get("upgrade", "").lower() == "websocket" for r in self.requests)

    def requests_of(self, message_index: int) -> list[dict]:
        """The requests of a message (an array message holds several)."""
        message = self.messages[message_index]
        return message if isinstance(message, list) else [message]


def _unmask(data: bytes, mask: bytes) -> bytes:
    if not mask or not data:
        return data
    key = (mask * (len(data) // 4 + 1))[:len(data)]
    return (int.from_bytes(data, "big") ^ int.from_bytes(key, "big")).to_bytes(len(data), "big")


def _head(raw: bytes) -> dict:
    lines = raw.decode("latin-1").split("\r\n")
    method, path, _ = (lines[0].split(" ", 2) + ["", ""])[:3]
    headers = {}
    for line in lines[1:]:
        if ":" in line:
            name, value = line.split(":", 1)
            headers[name.strip().lower()] = value.strip()
    return {"method": method, "path": path, "headers": headers, "at": time.monotonic(), "relay_answered": None}


class Relay:
    """See the module's docstring. Use as a context manager; ``url`` is the client's base URL."""

    def __init__(self, upstream_port: int) -> None:
        self.upstream_port = upstream_port
        self.connections: list[Connection] = []
        self.port: int | None = None
        self._messages = 0
        self._hold_at: int | None = None
        self._action = None
        self._action_thread: threading.Thread | None = None
        self._action_error: BaseException | None = None
        self._answers: list = []
        self._upgrade_answers: list = []
        self._loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self._loop.run_forever, daemon=True)
        self._server = None
        self._writers: set = set()

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def __enter__(self) -> "Relay":
        self._thread.start()
        self._server = asyncio.run_coroutine_threadsafe(
            asyncio.start_server(self._serve, "127.0.0.1", 0), self._loop).result(10)
        self.port = self._server.sockets[0].getsockname()[1]
        return self

    def __exit__(self, *exc) -> None:
        async def shut():
            self._server.close()
            for writer in list(self._writers):
                writer.transport.abort()

        asyncio.run_coroutine_threadsafe(shut(), self._loop).result(10)
        self._loop.call_soon_threadsafe(self._loop.stop)
        self._thread.join(10)

    def hold_at(self, count: int, action) -> None:
        """Hold the ``count``-th WebSocket message from now (and the rest of its connection's),
        then run ``action()`` in a thread; :meth:`wait_action` joins it."""
        self._hold_at = self._messages + count
        self._action = action

    def wait_action(self, timeout: float = 300) -> None:
        if self._action_thread is not None:
            self._action_thread.join(timeout)
            assert not self._action_thread.is_alive(), "the relay's action did not finish"
        if self._action_error is not None:
            raise self._action_error

    @property
    def action_started(self) -> bool:
        return self._action_thread is not None

    def answer_next(self, *answers, upgrades: bool = False) -> None:
        """The next HTTP requests (with ``upgrades``, the next WebSocket upgrades) get these
        instead of the replica's answer: bytes are sent as the response (then the connection is
        closed), None drops the connection, PASS lets that one through."""
        (self._upgrade_answers if upgrades else self._answers).extend(answers)

    def websocket_connections(self) -> list[Connection]:
        return [c for c in self.connections if c.upgraded]

    def http_requests(self) -> list[dict]:
        return [r for c in self.connections for r in c.requests
                if r["headers"].get("upgrade", "").lower() != "websocket"]

    # --- the relay's own loop ----------------------------------------------------------------

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        record = Connection(len(self.connections))
        self.connections.append(record)
        self._writers.add(writer)
        try:
            up_reader, up_writer = await asyncio.open_connection("127.0.0.1", self.upstream_port)
        except OSError:
            record.refused = True
            writer.transport.abort()
            self._writers.discard(writer)
            return
        self._writers.add(up_writer)
        back = asyncio.ensure_future(self._back(up_reader, writer))
        try:
            await self._forth(reader, up_writer, writer, record)
        except (*UPSTREAM_LOST, OSError):
            pass
        finally:
            up_writer.transport.abort()
            await asyncio.gather(back, return_exceptions=True)
            self._writers.discard(up_writer)
            self._writers.discard(writer)

    async def _back(self, up_reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        """Replica to client, byte for byte; the replica's end is passed on as it came."""
        try:
            while data := await up_reader.read(65536):
                writer.write(data)
                await writer.drain()
        except UPSTREAM_LOST:
            writer.transport.abort()  # reset by the replica: reset the client too
            return
        except OSError:
            pass
        writer.close()  # closed by the replica (or killed: the kernel closes its sockets)

    async def _forth(self, reader, up_writer, writer, record: Connection) -> None:
        """Client to replica: HTTP requests one by one, then (after an upgrade) WebSocket frames."""
        while True:
            try:
                raw = await reader.readuntil(b"\r\n\r\n")
            except asyncio.IncompleteReadError:
                return
            request = _head(raw)
            record.requests.append(request)
            upgrade = request["headers"].get("upgrade", "").lower() == "websocket"
            if upgrade and self._upgrade_answers and self._upgrade_answers[0] is not PASS:
                await self._answer(self._upgrade_answers.pop(0), request, writer)
                return
            if upgrade and self._upgrade_answers:
                self._upgrade_answers.pop(0)
            if upgrade:
                up_writer.write(raw)
                await up_writer.drain()
                await self._frames(reader, up_writer, record)
                return
            body = await reader.readexactly(int(request["headers"].get("content-length", "0") or 0))
            answer = self._answers.pop(0) if self._answers else PASS
            if answer is not PASS:
                await self._answer(answer, request, writer)
                return
            up_writer.write(raw + body)
            await up_writer.drain()

    @staticmethod
    async def _answer(answer: bytes | None, request: dict, writer) -> None:
        request["relay_answered"] = "dropped" if answer is None else answer.split(b"\r\n", 1)[0].decode()
        if answer is None:
            writer.transport.abort()
            return
        writer.write(answer)
        await writer.drain()
        writer.close()

    async def _frames(self, reader, up_writer, record: Connection) -> None:
        parts: list[bytes] = []
        while True:
            try:
                head = await reader.readexactly(2)
                length = head[1] & 0x7F
                extended = b""
                if length == 126:
                    extended = await reader.readexactly(2)
                elif length == 127:
                    extended = await reader.readexactly(8)
                if extended:
                    length = int.from_bytes(extended, "big")
                mask = await reader.readexactly(4) if head[1] & 0x80 else b""
                payload = await reader.readexactly(length)
            except asyncio.IncompleteReadError:
                return
            opcode = head[0] & 0x0F
            if opcode in (0x0, 0x1, 0x2):  # continuation, text, binary
                parts.append(_unmask(payload, mask))
                if not head[0] & 0x80:  # not the message's last frame
                    if record.held_from is None:
                        up_writer.write(head + extended + mask + payload)
                    continue
                record.messages.append(json.loads(b"".join(parts)))
                parts = []
                self._messages += 1
                if self._hold_at is not None and self._messages >= self._hold_at and record.held_from is None:
                    self._hold_at = None
                    record.held_from = len(record.messages) - 1
                    self._start_action()
                if record.held_from is not None:
                    continue
            up_writer.write(head + extended + mask + payload)  # control frames (close, ping) always pass
            await up_writer.drain()

    def _start_action(self) -> None:
        def run():
            try:
                self._action()
            except BaseException as err:  # re-raised by wait_action, in the test's thread
                self._action_error = err

        self._action_thread = threading.Thread(target=run, daemon=True)
        self._action_thread.start()


def http_response(status: str, body: bytes, content_type: str, retry_after: str | None = None) -> bytes:
    headers = [b"HTTP/1.1 " + status.encode(), b"Content-Type: " + content_type.encode(),
               b"Content-Length: " + str(len(body)).encode(), b"Connection: close"]
    if retry_after is not None:
        headers.append(b"Retry-After: " + retry_after.encode())
    return b"\r\n".join(headers) + b"\r\n\r\n" + body


def http_503(retry_after: str | None = None) -> bytes:
    """A 503 as a load balancer without a ready replica sends it (HTML)."""
    return http_response("503 Service Unavailable", b"<html><body>503 Service Unavailable</body></html>",
                         "text/html", retry_after)


def _error_body(code: str, message: str) -> bytes:
    return json.dumps({"error": {"code": code, "message": message}}).encode()


def deadline_503() -> bytes:
    """The service's own 503 for a computation that ran past its deadline (not worth retrying)."""
    return http_response("503 Service Unavailable", _error_body("deadline_exceeded", "the computation ran past "
                         "the request deadline"), "application/json")


def unauthorized_401() -> bytes:
    """What a server with keys answers a request without a valid one."""
    return http_response("401 Unauthorized", _error_body("unauthorized", "a valid API key is needed"),
                         "application/json")
