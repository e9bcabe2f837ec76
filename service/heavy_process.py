"""The heavy-work processes themselves: the zygote and its workers (see service/heavy.py).

Both are forked copies of the server process and run no event loop and no thread: the zygote
reads commands from the server (load the kernels, fork a worker) and a worker reads jobs, one
at a time, and answers each with the bytes the route would send. Neither ever returns to the code that forked it: each ends with ``os._exit``, so
nothing of the server (its atexit handlers, its buffered streams) runs twice.
"""
from __future__ import annotations

import gc
import logging
import os
import signal
import socket
import sys
import time

from . import compute
from .bodies import check_batch_size, decode, validate
from .errors import ApiError
from .heavy import die_with, receive, send
from .schemas import BatchRequest, CandidatesRequest, RefineRequest, SolveRequest
from .work import HEAVY_NICE, ClientGone, deadline_exceeded, too_much_work

log = logging.getLogger("iik.service")

ROUTES = {
    "solve": (SolveRequest, compute.solve),
    "solve/batch": (BatchRequest, compute.solve_batch),
    "candidates": (CandidatesRequest, compute.candidates),
    "refine": (RefineRequest, compute.refine),
}


def zygote(control: socket.socket, registry, settings, flags) -> None:
    """The zygote's life: commands from the server until it goes."""
    try:
        gc.freeze()  # what the server held stays uncollected here: no finalizer of its objects runs twice
        _become_quiet_child(keep=(control.fileno(),))
        die_with(signal.SIGKILL)
        os.setpriority(os.PRIO_PROCESS, 0, HEAVY_NICE)
        signal.signal(signal.SIGCHLD, signal.SIG_IGN)  # its workers are reaped by the kernel
        while True:
            message = receive(control)
            if message is None:
                break
            head, _ = message
            if head["do"] == "warm":
                send(control, {"what": "warm", "seconds": _warm(registry)})
            elif head["do"] == "spawn":
                _fork_worker(control, head, registry, settings, flags)
    except BaseException:  # noqa: BLE001 - whatever happens, never run the server's code on
        log.exception("heavy work: the worker processes' parent failed")
    os._exit(0)


def _warm(registry) -> float:
    """The kernels the server's warm-up compiled, loaded here from numba's cache (each worker
    forked after this has them)."""
    from .warmup import run

    started = time.perf_counter()
    logging.getLogger("iik.service").disabled = True  # the server logged its own warm-up
    try:
        run(registry)
    finally:
        logging.getLogger("iik.service").disabled = False
    return time.perf_counter() - started


def _fork_worker(control: socket.socket, head: dict, registry, settings, flags) -> None:
    ours, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_STREAM)
    pid = os.fork()
    if pid == 0:
        try:
            control.close()
            theirs.close()
            signal.signal(signal.SIGCHLD, signal.SIG_DFL)
            worker(ours, head["slot"], registry, settings, flags)
        finally:
            os._exit(0)
    ours.close()
    send(control, {"what": "worker", "slot": head["slot"], "pid": pid},
         fds=[theirs.fileno()])
    theirs.close()


# --- a worker ------------------------------------------------------------------------------------

class WorkerTicket:
    """A job's right to go on computing, as :class:`~.work.Ticket` is on a thread: its deadline,
    and its cancel flag in the map shared with the server."""

    __slots__ = ("deadline", "timeout", "flags", "slot")

    def __init__(self, deadline: float, timeout: float, flags, slot: int) -> None:
        self.deadline, self.timeout, self.flags, self.slot = deadline, timeout, flags, slot

    @property
    def cancelled(self) -> bool:
        return self.flags[self.slot] != 0

    def check(self) -> None:
        if self.flags[self.slot]:
            raise ClientGone()
        if time.monotonic() > self.deadline:
            raise deadline_exceeded(self.timeout)


def worker(sock: socket.socket, slot: int, registry, settings, flags) -> None:
    """A worker's life: jobs until the server closes its connection, or its memory bound."""
    die_with(signal.SIGKILL)
    bound = settings.heavy_worker_max_mib
    while True:
        try:
            message = receive(sock)
        except OSError:
            message = None
        if message is None:
            return
        head, body = message
        ticket = WorkerTicket(head["deadline"], settings.request_timeout, flags, slot)
        reply, answer = http_job(head, body, registry, settings, ticket)
        own = private_mib()
        if own > bound:
            reply["retire"] = own
        send(sock, reply, answer)
        if own > bound:
            return


def http_job(head: dict, body: bytes, registry, settings, ticket: WorkerTicket) -> tuple[dict, bytes]:
    """What the route answers the request: its status, compute seconds and bytes, or its error."""
    entry = registry.get(head["model"])
    if entry is None:  # the server checked it holds this model: only a bug gets here
        return _failed(ApiError(500, "internal_error", "the service failed to answer; the error has been logged"))
    route = head["route"]
    schema, operation = ROUTES[route]
    try:
        ticket.check()  # it may have waited for a worker past its deadline
        data = decode(body)
        if schema is BatchRequest:
            check_batch_size(data, settings.batch_limit)
        req = validate(schema, data)
        work = compute.work_of(req)
        if work > settings.work_budget:
            raise too_much_work(work, settings.work_budget)
        extra = (ticket, head["form"]) if schema is BatchRequest else ()
        answer, seconds = compute.encoded_timed(operation, entry, req, *extra)
    except ApiError as err:
        return _failed(err)
    except ClientGone:
        return {"gone": True}, b""
    except Exception:  # a bug: logged here (with the model), answered as the route would
        log.exception("internal error answering %s for model %s in a heavy-work process", route, entry.id)
        return _failed(ApiError(500, "internal_error", "the service failed to answer; the error has been logged"))
    return {"status": 200, "seconds": seconds}, answer


def _failed(err: ApiError) -> tuple[dict, bytes]:
    return {"status": err.status, "error": [err.code, err.message, err.fields, err.headers]}, b""


def private_mib() -> int:
    """This process's memory of its own (pages not shared with the zygote), in MiB (Linux)."""
    try:
        with open("/proc/self/smaps_rollup") as smaps:
            kib = sum(int(line.split()[1]) for line in smaps if line.startswith(("Private_Clean:", "Private_Dirty:")))
    except (OSError, ValueError, IndexError):
        return 0
    return kib // 1024


def _become_quiet_child(keep: tuple[int, ...]) -> None:
    """In a freshly forked copy of the server: close what it inherited but must not hold (the
    listening socket, client connections, the event loop's descriptors: a copy kept open would
    keep a port bound and a closed connection alive), and ignore Ctrl-C (the server drains
    first, then these go with it)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    keep = sorted(set(keep) | {0, 1, 2})
    start = 0
    for fd in keep:
        if fd > start:
            os.closerange(start, fd)
        start = fd + 1
    os.closerange(start, _fd_limit())
    sys.stdin = None


def _fd_limit() -> int:
    try:
        import resource

        return min(resource.getrlimit(resource.RLIMIT_NOFILE)[0], 1 << 20)
    except (ImportError, ValueError, OSError):
        return 4096
