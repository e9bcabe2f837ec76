"""The start-up's warm-up, per entry point, and the requests that arrive while it runs.

The solver's kernels are compiled on their first call (or loaded from numba's cache; ``iik
compile`` fills it ahead, see iik_core/entry_points.py, whose table of entry points this module
runs). Only ``plain`` (the map lookup behind plain solves and plain batches) is compiled before
the service serves; the other entry points compile one after another on a background thread
meanwhile (:func:`start_in_background`), at a lower priority, and :class:`Warming` keeps which
are ready. A request that needs one still compiling must not call it: the call would hold the
event loop (or a heavy-work thread) for the seconds the compiler takes.

So a request is read and validated as ever (a plain one, or one with an error, is answered at
once whatever its size); then :func:`needs` names the entry points its answer runs, and if any
is not ready it waits for *those* (:func:`after_warm_up`), asynchronously, as long as its
deadline (``IIK_REQUEST_TIMEOUT``) allows. An entry point a request waits for is compiled next
(:meth:`Warming.want`). When the wait is expected to last past the deadline, or the entry
points are still not ready when it passes, the request is refused with 503 ``warming`` (HTTP,
with ``Retry-After``) or a ``warming`` error answer (WebSocket), naming only the entry points it
waits for and how long they should take. The body is always read first, so a client sending a
large body is never left with its body unread (and cut off by the body timeout) while it waits.
``/readyz`` lists the entry points still warming.
"""
from __future__ import annotations

import asyncio
import logging
import math
import os
import threading
import time

from iik_core.entry_points import BY_NAME, ENTRY_POINTS, compile_entry_point

from .bodies import PlainSolve
from .errors import ApiError
from .schemas import BatchRequest, CandidatesRequest, RefineRequest

log = logging.getLogger("iik.service")

PLAIN = "plain"
# Compiled on the background thread, in this order (unless a waiting request asks for one first).
BACKGROUND = tuple(point.name for point in ENTRY_POINTS if point.name != PLAIN)
_ORDER = {name: i for i, name in enumerate(BACKGROUND)}
WARM_UP_NICE = 10  # as the heavy-work threads: the event loop gets the cores first


# --- which entry points a request needs ------------------------------------------------------------

def needs(req, tracked: bool = False) -> tuple[str, ...]:
    """The background entry points answering the validated request ``req`` runs (a WebSocket
    track's frame: ``tracked``), in their compile order; () when the plain lookup serves it."""
    if type(req) is PlainSolve and not tracked:
        return ()
    if isinstance(req, CandidatesRequest):
        return ("candidates",)
    batch = isinstance(req, BatchRequest)
    orientation = (req.orientations if batch else req.orientation) is not None
    hint = (req.hints if batch else req.hint) is not None
    goal = orientation or hint
    tracked = tracked or (not isinstance(req, RefineRequest) and (req.previous is not None or batch and req.sequence))
    refined = tracked or isinstance(req, RefineRequest) or req.refine
    names = set()
    if hint:  # with or without an orientation: the hint's kernels cover both
        names.add("hints")
    elif orientation:
        names.add("6-DOF")
    # A batch's targets may have null goals (answered as plain ones); a track's first frame, or
    # one after a jump, is answered as a stateless refined one.
    if refined and (batch or not goal):
        names.add("refine")
    if tracked:
        names.add("tracked 6-DOF" if goal else "tracking")
        if batch:
            names.add("tracking")
    return tuple(sorted(names, key=_ORDER.__getitem__))


# --- the warm-up's state -------------------------------------------------------------------------

class Warming:
    """Which entry points are still to compile, the one compiling, and who waits for which.

    Written by the warm-up thread, read by ``/readyz`` and by requests on the event loop; one
    lock keeps a waiter from registering just as its entry points become ready (and then never
    being told).
    """

    def __init__(self, names: tuple[str, ...] = ()) -> None:
        self._lock = threading.Lock()
        self._pending = list(names)  # not yet compiled, the running one included, in run order
        self._running: str | None = None
        self._waiters: list[tuple[frozenset, object]] = []
        self._extra: dict[str, object] = {}  # steps that compile nothing (see add_step)
        self.done = not names
        self.started = False
        self.seconds: dict[str, float] = {}
        self.step_started: float | None = None  # time.monotonic() when the running step began

    @property
    def pending(self) -> list[str]:
        """The entry points not yet compiled, in the order they will be."""
        with self._lock:
            return list(self._pending)

    def add_step(self, name: str, run) -> None:
        """One more step for the warm-up thread after the entry points: ``run()``, listed by
        ``/readyz`` until it returns (the heavy-work processes starting, say). No request waits
        for it. Only before the warm-up starts."""
        with self._lock:
            if not self.done and not self.started:
                self._extra[name] = run
                self._pending.append(name)

    def extra_step(self, name: str):
        """The function of a step added by :meth:`add_step`, or None for an entry point."""
        return self._extra.get(name)

    def ready(self, names) -> bool:
        """Whether every entry point of ``names`` is compiled."""
        if self.done:
            return True
        with self._lock:
            return not any(name in self._pending for name in names)

    def estimate(self, names=None) -> float:
        """Seconds until every entry point of ``names`` (default: all) should be compiled: the
        reference durations of those still to run up to the last of them, scaled by how this
        machine did on the ones done so far, less the time the running one has taken; 0 when
        they are ready."""
        with self._lock:
            pending, done, step_started = list(self._pending), dict(self.seconds), self.step_started
        wanted = [name for name in pending if names is None or name in names]
        if self.done or not wanted:
            return 0.0
        last = pending.index(wanted[-1])
        reference_done = sum(_reference(name) for name in done)
        pace = sum(done.values()) / reference_done if reference_done else 1.0
        left = pace * sum(_reference(name) for name in pending[: last + 1])
        if step_started is not None:
            left -= time.monotonic() - step_started
        return max(left, 1.0)

    def want(self, names) -> None:
        """Compile ``names`` before the other entry points still to run (a request waits for them)."""
        with self._lock:
            first = [n for n in self._pending if n in names and n != self._running]
            if first:
                rest = [n for n in self._pending if n not in first]
                at = 1 if self._running is not None else 0
                self._pending = rest[:at] + first + rest[at:]

    def next_step(self) -> str | None:
        """For the warm-up thread: the next entry point to compile (None when all are)."""
        with self._lock:
            candidates = [n for n in self._pending if n != self._running]
            self._running = candidates[0] if candidates else None
            self.step_started = time.monotonic() if candidates else None
            return self._running

    def step_done(self, name: str, seconds: float) -> None:
        with self._lock:
            self._pending.remove(name)
            self._running = None
            self.seconds[name] = seconds
            ready, self._waiters = _split(self._waiters, set(self._pending))
        for _, callback in ready:
            callback()

    def finish(self) -> None:
        """Whatever happened, no request may wait for ever: every waiter is told."""
        with self._lock:
            self.done, waiters, self._waiters = True, self._waiters, []
            self._pending.clear()
            self._running = None
        for _, callback in waiters:
            callback()

    def when_ready(self, names, callback) -> object:
        """``callback()`` once ``names`` are compiled: now if they are, else from the warm-up's
        thread; returns a handle for :meth:`forget`."""
        wanted = frozenset(names)
        with self._lock:
            if not self.done and wanted & set(self._pending):
                handle = (wanted, callback)
                self._waiters.append(handle)
                return handle
        callback()
        return None

    def forget(self, handle) -> None:
        with self._lock:
            if handle in self._waiters:
                self._waiters.remove(handle)

    async def wait(self, names, timeout: float) -> bool:
        """Wait (without holding the event loop) until ``names`` are compiled or ``timeout``
        seconds pass; whether they are. Called on the event loop only."""
        if self.ready(names):
            return True
        loop = asyncio.get_running_loop()
        opened = loop.create_future()
        handle = self.when_ready(names, _setter(loop, opened))
        try:
            await asyncio.wait_for(asyncio.shield(opened), timeout)
        except (asyncio.TimeoutError, TimeoutError):
            self.forget(handle)
        return self.ready(names)


def _reference(name: str) -> float:
    point = BY_NAME.get(name)
    return point.reference_seconds if point is not None else EXTRA_STEP_SECONDS


EXTRA_STEP_SECONDS = 2.0


def _split(waiters: list, pending: set) -> tuple[list, list]:
    ready = [w for w in waiters if not w[0] & pending]
    return ready, [w for w in waiters if w[0] & pending]


def _setter(loop: asyncio.AbstractEventLoop, future: asyncio.Future):
    """A callback for the warm-up's thread that resolves ``future`` on its event loop."""
    def open_gate() -> None:
        try:
            loop.call_soon_threadsafe(_resolve, future)
        except RuntimeError:  # the loop has closed: the server stopped during the warm-up
            pass

    return open_gate


def _resolve(future: asyncio.Future) -> None:
    if not future.done():
        future.set_result(None)


# --- waiting ---------------------------------------------------------------------------------------

async def after_warm_up(warming: Warming, names, timeout: float) -> None:
    """Return once ``names`` are compiled; raise 503 ``warming`` if that is not within ``timeout`` s."""
    if warming.ready(names):
        return
    warming.want(names)
    # Refused at once only when the machine's pace is known (a step has finished) and says the
    # wait would outlast the deadline: before that the estimate assumes an empty kernel cache,
    # while a restart with a warm one is ready in about a second.
    if (warming.seconds and warming.estimate(names) > timeout) or not await warming.wait(names, timeout):
        raise still_warming(warming, names)


def still_warming(warming: Warming, names) -> ApiError:
    seconds = max(1, math.ceil(warming.estimate(names)))
    pending = [name for name in warming.pending if name in names]
    waiting = ", ".join(pending) or "the last step"
    return ApiError(503, "warming", f"the server is still compiling what this request needs ({waiting}); "
                                    f"send it again in about {seconds} s (GET /readyz lists what is still warming)",
                    headers={"Retry-After": str(seconds)})


# --- running the warm-up -----------------------------------------------------------------------------

_WARM_UP_LOCK = threading.Lock()


def compile_plain(solver) -> None:
    """The plain lookup's kernels for one model, before it serves (raises what the solver raises:
    a model that cannot answer its test target is not served)."""
    compile_entry_point(solver, PLAIN)


def run(registry) -> None:
    """Compile every background entry point for every model of ``registry`` now (once; later
    calls return at once), in the order :meth:`Warming.next_step` gives."""
    warming = registry.warming
    with _WARM_UP_LOCK:
        if warming.started or warming.done:
            return
        warming.started = True
    started = time.perf_counter()
    try:
        while (name := warming.next_step()) is not None:
            step_started = time.perf_counter()
            extra = warming.extra_step(name)
            if extra is not None:
                _run_extra(name, extra)
            for entry in list(registry.entries.values()) if extra is None else ():
                _warm_step(entry, name)
            seconds = time.perf_counter() - step_started
            # Logged first: a request it lets through may be answered before the next line.
            log.info("warm-up: %s ready in %.1f s%s", name, seconds, _still([n for n in warming.pending if n != name]))
            warming.step_done(name, seconds)
    finally:
        warming.finish()
    if registry.entries:
        steps = ", ".join(f"{name} {seconds:.1f} s" for name, seconds in warming.seconds.items())
        log.info("warm-up done: every entry point of %d model(s) ready in %.1f s (%s)",
                 len(registry.entries), time.perf_counter() - started, steps)


def start_in_background(registry) -> threading.Thread | None:
    """:func:`run` on a daemon thread at a lower priority, so the service answers meanwhile;
    None when there is nothing to warm."""
    if registry.warming.done or registry.warming.started:
        return None
    thread = threading.Thread(target=_run_lowered, args=(registry,), name="iik-warm-up", daemon=True)
    thread.start()
    return thread


def _run_lowered(registry) -> None:
    try:  # on Linux a thread has its own nice value, set through its thread id
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), WARM_UP_NICE)
    except (AttributeError, OSError):
        pass
    run(registry)


def _warm_step(entry, name: str) -> None:
    """One entry point for one model; a failure is logged and the warm-up goes on (the model's
    plain solves were checked at load; a request of this kind would meet the same error)."""
    try:
        compile_entry_point(entry.solver, name)
    except (ValueError, ArithmeticError) as err:
        log.warning("warm-up: model %s does not answer its %s test target (%s)", entry.id, name, err)
    except Exception:  # a bug: logged with its traceback, the other steps still run
        log.exception("warm-up: model %s failed its %s step", entry.id, name)


def _run_extra(name: str, run) -> None:
    try:
        run()
    except Exception:  # a bug: logged, the warm-up still ends
        log.exception("warm-up: the %s step failed", name)


def _still(pending: list[str]) -> str:
    return f"; still warming {', '.join(pending)}" if pending else ""
