"""``iik serve``: run the service with uvicorn (joins ``iik`` through the ``iik.commands`` entry point).

Start-up order, so that every failure is one line before anything is served:
settings (options over ``IIK_*``) → the models directory exists → the API key files, if set, are
read (service/keys.py) → the listening socket is bound
(port in use fails here) → the models are loaded and warmed up for plain solves, logged one
line each → uvicorn serves on the already-bound socket while the other entry points warm up in
the background (see service/registry.py).

With ``--workers N`` the parent loads no model: it checks that the models directory holds model
files, then becomes a lean supervisor (see :func:`service.process.become_lean_master`: a fresh
interpreter without numpy or numba, :func:`supervise`) whose N worker processes share the
socket; each worker loads, logs and warms up the models itself.

Nothing at the top of this module imports ``iik_core``: run as ``python -m service.cli`` it is
that lean supervisor.
"""
from __future__ import annotations

import argparse
import errno
import inspect
import logging
import logging.config
import os
import signal
import socket
import sys

import uvicorn
from uvicorn.server import STARTUP_FAILURE
from uvicorn.supervisors import Multiprocess

from . import process, stack
from .connections import raise_fd_limit
from .keys import KeyFileError, Keys
from .logs import log_config
from .settings import Settings, SettingsError

log = logging.getLogger("iik.service")

APP_FACTORY = "service.app:app_from_env"
MODEL_EXTENSION = ".iikm"  # iik_core.model_file.EXTENSION, which the supervisor does not import


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "serve", help="serve the models over HTTP and WebSocket",
        description="Serve every model under the models directory (REST under /v1, WebSocket /v1/stream, "
                    "OpenAPI at /docs). Settings not given as options come from IIK_* environment variables.",
    )
    p.add_argument("--models-dir", default=None, metavar="DIR",
                   help=f"models folder, or several as DIR{os.pathsep}DIR, the first winning on equal model ids "
                        "(default: $IIK_MODELS_DIR, else ./models, else the shipped models); watched for new, "
                        "replaced and removed model files")
    p.add_argument("--host", default=None, help="interface to listen on (default: $IIK_HOST, else 127.0.0.1)")
    p.add_argument("--port", type=int, default=None, help="TCP port (default: $IIK_PORT, else 8000; 0: any free)")
    p.add_argument("--workers", type=int, default=None, help="server processes (default: $IIK_WORKERS, else 1)")
    p.set_defaults(handler=serve)
    r = subparsers.add_parser(
        "reload", help="tell a running iik serve to reload its models and API keys now",
        description="Ask a running server (every worker of it) to look at its models folders again and to read its "
                    "API key files again, as SIGHUP does, and print what changed. Exits 1 when a model file was "
                    "skipped. The key, if the server needs one, comes from $IIK_API_KEY.",
    )
    r.add_argument("--url", default=None,
                   help="the server (default: http://127.0.0.1:$IIK_PORT, else http://127.0.0.1:8000)")
    r.set_defaults(handler=reload_server)


def serve(args: argparse.Namespace) -> int:
    settings = _settings_of(args)
    _check_folders(settings)
    keys = keys_of(settings)
    logging.config.dictConfig(log_config(settings))
    raise_fd_limit()  # the workers inherit it
    sock = bind(settings.host, settings.port)
    settings = settings.model_copy(update={"port": sock.getsockname()[1]})
    if settings.workers == 1:
        from . import edge, reload
        from .app import create_app  # imported late: `iik --help` need not load the web stack
        from .lane import with_lane
        from .registry import ModelRegistry

        reload.catch_sighup()  # from here on SIGHUP reloads, it never ends the process
        registry = ModelRegistry.load(settings.models_dir, settings.max_model_bytes)
        _log_listening(settings, keys)
        app = create_app(settings, registry, serving=True)
        served = edge.wrap(with_lane(app), keys)
        reload.start(app, registry, settings, served)
        return _run_single(settings, served, sock)
    _log_listening(settings, keys)
    _check_model_files(settings.models_dir)
    # The workers are new interpreters: they rebuild these settings from the environment.
    os.environ.update(settings.to_env())
    process.become_lean_master(sock, __spec__.name)  # returns only where it cannot
    return _run_workers(settings, sock)


def reload_server(args: argparse.Namespace) -> int:
    """``iik reload``: POST /v1/admin/reload, and one line per change (see service/routes/admin.py)."""
    import httpx  # a dependency of the service already (its client)

    url = (args.url or f"http://127.0.0.1:{os.environ.get('IIK_PORT', '').strip() or 8000}").rstrip("/")
    key = os.environ.get("IIK_API_KEY", "").strip()
    headers = {"authorization": f"Bearer {key}"} if key else {}
    try:
        answer = httpx.post(url + "/v1/admin/reload", headers=headers, timeout=300)
    except httpx.HTTPError as err:
        raise _usage_error(f"cannot reach {url}: {err}") from None
    except ValueError as err:  # not a URL httpx can use
        raise _usage_error(f"--url {url[:200]!r}: {err}") from None
    try:
        doc = answer.json()
    except ValueError:
        raise _usage_error(f"{url} answered HTTP {answer.status_code}, not JSON: is it an iik server?") from None
    if answer.status_code != 200:
        error = doc.get("error", {}) if isinstance(doc, dict) else {}
        raise _usage_error(f"{url} refused the reload (HTTP {answer.status_code} {error.get('code', '')}): "
                           f"{error.get('message', answer.text[:200])}")
    models = doc["models"]
    workers = "; every worker told to reload" if doc.get("workers") == "all" else ""
    print(f"{url} reloaded (pid {doc.get('pid')}{workers}): {doc.get('summary')}; API keys {doc.get('keys')}")
    for skipped in models["skipped"]:
        print(f"iik reload: skipped {skipped['path']}: {skipped['reason']}", file=sys.stderr)
    return 1 if models["skipped"] else 0


def supervise() -> int:
    """The lean parent of ``iik serve --workers N`` (``python -m service.cli``, exec'd by :func:`serve`
    once it has checked everything): its settings come from the environment serve() set."""
    try:
        settings = Settings.from_env()
    except SettingsError as err:  # serve() validated them: only a tampered environment gets here
        print(f"iik serve: {err}", file=sys.stderr)
        return 2
    logging.config.dictConfig(log_config(settings))
    return _run_workers(settings, process.inherited_socket())


def _log_listening(settings: Settings, keys: Keys | None = None) -> None:
    log.info("iik serve: listening on http://%s:%d (%d worker%s); OpenAPI at /docs; stack: %s%s",
             _host_text(settings.host), settings.port, settings.workers, "" if settings.workers == 1 else "s",
             stack.choose().describe(), _keys_text(keys))


def _keys_text(keys: Keys | None) -> str:
    if keys is None:
        return "; API keys off"
    parts = []
    if keys.api is not None:
        parts.append(f"{len(keys.api)} API key(s)")
    if keys.metrics is not None:
        parts.append(f"{len(keys.metrics)} metrics key(s)")
    return "; " + ", ".join(parts)


def keys_of(settings: Settings) -> Keys | None:
    """The API keys of ``settings`` (None when off); a bad key file is ``iik``'s one-line error."""
    try:
        return Keys.from_settings(settings)
    except KeyFileError as err:
        raise _usage_error(str(err)) from None


def _check_folders(settings: Settings) -> None:
    """Every models folder exists: a typo would otherwise serve nothing from it, without a word."""
    given = settings.models_dir
    for folder in given:
        if not folder.is_dir():
            which = "models directory" if len(given) == 1 else "models folder"
            raise _usage_error(f"{which} {folder} does not exist (set --models-dir or IIK_MODELS_DIR; several "
                               f"folders are written DIR{os.pathsep}DIR)")


def _check_model_files(models_dirs) -> None:
    """What the parent of several workers checks itself (it loads no model): that the folders
    hold model files. Each worker logs every model it loads or skips."""
    where = os.pathsep.join(str(folder) for folder in models_dirs)
    count = sum(1 for folder in models_dirs for _ in folder.rglob(f"*{MODEL_EXTENSION}"))
    if not count:
        log.warning("no model file (*%s) under %s: the service will list none until model files appear there "
                    "(serve another folder with --models-dir DIR or IIK_MODELS_DIR)", MODEL_EXTENSION, where)
    else:
        log.info("%d model file(s) under %s: each worker loads and warms them up", count, where)


def _settings_of(args: argparse.Namespace) -> Settings:
    try:
        return Settings.from_env(models_dir=args.models_dir, host=args.host, port=args.port, workers=args.workers)
    except SettingsError as err:
        raise _usage_error(str(err)) from None


def _usage_error(message: str) -> Exception:
    """``iik``'s one-line error; imported here, since the supervisor must not import ``iik_core.cli``
    (only :func:`serve`, run by it, raises one)."""
    from iik_core.cli import UsageError

    return UsageError(message)


def bind(host: str, port: int) -> socket.socket:
    """The listening socket, bound now so that a port in use is reported before loading models."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    # proto=IPPROTO_TCP matters: asyncio only sets TCP_NODELAY on accepted sockets whose proto
    # says TCP, and without it Nagle's algorithm adds ~40 ms to every answer.
    sock = socket.socket(family, socket.SOCK_STREAM, socket.IPPROTO_TCP)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((host, port))
    except OSError as err:
        sock.close()
        reason = "the port is in use" if err.errno == errno.EADDRINUSE else (err.strerror or str(err))
        raise _usage_error(f"cannot listen on {_host_text(host)}:{port}: {reason}") from None
    sock.set_inheritable(True)  # the worker processes serve on it too
    return sock


def uvicorn_config(settings: Settings, app) -> uvicorn.Config:
    parts = stack.choose()
    return uvicorn.Config(
        app,
        factory=isinstance(app, str),
        host=settings.host,
        port=settings.port,
        workers=settings.workers,
        log_config=log_config(settings),
        log_level=settings.log_level,
        access_log=settings.access_log,
        # The `websockets` package's implementation, named explicitly (guarded: see
        # service/websocket.py): without the dependency the server should fail at start, not
        # silently serve no WebSocket.
        ws=parts.ws_protocol,
        ws_max_size=settings.ws_hard_limit_bytes,
        # Answers are ~1.5 kB; compressing each one costs more latency than it saves on a LAN.
        ws_per_message_deflate=False,
        lifespan="off",
        server_header=False,
        # X-Forwarded-For is believed only from the proxies named (none by default): from anyone
        # else it would let a client pick the address its limits are counted against.
        proxy_headers=bool(settings.forwarded_allow_ips),
        forwarded_allow_ips=list(settings.forwarded_allow_ips) or None,
        # Connections bounded (see service/connections.py): header and body timeouts, idle
        # connections closed after an answer, at most max_connections open, streams included
        # (the JSON 503 past it is service/edge.py's: uvicorn's limit_concurrency answers plain
        # text, and lets WebSocket upgrades past it).
        http=parts.http,
        loop=parts.loop,
        timeout_keep_alive=settings.idle_timeout,
        limit_concurrency=None,
        timeout_graceful_shutdown=settings.shutdown_timeout,
        # The h11 fallback's own header-block limit (httptools: service/connections.py).
        h11_max_incomplete_event_size=settings.max_header_bytes,
    )


def _run_single(settings: Settings, app, sock: socket.socket) -> int:
    server = uvicorn.Server(uvicorn_config(settings, app))
    process.exit_cleanly_on_sigterm()
    server.run(sockets=[sock])
    status = 0 if server.started else 1
    if not app.state.registry.warming.done:  # stopped during the warm-up: see service/process.py
        process.exit_now(status)
    return status


class Supervisor(Multiprocess):
    """uvicorn's supervisor of the workers, closing its own copy of the listening socket as soon
    as it is told to stop: while it holds it the kernel goes on accepting connections that no
    worker will answer (reset when it exits). The port refuses once the workers, stopping,
    have closed theirs.

    SIGHUP is passed on to every worker, each of which reloads its models and API keys in place
    (service/reload.py): uvicorn's own answer, replacing every worker, would end every stream.
    """

    def handle_hup(self) -> None:
        pids = [process.pid for process in self.processes if process.pid is not None]
        log.info("SIGHUP: asking %d worker(s) to reload their models and API keys", len(pids))
        for pid in pids:
            try:
                os.kill(pid, signal.SIGHUP)
            except OSError:  # a worker that just died: the supervisor starts another, which loads anew
                pass

    def handle_term(self) -> None:
        self._stop_listening()
        super().handle_term()

    def handle_int(self) -> None:
        self._stop_listening()
        super().handle_int()

    def _stop_listening(self) -> None:
        for sock in self.sockets:
            sock.close()


def _run_workers(settings: Settings, sock: socket.socket) -> int:
    if hasattr(signal, "SIGHUP"):  # until the supervisor's own handler is in place, a SIGHUP is nothing
        signal.signal(signal.SIGHUP, signal.SIG_IGN)
    process.mark_master()
    config = uvicorn_config(settings, APP_FACTORY)
    if "target" in inspect.signature(Multiprocess).parameters:  # older uvicorn releases
        supervisor = Supervisor(config, target=uvicorn.Server(config).run, sockets=[sock])
    else:
        supervisor = Supervisor(config, sockets=[sock])
    supervisor.run()
    # A worker that could not start (a key file gone or unreadable, say) ends the supervisor; that
    # must be a failure, or a service manager's Restart=on-failure would leave it down.
    failed = [p for p in getattr(supervisor, "processes", []) if getattr(p, "exitcode", None) == STARTUP_FAILURE]
    return STARTUP_FAILURE if failed else 0


def _host_text(host: str) -> str:
    return f"[{host}]" if ":" in host else host


if __name__ == "__main__":
    sys.exit(supervise())
