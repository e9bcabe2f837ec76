"""Raw bytes on a socket, for tests that must send what no well-behaved client library sends:
WebSocket frames of any kind (pings, pongs, fragments, invalid UTF-8), header blocks of any
size. Plus the server process's resident memory, read from /proc, and an ASGI application that
records what reaches it (behind the lane).

Imported by the test modules of this folder (``import wire``): pytest puts the folder on the
path, as for tests/clients/support.py.
"""
from __future__ import annotations

import base64
import importlib.util
import os
import socket
import struct
import sys
from pathlib import Path
from urllib.parse import urlsplit

TEXT, BINARY, CONT, CLOSE, PING, PONG = 1, 2, 0, 8, 9, 10
SERVICE_CONFTEST = Path(__file__).with_name("conftest.py")


def service_helpers():
    """This folder's conftest.py as a module (``start_server``, ``make_models_dir``, ...), for a
    fixture of wider scope than ``launch``. Loaded by path under the name tests/browser uses:
    ``import conftest`` could find another folder's."""
    module = sys.modules.get("iik_service_helpers")
    if module is None:
        spec = importlib.util.spec_from_file_location("iik_service_helpers", SERVICE_CONFTEST)
        module = importlib.util.module_from_spec(spec)
        sys.modules["iik_service_helpers"] = module
        try:
            spec.loader.exec_module(module)
        except BaseException:
            del sys.modules["iik_service_helpers"]
            raise
    return module


def rss_bytes(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) * 1024
    raise AssertionError(f"no VmRSS for process {pid}")


def connect(url: str, timeout: float = 30) -> socket.socket:
    parts = urlsplit(url)
    return socket.create_connection((parts.hostname, parts.port), timeout=timeout)


def read_head(sock: socket.socket) -> bytes:
    """An HTTP answer's status line and headers (and whatever followed them in the same reads)."""
    received = b""
    while b"\r\n\r\n" not in received:
        chunk = sock.recv(65536)
        if not chunk:
            break
        received += chunk
    return received


def websocket(url: str, path: str = "/v1/stream", headers: bytes = b"", timeout: float = 30) -> socket.socket:
    """A socket after a completed WebSocket handshake (fails if the server refused it)."""
    sock = connect(url, timeout)
    key = base64.b64encode(os.urandom(16))
    sock.sendall(b"GET " + path.encode() + b" HTTP/1.1\r\nHost: test\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                 b"Sec-WebSocket-Key: " + key + b"\r\nSec-WebSocket-Version: 13\r\n" + headers + b"\r\n")
    head = read_head(sock)
    assert head.startswith(b"HTTP/1.1 101"), head[:300]
    return sock


def frame(opcode: int, payload: bytes = b"", fin: bool = True) -> bytes:
    """One masked client frame."""
    mask = os.urandom(4)
    body = bytes(b ^ mask[i % 4] for i, b in enumerate(payload))
    first = (0x80 if fin else 0) | opcode
    size = len(payload)
    if size < 126:
        length = bytes([0x80 | size])
    elif size < 65536:
        length = bytes([0x80 | 126]) + struct.pack("!H", size)
    else:
        length = bytes([0x80 | 127]) + struct.pack("!Q", size)
    return bytes([first]) + length + mask + body


def read_frame(sock: socket.socket) -> tuple[int, bytes]:
    """One unmasked server frame: (opcode, payload)."""
    def exactly(n: int) -> bytes:
        out = b""
        while len(out) < n:
            chunk = sock.recv(n - len(out))
            if not chunk:
                raise ConnectionError("closed")
            out += chunk
        return out

    first, second = exactly(2)
    size = second & 0x7F
    if size == 126:
        size = struct.unpack("!H", exactly(2))[0]
    elif size == 127:
        size = struct.unpack("!Q", exactly(8))[0]
    return first & 0x0F, exactly(size)


def close_code(payload: bytes) -> int:
    return struct.unpack("!H", payload[:2])[0] if len(payload) >= 2 else 1005


def send_until_closed(sock: socket.socket, data: bytes, most_bytes: int) -> bool:
    """Send ``data`` again and again, at most ``most_bytes`` in all; whether the server closed
    the connection (a reset or a broken pipe) before that."""
    sent = 0
    try:
        while sent < most_bytes:
            sock.sendall(data)
            sent += len(data)
    except OSError:
        return True
    return False


def closed_by_server(sock: socket.socket, timeout: float = 30) -> bool:
    """Whether the server closes the connection within ``timeout`` s (what it sends is read and dropped)."""
    sock.settimeout(timeout)
    try:
        while sock.recv(65536):
            pass
    except (ConnectionResetError, BrokenPipeError):
        return True
    except TimeoutError:
        return False
    return True


class Recorder:
    """An ASGI application that records each request's body and answers 204."""

    def __init__(self) -> None:
        self.bodies: list[bytes] = []

    async def __call__(self, scope, receive, send) -> None:
        body = b""
        while True:
            message = await receive()
            body += message.get("body", b"")
            if not message.get("more_body", False):
                break
        self.bodies.append(body)
        await send({"type": "http.response.start", "status": 204, "headers": []})
        await send({"type": "http.response.body", "body": b""})
