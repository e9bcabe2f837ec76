"""The FastAPI application: ``create_app(settings)`` and the factory ``app_from_env`` for workers.

No middleware is installed by default: the body limit is enforced where bodies are read, and
CORS is added only when origins are configured. What the hot path runs is the route itself.
Requests that arrive during the start-up's background warm-up are read and validated as ever,
then wait for it if they need its kernels (service/warmup.py). Outside it all are the
plain-solve lane (service/lane.py) and the edge (service/edge.py: API keys, shutdown).
"""
from __future__ import annotations

import gc
import logging
import sys

from fastapi import FastAPI
from fastapi.exceptions import RequestValidationError
from fastapi.middleware.cors import CORSMiddleware
from fastapi.responses import Response
from pydantic import ValidationError
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.requests import Request

from . import __version__, connections, edge, heavy, metrics, openapi, process, reload, work
from .errors import ApiError, field_path
from .keys import KeyFileError, Keys
from .lane import with_lane
from .registry import ModelRegistry
from .routes import admin, docs, health, home, models, solve, stream, viewer
from .settings import Settings

log = logging.getLogger("iik.service")

DESCRIPTION = """Natural-posture inverse kinematics: the posture a limb takes to reach a target,
learned from motion capture. Every target and position is in the model's limb space (see the
model detail). Errors are JSON: `{"error": {"code", "message", "fields"?}}`.
The WebSocket `/v1/stream` takes `{"id", "op": "solve"|"candidates"|"refine", "model": "S/L", ...}`
or arrays of them."""


def create_app(settings: Settings, registry: ModelRegistry | None = None, serving: bool = False) -> FastAPI:
    """The service for ``settings``; loads the models unless a ``registry`` is given. ``serving``
    (a server process, not an application in a test): heavy requests go to heavy-work processes
    (service/heavy.py), forked here before any thread starts."""
    if registry is None:
        registry = ModelRegistry.load(settings.models_dir, settings.max_model_bytes)
    # FastAPI's own /docs and /redoc load their scripts from a CDN: ours are served offline.
    app = FastAPI(title="iik pose service", version=__version__, description=DESCRIPTION,
                  docs_url=None, redoc_url=None)
    app.state.settings = settings
    app.state.registry = registry
    app.state.pool = work.new_pool(settings.compute_threads)
    connections.configure(settings)
    metrics.serve_models(registry.entries)  # the only model labels counted (service/metrics.py)
    _share_the_interpreter()
    # The compute routes first: routes are matched in order, and they are the hot path.
    for router in (solve.router, stream.router, admin.router, models.router, health.router, viewer.router, docs.router,
                   home.router):
        app.include_router(router)
    _install_error_handlers(app)
    openapi.install(app, registry)
    # The document lists each model's operations: rebuilt when the models change.
    registry.when_models_change(lambda changed, changes: setattr(app, "openapi_schema", None))
    if settings.cors_origins:
        app.add_middleware(
            CORSMiddleware, allow_origins=list(settings.cors_origins), allow_methods=["GET", "POST"],
            allow_headers=["*"], expose_headers=["Server-Timing"],
        )
    _tune_garbage_collector()
    app.state.heavy = heavy.install(app, registry, settings) if serving else None
    if registry.warm_up_in_background():
        process.skip_finalization_while(lambda: not registry.warming.done)
    return app


def _tune_garbage_collector() -> None:
    """Exclude the start-up heap from collection and collect young objects less often.

    The process holds ~150,000 long-lived objects (the web stack, numba, the models); a batch
    answer creates tens of thousands of short-lived dicts and lists, which with the default
    thresholds set off young collections every 700 allocations and, now and then, full ones
    over the whole heap. Measured on a 1,000-target batch: Server-Timing p50 9.2 ms, p90 63 ms
    with the defaults; p50 7 ms, p90 7.5 ms frozen with these thresholds. Frozen objects are
    never scanned (they are never garbage either); the answers' objects are freed by reference
    counting, so a higher young threshold only delays the collection of rare cyclic garbage.
    """
    gc.collect()
    gc.freeze()
    gc.set_threshold(50_000, 20, 10)


def _share_the_interpreter() -> None:
    """Hand the interpreter to the event loop more often than every 5 ms (Python's default).

    Heavy work runs on threads; between its kernels (which release the GIL) it runs Python,
    and a thread that holds the GIL keeps the event loop waiting up to the switch interval.
    At 1 ms a 90 Hz client's frame (11.1 ms) is never held up by more than a millisecond.
    """
    sys.setswitchinterval(0.001)


def app_from_env():
    """Factory for ``uvicorn --factory`` and ``iik serve --workers N``: settings from ``IIK_*``;
    the application behind the plain-solve lane (see service/lane.py).

    Each worker loads, logs and warms up the models itself: the parent of ``iik serve
    --workers N`` loads none (see service/cli.py).
    """
    process.die_with_parent()
    reload.catch_sighup()  # from here on SIGHUP reloads, it never ends the worker
    settings = Settings.from_env()
    try:
        keys = Keys.from_settings(settings)
    except KeyFileError as err:  # the parent read the same file moments ago: changed or removed since
        log.error("%s", err)
        raise SystemExit(3) from None
    registry = ModelRegistry.load(settings.models_dir, settings.max_model_bytes)
    app = create_app(settings, registry, serving=True)
    served = edge.wrap(with_lane(app), keys)
    reload.start(app, registry, settings, served)
    return served


def _install_error_handlers(app: FastAPI) -> None:
    app.add_exception_handler(ApiError, _api_error)
    app.add_exception_handler(work.ClientGone, _client_gone)
    app.add_exception_handler(RequestValidationError, _request_validation_error)
    app.add_exception_handler(StarletteHTTPException, _http_error)
    app.add_exception_handler(Exception, _unexpected_error)


def _json_error(status: int, code: str, message: str, headers: dict | None = None, fields=None) -> Response:
    return Response(ApiError(status, code, message, fields).body(), status_code=status,
                    media_type="application/json", headers=headers)


async def _api_error(request: Request, exc: ApiError) -> Response:
    # A refused body may not have been read: closing lets the client start clean.
    headers = {"Connection": "close"} if exc.status == 413 else None
    if exc.headers:
        headers = {**(headers or {}), **exc.headers}
    _count_failure(request, exc.status, exc.code)
    return _json_error(exc.status, exc.code, exc.message, headers, exc.fields)


def _count_failure(request: Request, status: int, code: str | None = None) -> None:
    if code in ("too_much_work", "deadline_exceeded"):
        metrics.refused(code)
    params = request.scope.get("path_params") or {}
    route = request.scope.get("route")
    if route is not None and "skeleton" in params and getattr(route, "methods", None) == {"POST"}:
        metrics.failed(route.path.rsplit("}/", 1)[-1], f"{params['skeleton']}/{params['limb']}", status)


async def _client_gone(request: Request, exc: work.ClientGone) -> Response:
    # Nobody reads this answer: the client disconnected while its work was computed.
    return _json_error(400, "client_disconnected", "the client went away before its answer was ready")


async def _request_validation_error(request: Request, exc: RequestValidationError) -> Response:
    # FastAPI's own handler echoes the input; ours names the field and the problem only.
    fields = [{"field": field_path(tuple(e.get("loc", ()))), "message": e.get("msg", "invalid")}
              for e in exc.errors()[:5]]
    message = "; ".join(f"{f['field']}: {f['message']}" for f in fields) or "invalid request"
    return _json_error(422, "invalid_request", message, fields=fields)


_CODES = {404: "not_found", 405: "method_not_allowed"}


async def _http_error(request: Request, exc: StarletteHTTPException) -> Response:
    code = _CODES.get(exc.status_code, "http_error")
    if exc.status_code == 404:
        message = f"no route {request.method} {request.url.path[:200]}"
    elif exc.status_code == 405:
        message = f"{request.method} is not allowed on {request.url.path[:200]}"
    else:
        message = str(exc.detail)[:300]
    return _json_error(exc.status_code, code, message, headers=getattr(exc, "headers", None))


async def _unexpected_error(request: Request, exc: Exception) -> Response:
    if isinstance(exc, ValidationError):  # a schema problem that escaped a route: still the client's
        return _json_error(422, "invalid_request", "the request is not valid")
    log.exception("internal error answering %s %s", request.method, request.url.path[:200])
    return _json_error(500, "internal_error", "the service failed to answer; the error has been logged")
