"""Process hygiene: a lean master, workers die with it, SIGTERM is a clean exit.

``iik`` starts as one interpreter that has imported numpy, numba and scipy (``iik_core.cli``
needs them for its own commands): about 120 MB before any model is loaded. The master of
``iik serve --workers N`` needs none of it: it only watches its workers, which are fresh
interpreters that load the models themselves. So once the master has checked its settings and
bound the socket, :func:`become_lean_master` replaces its interpreter with a new one
(``exec``: same process id, same open socket, same environment) that imports only the web
server's supervisor; it stays at about 40 MB.

With ``--workers N`` the master process spawns the workers; if the master is killed outright
(``kill -9``, the OOM killer) nothing would stop them, and they would go on holding the port,
so that a restart fails with "port in use". Linux's parent-death signal asks the kernel to
send each worker SIGTERM when its master goes, which uvicorn answers with a graceful exit.

A process that stops while the start-up's background warm-up is still compiling must not run
the interpreter's finalization: the compiler (LLVM, running without the GIL) would go on in
its thread while the interpreter and the C library's exit handlers tear down what it uses, and
the process would die of SIGSEGV after a clean shutdown (seen once in three such stops).
:func:`exit_now` and :func:`skip_finalization_while` end such a process with ``_exit``, after
flushing the log.

uvicorn re-raises the signal that stopped it once it has shut down gracefully, so a single
process stopped by SIGTERM would die *by* it (status 143) after a clean shutdown; an
orchestrator reads that as a crash. :func:`exit_cleanly_on_sigterm` makes that re-raised
signal a no-op, and the command returns 0.
"""
from __future__ import annotations

import atexit
import ctypes
import logging
import os
import signal
import sys

MASTER_PID_VARIABLE = "IIK_MASTER_PID"  # set by `iik serve --workers N` for its workers
LISTEN_FD_VARIABLE = "IIK_LISTEN_FD"  # the bound socket's descriptor, across the master's exec
_PR_SET_PDEATHSIG = 1


def become_lean_master(sock, module: str) -> None:
    """Replace this interpreter with ``python -P -m module``, keeping ``sock`` open for it.

    Returns only when that cannot be done (no exec on this platform, no known interpreter, or
    the exec failed): the caller then goes on in this interpreter, as before. ``-P`` keeps the
    working directory off ``sys.path``, so a ``service`` folder where the user stands is not
    imported instead of this package.
    """
    if os.name != "posix" or not sys.executable:
        return
    os.environ[LISTEN_FD_VARIABLE] = str(sock.fileno())
    for stream in (sys.stdout, sys.stderr):
        if stream is not None:
            stream.flush()
    try:
        os.execv(sys.executable, [sys.executable, "-P", "-m", module])
    except OSError:
        del os.environ[LISTEN_FD_VARIABLE]


def inherited_socket():
    """In the interpreter :func:`become_lean_master` started: the listening socket it kept open."""
    import socket

    return socket.socket(fileno=int(os.environ.pop(LISTEN_FD_VARIABLE)))


def mark_master() -> None:
    """Called by the master before it spawns workers: they inherit its pid through the environment."""
    os.environ[MASTER_PID_VARIABLE] = str(os.getpid())


def die_with_parent() -> None:
    """In a worker of ``iik serve``: SIGTERM when the master dies (Linux), or exit now if it has."""
    master = os.environ.get(MASTER_PID_VARIABLE)
    if not master or not sys.platform.startswith("linux"):
        return
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(_PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0)
    except (OSError, AttributeError):
        return
    if str(os.getppid()) != master:  # the master died before the signal was asked for
        os.kill(os.getpid(), signal.SIGTERM)


def exit_cleanly_on_sigterm() -> None:
    """SIGTERM's handler once uvicorn has restored it: nothing, so the process returns 0."""
    signal.signal(signal.SIGTERM, lambda signum, frame: None)


def exit_now(status: int) -> None:
    """End the process at once with ``status``: the log and standard streams flushed, no
    interpreter finalization (see the module's notes)."""
    logging.shutdown()
    for stream in (sys.stdout, sys.stderr):
        try:
            if stream is not None:
                stream.flush()
        except (OSError, ValueError):
            pass
    os._exit(status)


def skip_finalization_while(busy) -> None:
    """At interpreter exit, while ``busy()``: :func:`exit_now` with status 0 instead of finalizing.

    For the worker processes, whose exit uvicorn and multiprocessing drive: once a worker
    serves, it ends by a shutdown, whose status is 0.
    """
    atexit.register(lambda: exit_now(0) if busy() else None)
