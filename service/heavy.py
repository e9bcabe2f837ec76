"""Heavy HTTP requests in processes of their own, so that they cannot stall the event loop.

The kernels release the interpreter, but reading a 1 MB body (one ``orjson.loads`` of 10 to
30 ms), validating 20,000 targets and encoding 20,000 answers are Python and C calls that hold
it: on threads they made every frame-rate client of the process wait. So heavy requests are
read, validated, computed and encoded in **heavy-work processes**, and their answers come back
as bytes ready to send; the event loop only moves bytes. What stays in the loop: the light
lane, every light request and the WebSocket stream (its heavy messages go to threads, as
before, see service/work.py).

*Heavy* is a body over :data:`~.deps.OFFLOAD_BYTES` (64 KB), read whole by the server and sent
unread to a process, or a request whose work is over :data:`~.compute.INLINE_WORK`. The process
answers exactly what the route would: the same validation, the same budget, the same compute
function and bytes, every error the route's own (it comes back as that :class:`ApiError`).

**Processes.** :class:`HeavyPool` forks, right after the models are loaded and before any
thread starts, one *zygote*: a single-threaded copy of the server process holding the loaded
models (shared copy-on-write with the server). Once the server's warm-up is over the zygote
loads the kernels the warm-up compiled (from numba's cache) and forks the ``heavy_workers``
workers (``IIK_HEAVY_WORKERS``, default 1): each shares the models and kernels with it, runs
at nice 10 (the event loop gets the cores first) and computes one request at a time. A worker
that dies is replaced; one whose private memory (pages of its own, not shared with the zygote)
is over ``IIK_HEAVY_WORKER_MAX_MIB`` after a request is retired and replaced, so its memory
stays bounded. The workers and the zygote die with the server (Linux's parent-death signal),
and ignore Ctrl-C (the server drains first, then they go with it). Until the workers are up,
and where a system has no ``fork``, heavy work runs on the threads as it always did.

**Stopping work.** A request's deadline is passed to its worker (the monotonic clock is the
system's); its cancel flag is a byte of a memory map shared with every worker, set when the
client disconnects or the server's shutdown grace runs out: the worker checks both between
chunks of a batch, as the threads do.

**Models that change.** The workers hold the models the server had loaded when it forked
them. :meth:`HeavyPool.serves` sends a request to them only for a model whose registry entry is
that very object: a model the registry has replaced or added since runs on the server's
threads, so an answer never comes from a model the registry no longer serves.
"""
from __future__ import annotations

import asyncio
import logging
import mmap
import os
import pickle
import signal
import socket
import struct
import sys
import threading
import time

from .errors import ApiError
from .work import ClientGone, deadline_exceeded

log = logging.getLogger("iik.service")

STEP = "heavy-work processes"  # the warm-up's step that starts them, as /readyz lists it
START_TIMEOUT = 300.0  # seconds the warm-up waits for them (the kernels load from the cache in one or two)
MAX_SLOTS = 256  # cancel flags in the shared map: live workers at once, replacements included
_FRAME = struct.Struct("!II")  # a message: the lengths of its pickled head and of its raw body
_PR_SET_PDEATHSIG = 1


# --- messages --------------------------------------------------------------------------------------

def send(sock: socket.socket, head: dict, body: bytes = b"", fds: list[int] | None = None) -> None:
    """One message over a blocking socket (with ``fds`` passed alongside)."""
    data = pickle.dumps(head, protocol=pickle.HIGHEST_PROTOCOL)
    prefix = _FRAME.pack(len(data), len(body)) + data
    if fds:
        socket.send_fds(sock, [prefix], fds)
    else:
        sock.sendall(prefix)
    if body:
        sock.sendall(body)


def receive(sock: socket.socket, with_fds: bool = False):
    """One message from a blocking socket: ``(head, body)`` (and the fds passed with it), or None at EOF."""
    fds: list[int] = []
    if with_fds:
        first, fds, _, _ = socket.recv_fds(sock, _FRAME.size, 4)
        if not first:
            return None
        first += _exactly(sock, _FRAME.size - len(first))
    else:
        first = _exactly(sock, _FRAME.size)
    if first is None or len(first) < _FRAME.size:
        return None
    head_size, body_size = _FRAME.unpack(first)
    head = pickle.loads(_exactly(sock, head_size))
    body = _exactly(sock, body_size) if body_size else b""
    return (head, body, fds) if with_fds else (head, body)


def _exactly(sock: socket.socket, size: int) -> bytes | None:
    buffer = bytearray(size)
    view, got = memoryview(buffer), 0
    while got < size:
        n = sock.recv_into(view[got:])
        if n == 0:
            return None
        got += n
    return bytes(buffer)


async def _send_async(loop, sock: socket.socket, head: dict, body: bytes) -> None:
    data = pickle.dumps(head, protocol=pickle.HIGHEST_PROTOCOL)
    await loop.sock_sendall(sock, _FRAME.pack(len(data), len(body)) + data)
    if body:
        await loop.sock_sendall(sock, body)


async def _receive_async(loop, sock: socket.socket) -> tuple[dict, bytes]:
    head_size, body_size = _FRAME.unpack(await _exactly_async(loop, sock, _FRAME.size))
    head = pickle.loads(await _exactly_async(loop, sock, head_size))
    return head, (await _exactly_async(loop, sock, body_size) if body_size else b"")


async def _exactly_async(loop, sock: socket.socket, size: int) -> bytes:
    buffer = bytearray(size)
    view, got = memoryview(buffer), 0
    while got < size:
        n = await loop.sock_recv_into(sock, view[got:])
        if n == 0:
            raise WorkerLost()
        got += n
    return bytes(buffer)


class WorkerLost(Exception):
    """A worker's connection ended: the process exited (killed, crashed or retired)."""


class NoWorker(Exception):
    """No worker took the job (none left alive, or the one chosen had died while idle): the job
    was never started, and the caller runs it on the server's threads instead."""


def _still_alive(sock: socket.socket) -> bool:
    """Whether an idle worker's connection is open: an idle worker never writes, so anything
    readable (its end of the connection, at its death) means it is gone."""
    try:
        sock.recv(1, socket.MSG_PEEK)  # b"" at its end; bytes would break the protocol: gone either way
    except (BlockingIOError, InterruptedError):
        return True
    except OSError:
        pass
    return False


# --- the server's side -----------------------------------------------------------------------------

class _Worker:
    __slots__ = ("slot", "pid", "sock")

    def __init__(self, slot: int, pid: int, sock: socket.socket) -> None:
        self.slot, self.pid, self.sock = slot, pid, sock


class HeavyPool:
    """The server process's handle on its heavy-work processes (see the module's notes).

    Built by :meth:`start` in the server process before any thread runs; :meth:`run` is called on
    the event loop; :meth:`start_workers` from any thread.
    """

    def __init__(self, registry, settings, size: int) -> None:
        self.size = size
        self.settings = settings
        self.models_dir = registry.models_dir
        self.flags = mmap.mmap(-1, MAX_SLOTS)  # shared with every process forked from here on
        self._lock = threading.Lock()
        self._control: socket.socket | None = None
        self._served: dict[str, object] = dict(registry.entries)  # id -> the entry the workers hold
        self._free_slots = list(range(MAX_SLOTS))
        self._live: dict[int, _Worker] = {}
        self._arrived: list[_Worker] = []
        self._loop: asyncio.AbstractEventLoop | None = None
        self._idle: asyncio.Queue | None = None
        self._started = False
        self._closed = False
        self._up = threading.Event()  # set once the first workers are up, or the zygote has gone
        self.zygote_pid = 0

    @classmethod
    def start(cls, registry, settings) -> "HeavyPool | None":
        """Fork the zygote (see the module's notes); None when heavy workers are off or this
        system cannot fork."""
        size = settings.heavy_workers
        if size < 1 or not hasattr(os, "fork") or not sys.platform.startswith("linux"):
            return None
        pool = cls(registry, settings, size)
        ours, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_STREAM)
        pid = os.fork()
        if pid == 0:  # the zygote: never returns
            ours.close()
            from .heavy_process import zygote

            zygote(theirs, registry, settings, pool.flags)
        theirs.close()
        pool._control, pool.zygote_pid = ours, pid
        threading.Thread(target=pool._read_control, name="iik-heavy", daemon=True).start()
        return pool

    # --- from any thread ------------------------------------------------------------------------

    def start_workers(self, timeout: float = START_TIMEOUT) -> None:
        """Once the server's kernels are compiled: the zygote loads them and forks the workers;
        returns when they are up (or the zygote is gone, or ``timeout`` s have passed). The
        server's warm-up runs it as its last step (see :func:`install`)."""
        with self._lock:
            if self._started or self._closed:
                return
            self._started = True
        self._command({"do": "warm"})
        self._spawn(self.size)
        self._up.wait(timeout)

    def close(self) -> None:
        """Stop the zygote and the workers (they also die with this process)."""
        with self._lock:
            self._closed, control = True, self._control
        if control is not None:
            try:
                control.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass

    # --- on the event loop -------------------------------------------------------------------

    def serves(self, entry) -> bool:
        """Whether a heavy request for ``entry`` goes to a worker: workers are up and hold this
        very entry's model (not one the registry has replaced since)."""
        return bool(self._live) and self._served.get(entry.id) is entry

    async def run(self, head: dict, body: bytes, deadline: float, disconnect=None) -> tuple[dict, bytes]:
        """One job on an idle worker: its answer's head and body. Raises 503 ``deadline_exceeded``
        when no worker is free before ``deadline``; ``disconnect`` (an awaitable) cancels the job
        when it completes first (ClientGone), and :class:`NoWorker` when no live worker took the
        job (it was not started)."""
        idle = self._idle_queue()
        while True:
            worker = await self._idle_worker(idle, deadline)
            if worker is None:
                continue
            if _still_alive(worker.sock):
                break
            self._lost(worker, "while idle")
            if not self._live:
                raise NoWorker()
        self.flags[worker.slot] = 0
        job = asyncio.ensure_future(self._exchange(worker, {**head, "deadline": deadline}, body))
        watch = asyncio.ensure_future(disconnect) if disconnect is not None else None
        try:
            if watch is None:
                return await asyncio.shield(job)
            done, _ = await asyncio.wait((job, watch), return_when=asyncio.FIRST_COMPLETED)
            if job in done:
                return job.result()
            self.flags[worker.slot] = 1  # the worker stops at its next check; its answer is read and dropped
            raise ClientGone()
        except asyncio.CancelledError:
            self.flags[worker.slot] = 1
            raise
        finally:
            if watch is not None:
                watch.cancel()

    def _idle_queue(self) -> asyncio.Queue:
        if self._idle is None:
            self._loop = asyncio.get_running_loop()
            self._idle = asyncio.Queue()
        with self._lock:
            arrived, self._arrived = self._arrived, []
        for worker in arrived:
            self._idle.put_nowait(worker)
        return self._idle

    async def _idle_worker(self, idle: asyncio.Queue, deadline: float) -> _Worker | None:
        left = deadline - time.monotonic()
        if left <= 0:
            raise deadline_exceeded(self.settings.request_timeout)
        try:
            worker = await asyncio.wait_for(idle.get(), left)
        except (asyncio.TimeoutError, TimeoutError):
            raise deadline_exceeded(self.settings.request_timeout) from None
        if worker.slot not in self._live or self._live[worker.slot] is not worker:
            return None  # retired or replaced while it waited in the queue
        return worker

    async def _exchange(self, worker: _Worker, head: dict, body: bytes) -> tuple[dict, bytes]:
        loop = asyncio.get_running_loop()
        try:
            await _send_async(loop, worker.sock, head, body)
        except OSError:  # it died before it could read the job: the job is still to be done
            self._lost(worker, "while idle")
            raise NoWorker() from None
        try:
            reply, answer = await _receive_async(loop, worker.sock)
        except (WorkerLost, OSError):
            self._lost(worker, "while computing a request")
            raise ApiError(500, "internal_error", "the process computing this request stopped; "
                                                  "the error has been logged") from None
        if reply.get("retire"):
            log.info("heavy work: worker %d (pid %d) retired after a request: %d MiB of its own memory, over the "
                     "%d MiB bound; a new one replaces it", worker.slot, worker.pid, reply["retire"],
                     self.settings.heavy_worker_max_mib)
            self._forget(worker)
            self._spawn(1)
        else:
            self._idle.put_nowait(worker)
        return reply, answer

    # --- the workers' comings and goings ----------------------------------------------------------

    def _spawn(self, count: int) -> None:
        for _ in range(count):
            with self._lock:
                if not self._free_slots or self._closed:
                    return
                slot = self._free_slots.pop(0)
            self._command({"do": "spawn", "slot": slot})

    def _stop(self, worker: _Worker) -> None:
        self._forget(worker)
        try:
            worker.sock.close()  # the worker reads the end of its connection and exits
        except OSError:
            pass

    def _forget(self, worker: _Worker) -> None:
        with self._lock:
            if self._live.get(worker.slot) is worker:
                del self._live[worker.slot]
                self._free_slots.append(worker.slot)

    def _lost(self, worker: _Worker, when: str) -> None:
        status = _exit_status(worker.pid)
        log.warning("heavy work: worker %d (pid %d) stopped %s%s; a new one replaces it",
                    worker.slot, worker.pid, when, f" ({status})" if status else "")
        self._stop(worker)
        self._spawn(1)

    def _command(self, head: dict) -> None:
        with self._lock:
            control = self._control
            if control is None or self._closed:
                return
            try:
                send(control, head)
            except OSError:
                pass  # the zygote is gone: the server goes on with its threads

    def _read_control(self) -> None:
        """The zygote's messages: a worker forked (its connection passed along), models loaded."""
        while True:
            try:
                message = receive(self._control, with_fds=True)
            except (OSError, EOFError, pickle.UnpicklingError):
                message = None
            if message is None:
                if not self._closed:
                    log.warning("heavy work: the worker processes' parent has stopped; heavy requests run on the "
                                "server's threads from now on")
                with self._lock:
                    self._live.clear()
                self._up.set()
                return
            head, _, fds = message
            if head["what"] == "worker" and fds:
                self._arrive(head, fds[0])
            elif head["what"] == "warm":
                log.info("heavy work: kernels loaded in the worker processes' parent in %.1f s", head["seconds"])

    def _arrive(self, head: dict, fd: int) -> None:
        sock = socket.socket(fileno=fd)
        sock.setblocking(False)
        worker = _Worker(head["slot"], head["pid"], sock)
        with self._lock:
            stale = self._closed
            if not stale:
                self._live[worker.slot] = worker
                self._arrived.append(worker)
        if stale:
            sock.close()
            with self._lock:
                self._free_slots.append(worker.slot)
            return
        loop = self._loop
        if loop is not None:
            loop.call_soon_threadsafe(self._idle_queue)
        if len(self._live) == self.size:
            self._up.set()
            log.info("heavy work: %d worker process(es) ready (pids %s)", self.size,
                     ", ".join(str(w.pid) for w in self._live.values()))

def install(app, registry, settings) -> "HeavyPool | None":
    """For a server process: the heavy-work processes (None when off or where there is no fork),
    started by the warm-up's last step, which ``/readyz`` lists until they are up."""
    pool = HeavyPool.start(registry, settings)
    if pool is not None:
        if registry.warming.done:  # nothing to warm (no model): nothing to compute either
            pool.close()
            return None
        registry.warming.add_step(STEP, pool.start_workers)
    return pool


def _exit_status(pid: int) -> str:
    """How a worker ended, when the kernel still tells (it is the zygote's child, not ours)."""
    try:
        state = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()[0]
    except OSError:
        return "exited"
    return "a zombie: it exited" if state == "Z" else ""


def die_with(parent_signal: int = signal.SIGKILL) -> None:
    """In a forked process: ``parent_signal`` when the parent dies (Linux)."""
    try:
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, parent_signal, 0, 0, 0)
    except (OSError, AttributeError):
        pass
