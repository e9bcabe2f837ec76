"""A rig that streams tracked targets over ``/v1/stream`` and survives its replica going away.

What a game engine's rig does at a fixed rate (90 Hz by default): every frame it sends one
WebSocket message, an array with one tracked ``solve`` per limb (two by default, a pair of
feet), and goes on to the next frame without waiting for the answer. It is written here, on
the ``websockets`` package alone, so that the fleet's tests and bench measure the fleet and
not the project's client library.

When the connection ends (the replica was killed, or closed it with 1012 while stopping)
the rig reconnects to the same address, HAProxy's, with capped exponential backoff and full
jitter (a random wait between 0 and min(cap, first * 2**attempt)), so that the rigs of one
replica do not all come back in the same millisecond. On the new connection it re-sends
every frame that had no answer, under its original id, and each track's next frame carries
``"reset": true``: the new replica holds none of the old connection's tracks, and the reset
says so instead of silently starting a new track. Ticks that fall while it has no
connection send nothing (an engine sends its current pose, not a backlog); they are counted.

Everything is recorded for the caller: when each frame was first sent and every answer it
got (so a frame answered twice or never is seen by its id), which connection and replica
answered (HAProxy's ``X-Iik-Replica`` header on the upgrade), whether each limb's answer was
tracked, and every reconnect.
"""
from __future__ import annotations

import asyncio
import json
import math
import random
import time
from collections import Counter
from dataclasses import dataclass, field

import websockets
from websockets.exceptions import ConnectionClosed, InvalidHandshake, InvalidStatus

try:  # a dependency of the service; the rig only needs it to spend less time per frame
    import orjson

    def dumps(value) -> str:
        return orjson.dumps(value).decode()

    loads = orjson.loads
except ImportError:  # pragma: no cover
    dumps, loads = json.dumps, json.loads

MODELS = ("cmu/right_leg", "cmu/left_leg")
# A point each foot reaches; the targets circle around it (1 unit, one turn every 2 s).
CENTRES = {"cmu/right_leg": (-3.0, -14.0, 1.0), "cmu/left_leg": (3.0, -14.0, 1.0)}
REPLICA_HEADER = "X-Iik-Replica"


def target(model: str, frame: int, rate_hz: float, phase: float) -> list[float]:
    x, y, z = CENTRES[model]
    angle = phase + 2 * math.pi * 0.5 * frame / rate_hz
    return [x + math.cos(angle), y + 0.5 * math.sin(angle), z + math.sin(angle)]


@dataclass
class Answer:
    frame: int
    sent: float  # when the frame was first sent (time.monotonic())
    answered: float
    connection: int  # 0 for the first connection, 1 after the first reconnect, ...
    replica: str | None
    tracked: tuple[bool, ...]  # one per limb
    reset: bool  # this answer's message carried a reset (the first frame on a new connection)
    resent: bool  # the frame was sent again after a reconnect (its first sending got no answer)
    error: str | None = None  # the error code when a limb was answered with an error

    @property
    def latency(self) -> float:
        return self.answered - self.sent


@dataclass
class Reconnect:
    closed_at: float
    close_code: int | None
    replica_before: str | None
    connected_at: float | None = None  # None: the rig stopped before it got back
    replica_after: str | None = None
    attempts: int = 0  # connection attempts until one succeeded
    failures: list[str] = field(default_factory=list)  # why the failed attempts failed


class Rig:
    """``await rig.run(stop)`` streams until ``stop`` is set, then closes its connection."""

    def __init__(self, url: str, name: str, *, rate_hz: float = 90.0, models=MODELS,
                 backoff_first: float = 0.05, backoff_cap: float = 2.0, seed: int | None = None):
        self.url = url
        self.name = name
        self.rate_hz = rate_hz
        self.models = tuple(models)
        self.tracks = tuple(f"{name}.{i}" for i in range(len(self.models)))
        self.backoff_first = backoff_first
        self.backoff_cap = backoff_cap
        self.random = random.Random(seed if seed is not None else name)
        self.phase = self.random.uniform(0, 2 * math.pi)
        self.first_sent: dict[int, float] = {}  # frame -> when it was first sent
        self.pending: dict[int, None] = {}  # frames sent and not answered yet, in order
        self.answers: list[Answer] = []
        self.counts: Counter[int] = Counter()  # frame -> answers received
        self.reconnects: list[Reconnect] = []
        self.connection = -1
        self.replica: str | None = None
        self.connected = asyncio.Event()
        self._reset_due: set[int] = set()
        self._resets_sent: set[int] = set()  # frames whose last sending carried a reset
        self.resent: set[int] = set()  # frames sent again on a new connection

    # --- what the caller reads -------------------------------------------------------------
    def lost(self) -> list[int]:
        """Frames sent and never answered."""
        return sorted(f for f in self.first_sent if self.counts[f] == 0)

    def duplicated(self) -> list[int]:
        return sorted(f for f, n in self.counts.items() if n > 1)

    def skipped_ticks(self) -> int:
        """Ticks that fell while the rig had no connection (nothing was sent for them)."""
        end = time.monotonic()
        return sum(round(((r.connected_at or end) - r.closed_at) * self.rate_hz) for r in self.reconnects)

    def unknown(self) -> list[int]:
        """Answers to frames this rig never sent (must be none)."""
        return sorted(f for f in self.counts if f not in self.first_sent)

    # --- the stream ------------------------------------------------------------------------------
    def _message(self, frame: int) -> str:
        requests = []
        reset_any = False
        for i, (model, track) in enumerate(zip(self.models, self.tracks)):
            request = {"id": f"{frame}:{i}", "op": "solve", "model": model,
                       "target": target(model, frame, self.rate_hz, self.phase + i), "track": track}
            if i in self._reset_due:
                request["reset"] = True
                reset_any = True
            requests.append(request)
        self._reset_due.clear()
        if reset_any:
            self._resets_sent.add(frame)
        else:
            self._resets_sent.discard(frame)
        return dumps(requests)

    async def _connect(self, stop: asyncio.Event, reconnect: Reconnect | None):
        attempt = 0
        while not stop.is_set():
            if reconnect is not None:
                wait = self.random.uniform(0, min(self.backoff_cap, self.backoff_first * 2 ** attempt))
                try:
                    await asyncio.wait_for(stop.wait(), timeout=wait)
                    return None
                except TimeoutError:
                    pass
            attempt += 1
            try:
                ws = await websockets.connect(self.url, open_timeout=5, close_timeout=1, compression=None,
                                              ping_interval=20, ping_timeout=20, max_size=2 ** 22)
            except (OSError, InvalidHandshake, TimeoutError) as err:
                if reconnect is None and attempt >= 20:
                    raise
                if reconnect is not None:
                    reconnect.failures.append(
                        f"HTTP {err.response.status_code}" if isinstance(err, InvalidStatus) else type(err).__name__)
                    reconnect.attempts = attempt
                else:
                    await asyncio.sleep(0.1)
                continue
            self.connection += 1
            self.replica = ws.response.headers.get(REPLICA_HEADER)
            if reconnect is not None:
                reconnect.connected_at = time.monotonic()
                reconnect.replica_after = self.replica
                reconnect.attempts = attempt
            return ws
        return None

    async def _read(self, ws, connection: int, replica: str | None) -> None:
        try:
            await self._read_all(ws, connection, replica)
        except ConnectionClosed:  # closed abnormally, or with a code other than 1000/1001
            pass

    async def _read_all(self, ws, connection: int, replica: str | None) -> None:
        async for raw in ws:
            now = time.monotonic()
            answers = loads(raw)
            frame = int(str(answers[0]["id"]).split(":")[0])
            self.counts[frame] += 1
            self.pending.pop(frame, None)
            errors = [a["error"]["code"] for a in answers if "error" in a]
            self.answers.append(Answer(
                frame, self.first_sent.get(frame, now), now, connection, replica,
                tuple(bool(a.get("result", {}).get("tracked")) for a in answers), frame in self._resets_sent,
                frame in self.resent, errors[0] if errors else None))

    async def _send(self, ws, resend: bool) -> None:
        """Sends the unanswered frames again (after a reconnect), then a frame every tick, until
        the connection fails or the task is cancelled (the reader ended, or the rig stops)."""
        period = 1.0 / self.rate_hz
        try:
            if resend:
                self._reset_due = set(range(len(self.models)))
                for unanswered in list(self.pending):
                    self.resent.add(unanswered)
                    await ws.send(self._message(unanswered))
            next_tick = time.monotonic()
            while True:
                now = time.monotonic()
                if now < next_tick:
                    await asyncio.sleep(next_tick - now)
                    continue
                # After a stall (a busy machine) the rig goes on from now rather than sending
                # the missed frames in a burst.
                next_tick += period
                if next_tick < now:
                    next_tick = now + period
                self._frame += 1
                self.first_sent[self._frame] = now
                self.pending[self._frame] = None
                await ws.send(self._message(self._frame))
        except ConnectionClosed:
            pass

    async def run(self, stop: asyncio.Event) -> None:
        self._frame = 0
        reconnect: Reconnect | None = None
        while not stop.is_set():
            ws = await self._connect(stop, reconnect)
            if ws is None:
                break
            connection, replica = self.connection, self.replica
            self.connected.set()
            # The sender sleeps from tick to tick; the connection's end (the reader returns)
            # or the rig's stop cancels it at once.
            sender = asyncio.create_task(self._send(ws, reconnect is not None))
            reader = asyncio.create_task(self._read(ws, connection, replica))
            stopper = asyncio.create_task(stop.wait())
            for task in (reader, stopper):
                task.add_done_callback(lambda _: sender.cancel())
            await asyncio.wait([sender])
            stopper.cancel()
            if stop.is_set() and not reader.done():
                # Answers to the last frames may still be on their way: wait for them (up to a
                # second) before closing, so that a frame is unanswered only when it was lost.
                deadline = time.monotonic() + 1.0
                while self.pending and not reader.done() and time.monotonic() < deadline:
                    await asyncio.sleep(0.01)
                await ws.close()
            await reader
            if stop.is_set():
                break
            self.connected.clear()
            reconnect = Reconnect(time.monotonic(), ws.close_code, replica)
            self.reconnects.append(reconnect)
