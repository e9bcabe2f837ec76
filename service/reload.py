"""Live reload in a server process: the models folders watched, SIGHUP, and the admin route.

What reloads: the models (:meth:`.registry.ModelRegistry.reload`: only the files that changed,
each request finishing on the model it started with) and, on SIGHUP and the admin route, the
API keys, read again from the files the settings name (:meth:`.keys.Keys.from_settings`). A
key file that cannot be used leaves the keys as they were, with one error line: a typo in the
file must not open the server, nor lock every client out.

When:

- **watching**: every ``IIK_WATCH_INTERVAL`` seconds (0.5 by default; 0 turns it off) the
  folders are looked at, so a model trained or copied into a served folder serves a second or
  so later. A file that fails to load is reported once it has stayed the same for one more
  look (a file still being copied is not broken);
- **SIGHUP**: models and keys at once. SIGHUP's default action would end the process, and
  every rig's stream with it; here it never does. With ``--workers N`` the supervisor passes
  the signal on to every worker (service/cli.py), and each reloads itself;
- **``POST /v1/admin/reload``** (service/routes/admin.py, and ``iik reload``): as SIGHUP,
  answered with what changed. With ``--workers N`` the worker that answers has reloaded itself
  and asks the supervisor to signal every worker.

One thread per process does the reloading, at a lower priority like the warm-up: loading a
model takes about a tenth of a second, while the event loop goes on answering. The signal
handler only sets a flag: it runs between two bytecodes of the event loop's thread and must
not take a lock that thread may hold; the reload thread looks at the flag every
:data:`FLAG_POLL` seconds.
"""
from __future__ import annotations

import logging
import os
import signal
import threading
import time

from .keys import KeyFileError, Keys
from .process import MASTER_PID_VARIABLE
from .registry import ModelChanges, ModelRegistry

log = logging.getLogger("iik.service")

FLAG_POLL = 0.1  # seconds between two looks at the SIGHUP flag
RELOAD_NICE = 10  # as the warm-up and the heavy-work threads: the event loop gets the cores first

# A SIGHUP that came before the process's Reloader was ready (while the models load): done then.
_early: list[str] = []


def catch_sighup() -> None:
    """From now on SIGHUP is remembered, not fatal (call as early as possible in a server process,
    on its main thread): the Reloader started later reloads for it."""
    if hasattr(signal, "SIGHUP"):
        signal.signal(signal.SIGHUP, lambda signum, frame: _early.append("SIGHUP"))


class Reloader:
    """Reloads ``registry`` (and the API keys ``edge`` checks, from ``settings``) on a thread of its own."""

    def __init__(self, registry: ModelRegistry, settings, edge=None) -> None:
        self.registry = registry
        self.settings = settings
        self.edge = edge
        self.interval = float(getattr(settings, "watch_interval", 0.0) or 0.0)
        self._asked: str | None = None
        self._stop = threading.Event()
        self._explicit = threading.Lock()  # one reload of models and keys at a time
        self.thread: threading.Thread | None = None

    def start(self) -> "Reloader":
        """The reload thread started, SIGHUP handled (on the main thread only: elsewhere it
        stays as it was)."""
        if threading.current_thread() is threading.main_thread() and hasattr(signal, "SIGHUP"):
            signal.signal(signal.SIGHUP, lambda signum, frame: self.ask("SIGHUP"))
        if _early:
            _early.clear()
            self.ask("SIGHUP")
        self.thread = threading.Thread(target=self._run, name="iik-reload", daemon=True)
        self.thread.start()
        return self

    def ask(self, why: str) -> None:
        """Reload models and keys soon, on the reload thread (safe from a signal handler)."""
        self._asked = why

    def stop(self) -> None:
        self._stop.set()

    def reload_all(self, why: str) -> tuple[ModelChanges, str]:
        """Models and keys now, on the calling thread: what changed, and what became of the keys."""
        with self._explicit:
            changes = self.registry.reload(why)
            return changes, self._reload_keys()

    def tell_other_workers(self) -> bool:
        """With ``--workers N``: ask the supervisor to pass SIGHUP to every worker; whether there is one."""
        master = os.environ.get(MASTER_PID_VARIABLE)
        if not master or not hasattr(signal, "SIGHUP") or str(os.getppid()) != master:
            return False
        try:
            os.kill(int(master), signal.SIGHUP)
        except (OSError, ValueError):
            return False
        return True

    def _run(self) -> None:
        try:  # on Linux a thread has its own nice value, set through its thread id
            os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), RELOAD_NICE)
        except (AttributeError, OSError):
            pass
        next_look = time.monotonic() + self.interval
        while not self._stop.wait(FLAG_POLL):
            why, self._asked = self._asked, None
            try:
                if why is not None:
                    self.reload_all(why)
                elif self.interval and time.monotonic() >= next_look:
                    self.registry.reload("the models folders changed", patient=True)
                else:
                    continue
            except Exception:  # a bug: logged with its traceback; the thread goes on watching
                log.exception("reloading the models failed")
            next_look = time.monotonic() + self.interval

    def _reload_keys(self) -> str:
        """The keys read again: ``reloaded``, ``off`` (no key file set) or why they were not."""
        settings = self.settings
        if self.edge is None or (settings.api_keys_file is None and settings.metrics_keys_file is None):
            return "off"
        try:
            keys = Keys.from_settings(settings)
        except KeyFileError as err:
            log.error("API keys not reloaded: %s; the keys read before are still the ones checked", err)
            return f"not reloaded: {err}"
        old = self.edge.keys
        if old is not None and keys is not None and hasattr(old, "failures"):
            keys.failures = old.failures  # an address being slowed down stays so
        self.edge.keys = keys
        counts = [f"{len(found)} {what} key(s)" for what, found in (("API", keys.api), ("metrics", keys.metrics))
                  if found is not None]
        log.info("API keys reloaded: %s", ", ".join(counts))
        return "reloaded"


def start(app, registry: ModelRegistry, settings, edge=None) -> Reloader:
    """The process's Reloader, started, kept as ``app.state.reloader`` (for the admin route)."""
    reloader = Reloader(registry, settings, edge).start()
    app.state.reloader = reloader
    return reloader
