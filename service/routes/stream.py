"""``/v1/stream``: the WebSocket for targets at frame rate.

The route only moves frames: it accepts the connection, hands each message's text to the
connection's :class:`~..stream_protocol.Session` (which reads, validates and answers it: the
protocol's one home) and sends the answer back, counting messages and tracks for ``/metrics``.

A binary frame holding UTF-8 JSON is read as a text frame (some engines' sockets only send
binary). When the server shuts down, the connection answers the messages it has read and closes
with 1012 (service/websocket.py). If the shutdown's grace ends first, the message being computed
is answered with ``shutting_down`` errors (one per request, with their ids) before the close.
Frames above the transport's hard limit (4× the message limit) close the connection with 1009.
"""
from __future__ import annotations

import asyncio
import logging
import time

from fastapi import APIRouter, WebSocket
from starlette.websockets import WebSocketDisconnect

from .. import metrics
from ..deps import RegistryDep, SettingsDep
from ..errors import ApiError
from ..stream_protocol import Session, error_answer
from ..work import ClientGone

router = APIRouter(tags=["stream"])
log = logging.getLogger("iik.service")


@router.websocket("/v1/stream")
async def stream(websocket: WebSocket, registry: RegistryDep, settings: SettingsDep) -> None:
    # A browser that offered the "iik" subprotocol (to carry its key: service/keys.py) fails
    # the connection unless the server answers with it.
    await websocket.accept("iik" if "iik" in websocket.scope.get("subprotocols", ()) else None)
    session = Session(registry, settings, websocket.app.state.pool, websocket)
    metrics.WS_OPEN.inc()
    metrics.WS_OPENED.inc()
    tracks = 0
    try:
        while True:
            message = await session.receive()
            if message["type"] == "websocket.disconnect":
                return
            started = time.perf_counter()
            text = _text_of(message)
            if text is None:
                reply = error_answer(None, ApiError(422, "invalid_message", "binary frames must hold UTF-8 JSON text"))
            else:
                # Inline rather than in a helper coroutine: one frame less on every message.
                try:
                    reply = await session.reply(text)
                except asyncio.CancelledError:  # the shutdown's grace ran out (see the module's notes)
                    await _answer_and_close(websocket, session.interrupted())
                    return
                except ClientGone:
                    raise
                except Exception:  # a bug answers an internal error and keeps the connection
                    log.exception("internal error answering a stream message")
                    reply = error_answer(None, ApiError(
                        500, "internal_error", "the service failed to answer; the error has been logged"))
            metrics.ws_message(time.perf_counter() - started)
            held = len(session.tracks)
            if held != tracks:
                metrics.TRACKS.inc(held - tracks)
                tracks = held
            await websocket.send({"type": "websocket.send", "text": reply.decode()})
    except (ClientGone, WebSocketDisconnect, OSError):
        return  # the client left while we were answering
    finally:
        metrics.WS_OPEN.dec()
        metrics.TRACKS.dec(tracks)
        if session.incoming is not None:
            session.incoming.cancel()


async def _answer_and_close(websocket: WebSocket, reply: bytes) -> None:
    try:
        await websocket.send({"type": "websocket.send", "text": reply.decode()})
        await websocket.send({"type": "websocket.close", "code": 1012, "reason": "service restart"})
    except (WebSocketDisconnect, OSError, RuntimeError, asyncio.CancelledError):
        pass  # the client has gone, or the connection closed meanwhile: nobody to tell


def _text_of(message: dict) -> str | None:
    text = message.get("text")
    if text is not None:
        return text
    # Binary frames are accepted when they hold UTF-8 JSON: some engines' sockets only send binary.
    try:
        return (message.get("bytes") or b"").decode("utf-8")
    except UnicodeDecodeError:
        return None
