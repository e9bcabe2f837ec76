"""Process hygiene: workers die with their master, SIGTERM is a clean exit.

With ``--workers N`` the master process spawns the workers; if the master is killed outright
(``kill -9``, the OOM killer) nothing would stop them, and they would go on holding the port,
so that a restart fails with "port in use". Linux's parent-death signal asks the kernel to
send each worker SIGTERM when its master goes, which uvicorn answers with a graceful exit.

uvicorn re-raises the signal that stopped it once it has shut down gracefully, so a single
process stopped by SIGTERM would die *by* it (status 143) after a clean shutdown; an
orchestrator reads that as a crash. :func:`exit_cleanly_on_sigterm` makes that re-raised
signal a no-op, and the command returns 0.
"""
from __future__ import annotations

import ctypes
import os
import signal
import sys

MASTER_PID_VARIABLE = "IIK_MASTER_PID"  # set by `iik serve --workers N` for its workers
_PR_SET_PDEATHSIG = 1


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
