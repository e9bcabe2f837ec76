"""The serving stack: the fastest of uvicorn's parts this installation has.

- HTTP: the httptools (C) parser, else h11 (pure Python); both guarded by
  :mod:`service.connections`.
- Event loop: uvloop, else asyncio's own.
- WebSocket: the ``websockets`` package, through uvicorn's sans-I/O protocol where this uvicorn
  has it. Measured on bench/bench_service.py's echo floor (httptools, uvloop, one message in
  flight, median of 3 runs of 3,000 round trips): websockets-sansio 0.057 ms p50 / 0.130 ms
  p99, the classic websockets protocol 0.073 / 0.242 ms, wsproto 0.167 / 0.360 ms.

httptools and uvloop are dependencies of the package, but either can be missing (a platform
without wheels, an install with ``--no-deps``): the service then serves on the pure-Python
part, and the start-up line says which parts it runs on.

The sans-I/O WebSocket protocol is served through :class:`service.websocket.GuardedWebSocketProtocol`
(control-frame budget, draining with 1012); a uvicorn without it serves the classic
``websockets`` protocol as it is.
"""
from __future__ import annotations

import importlib.util
from dataclasses import dataclass

from uvicorn.config import WS_PROTOCOLS

from .connections import GuardedH11Protocol, GuardedHttpToolsProtocol

WS_PROTOCOL = "websockets-sansio" if "websockets-sansio" in WS_PROTOCOLS else "websockets"


def _ws_protocol():
    """What uvicorn is given for WebSockets: our guarded class where uvicorn has the sans-I/O
    protocol, else uvicorn's name of the classic one."""
    if WS_PROTOCOL != "websockets-sansio":
        return WS_PROTOCOL
    from .websocket import GuardedWebSocketProtocol

    return GuardedWebSocketProtocol


@dataclass(frozen=True)
class Stack:
    http: type
    loop: str  # uvicorn's name for the event loop: "uvloop" or "asyncio"
    ws: str
    ws_protocol: object = None  # a protocol class, or uvicorn's name of one

    def describe(self) -> str:
        """For the start-up line, e.g. ``httptools, uvloop, websockets-sansio``."""
        http = "httptools" if self.http is GuardedHttpToolsProtocol else "h11 (httptools not installed)"
        loop = "uvloop" if self.loop == "uvloop" else "asyncio (uvloop not installed)"
        return f"{http}, {loop}, {self.ws}"


def choose() -> Stack:
    http = GuardedHttpToolsProtocol if GuardedHttpToolsProtocol is not None else GuardedH11Protocol
    return Stack(http=http, loop="uvloop" if _importable("uvloop") else "asyncio", ws=WS_PROTOCOL,
                 ws_protocol=_ws_protocol())


def _importable(name: str) -> bool:
    try:
        return importlib.util.find_spec(name) is not None and bool(__import__(name))
    except ImportError:
        return False
