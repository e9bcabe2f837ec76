"""Heavy work: the budget, the deadline, its threads, and stopping it when its client has gone.

A request's *work* is estimated before anything is computed (:func:`compute.work_of`: refined
targets × iterations, plain targets, 20 × candidates). Over the ``work_budget`` setting it is
refused with 413 ``too_much_work``; light work (the frame-rate solve) is answered on the event
loop; the rest runs on a small pool of threads (``compute_threads``). The numerical kernels
release the GIL (numba ``nogil``), so while they run the event loop goes on answering the
other connections.

Heavy work carries a :class:`Ticket`: the computation checks it between chunks of targets
and stops when the request's deadline (``request_timeout``) has passed or its client is gone.
"""
from __future__ import annotations

import asyncio
import os
import threading
import time
from concurrent.futures import ThreadPoolExecutor

from . import metrics
from .errors import ApiError


class ClientGone(Exception):
    """The client closed its connection while its work was computed: nobody reads the answer."""


class Ticket:
    """One heavy request's right to go on computing."""

    __slots__ = ("deadline", "timeout", "cancelled")

    def __init__(self, timeout: float) -> None:
        self.timeout = timeout
        self.deadline = time.monotonic() + timeout
        self.cancelled = False

    def cancel(self) -> None:
        self.cancelled = True

    def check(self) -> None:
        """Raise when the work must stop: called between chunks, from the computing thread."""
        if self.cancelled:
            metrics.refused("client_gone")  # counted where the work stops, not where it is noticed
            raise ClientGone()
        if time.monotonic() > self.deadline:
            raise deadline_exceeded(self.timeout)


def deadline_exceeded(timeout: float) -> ApiError:
    return ApiError(503, "deadline_exceeded", f"the request's computation was stopped after the "
                                             f"{timeout:g} s deadline; send less work per request")


def too_much_work(work: int, budget: int, what: str = "the request") -> ApiError:
    return ApiError(413, "too_much_work", f"{what} asks for {work:,} work units (refined targets × iterations, "
                                          f"plain targets, 20 × candidates); the budget is {budget:,}")


# The heavy-work threads' nice value: when the machine is busy, the event loop (frame-rate
# answers) gets the cores first and heavy work what is left.
HEAVY_NICE = 10


def new_pool(threads: int) -> ThreadPoolExecutor:
    return ThreadPoolExecutor(max_workers=threads, thread_name_prefix="iik-work", initializer=_lower_priority)


def _lower_priority() -> None:
    # On Linux a thread has its own nice value, set through its thread id.
    try:
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), HEAVY_NICE)
    except (AttributeError, OSError):
        pass


async def offload(pool: ThreadPoolExecutor, fn, ticket: Ticket, receive=None):
    """``fn(ticket)`` on the pool; with ``receive`` (an HTTP request's ASGI channel) the work is
    stopped as soon as the client disconnects. Cancelling the awaiting task stops it too."""
    future = submit(pool, fn, ticket)
    watch = asyncio.ensure_future(disconnected(receive)) if receive is not None else None
    try:
        if watch is None:
            return await future
        done, _ = await asyncio.wait((future, watch), return_when=asyncio.FIRST_COMPLETED)
        if future in done:
            return future.result()
        ticket.cancel()
        raise ClientGone()
    except asyncio.CancelledError:
        ticket.cancel()  # the server is shutting down, or the connection's task was cancelled
        raise
    finally:
        if watch is not None:
            watch.cancel()


def submit(pool: ThreadPoolExecutor, fn, ticket: Ticket) -> asyncio.Future:
    """``fn(ticket)`` on the pool, as a future of the running loop. The future's exception is
    read even when nobody awaits it any more (a stopped job's ClientGone), so asyncio does not
    log it as never retrieved."""
    future = asyncio.get_running_loop().run_in_executor(pool, fn, ticket)
    future.add_done_callback(_read_outcome)
    return future


def _read_outcome(future: asyncio.Future) -> None:
    if not future.cancelled():
        future.exception()


async def disconnected(receive) -> None:
    """Return when the HTTP client disconnects (``receive``: its request's ASGI channel)."""
    # After the body has been read, the next ASGI message is the disconnect (or nothing).
    while (await receive())["type"] != "http.disconnect":
        pass
