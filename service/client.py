"""Python client for the pose service: :class:`Client` (sync) and :class:`AsyncClient` (asyncio).

HTTP goes through httpx, the stream through the ``websockets`` package::

    from service.client import Client

    with Client("http://127.0.0.1:8000") as client:
        posture = client.solve("cmu/right_leg", [1.5, -14.0, 2.0], refine=True)
        with client.stream() as stream:
            posture = stream.solve("cmu/right_leg", [1.5, -14.0, 2.0])
            frame = stream.many([
                {"op": "solve", "model": "cmu/right_leg", "target": [1.5, -14.0, 2.0]},
                {"op": "solve", "model": "cmu/left_leg", "target": [-1.5, -14.0, 2.0]},
            ])

Answers are the contract's JSON as plain dicts. A refused request raises :class:`ServiceError`
with the HTTP status (``None`` on the WebSocket), the server's error code and its message.
"""
from __future__ import annotations

import itertools
import math
from collections.abc import Iterable, Sequence
from typing import Any
from urllib.parse import quote

import httpx
import numpy as np
from websockets.exceptions import ConnectionClosed, WebSocketException
from websockets.sync.client import connect as ws_connect

try:
    from websockets.asyncio.client import connect as ws_connect_async
except ImportError:  # websockets < 13
    from websockets.client import connect as ws_connect_async

from . import codec

DEFAULT_URL = "http://127.0.0.1:8000"
WS_MAX_SIZE = 64 * 1024 * 1024  # answers to a large array can be many megabytes


class ServiceError(Exception):
    """The service refused a request (or could not be reached: ``code == "connection_error"``)."""

    def __init__(self, status: int | None, code: str, message: str, fields: list | None = None) -> None:
        super().__init__(f"{status} {code}: {message}" if status else f"{code}: {message}")
        self.status = status
        self.code = code
        self.message = message
        self.fields = fields or []


# --- shared request building --------------------------------------------------------------------

def _model_path(model: str) -> str:
    parts = model.split("/")
    if len(parts) != 2 or not all(parts):
        raise ValueError(f"model id {model!r} must be SKELETON/LIMB")
    return "/v1/models/" + "/".join(quote(p, safe="") for p in parts)


def _vector(values, name: str) -> list[float]:
    out = [float(v) for v in values]
    if not all(math.isfinite(v) for v in out):
        raise ValueError(f"{name} must hold finite numbers")
    return out


def _targets(targets) -> list[list[float]]:
    array = np.asarray(targets, dtype=np.float64).reshape(-1, 3)
    if not np.all(np.isfinite(array)):
        raise ValueError("targets must hold finite numbers")
    return array.tolist()


def _fields(**values) -> dict:
    return {k: v for k, v in values.items() if v is not None}


def _solve_body(target, refine, tolerance, max_iterations) -> dict:
    return _fields(target=_vector(target, "target"), refine=refine or None,
                   tolerance=tolerance, max_iterations=max_iterations)


def _candidates_body(target, max_candidates, max_distance) -> dict:
    return _fields(target=_vector(target, "target"), max_candidates=max_candidates, max_distance=max_distance)


def _refine_body(target, dofs, tolerance, max_iterations) -> dict:
    return _fields(target=_vector(target, "target"), dofs=_vector(dofs, "dofs"),
                   tolerance=tolerance, max_iterations=max_iterations)


def _batch_body(targets, refine, tolerance, max_iterations) -> dict:
    return _fields(targets=_targets(targets), refine=refine or None,
                   tolerance=tolerance, max_iterations=max_iterations)


def _answer(response: httpx.Response) -> Any:
    if response.status_code < 400:
        return codec.loads(response.content)
    raise _error_of(response)


def _error_of(response: httpx.Response) -> ServiceError:
    try:
        error = codec.loads(response.content)["error"]
        return ServiceError(response.status_code, error["code"], error["message"], error.get("fields"))
    except (codec.JSONDecodeError, KeyError, TypeError):
        return ServiceError(response.status_code, "http_error", response.text[:200] or response.reason_phrase)


def _ws_url(base_url: str) -> str:
    url = httpx.URL(base_url)
    scheme = "wss" if url.scheme == "https" else "ws"
    return str(url.copy_with(scheme=scheme, path=url.path.rstrip("/") + "/v1/stream"))


def _result(answer: dict) -> dict:
    if "error" in answer:
        error = answer["error"]
        raise ServiceError(None, error.get("code", "error"), error.get("message", ""), error.get("fields"))
    return answer["result"]


class _Ids:
    """Fills in request ids so that answers can be matched (they also arrive in order)."""

    def __init__(self) -> None:
        self._next = itertools.count(1)

    def stamp(self, request: dict) -> dict:
        return request if "id" in request else {**request, "id": next(self._next)}

    def message(self, request: dict | Sequence[dict]) -> dict | list[dict]:
        if isinstance(request, dict):
            return self.stamp(request)
        return [self.stamp(r) for r in request]


def _op(op: str, model: str, fields: dict) -> dict:
    return {"op": op, "model": model, **fields}


# --- synchronous ----------------------------------------------------------------------------

class Client:
    """Blocking client; use as a context manager or call :meth:`close`."""

    def __init__(self, base_url: str = DEFAULT_URL, *, timeout: float = 30.0, http: httpx.Client | None = None) -> None:
        self.base_url = base_url.rstrip("/")
        self._http = http or httpx.Client(base_url=self.base_url, timeout=timeout)

    def __enter__(self) -> "Client":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        self._http.close()

    def health(self) -> dict:
        return self._get("/healthz")

    def models(self) -> list[dict]:
        return self._get("/v1/models")["models"]

    def model(self, model: str) -> dict:
        return self._get(_model_path(model))

    def solve(self, model: str, target, *, refine: bool = False, tolerance: float | None = None,
              max_iterations: int | None = None) -> dict:
        return self._post(_model_path(model) + "/solve", _solve_body(target, refine, tolerance, max_iterations))

    def solve_batch(self, model: str, targets, *, refine: bool = False, tolerance: float | None = None,
                    max_iterations: int | None = None) -> list[dict]:
        body = _batch_body(targets, refine, tolerance, max_iterations)
        return self._post(_model_path(model) + "/solve/batch", body)["solutions"]

    def candidates(self, model: str, target, *, max_candidates: int | None = None,
                   max_distance: float | None = None) -> list[dict]:
        body = _candidates_body(target, max_candidates, max_distance)
        return self._post(_model_path(model) + "/candidates", body)["candidates"]

    def refine(self, model: str, target, dofs, *, tolerance: float | None = None,
               max_iterations: int | None = None) -> dict:
        return self._post(_model_path(model) + "/refine", _refine_body(target, dofs, tolerance, max_iterations))

    def stream(self) -> "Stream":
        """A WebSocket session on ``/v1/stream`` (a context manager)."""
        return Stream(_ws_url(self.base_url))

    def _get(self, path: str):
        return _answer(self._send("GET", path, None))

    def _post(self, path: str, body: dict):
        return _answer(self._send("POST", path, codec.dumps(body)))

    def _send(self, method: str, path: str, content: bytes | None) -> httpx.Response:
        headers = {"content-type": "application/json"} if content is not None else None
        try:
            return self._http.request(method, path, content=content, headers=headers)
        except httpx.TransportError as err:
            raise ServiceError(None, "connection_error", f"{self.base_url}{path}: {err}") from err


class Stream:
    """One WebSocket connection. Requests are answered in the order they are sent.

    :meth:`send` / :meth:`receive` let a caller keep several messages in flight; the other
    methods send one message and wait for its answer.
    """

    def __init__(self, url: str, *, open_timeout: float = 10.0) -> None:
        self.url = url
        self._ids = _Ids()
        # Entered as a context manager: the form every websockets version supports without warnings.
        self._connecting = ws_connect(url, max_size=WS_MAX_SIZE, compression=None, open_timeout=open_timeout)
        try:
            self._ws = self._connecting.__enter__()
        except (OSError, TimeoutError, WebSocketException) as err:
            raise ServiceError(None, "connection_error", f"{url}: {err}") from err

    def __enter__(self) -> "Stream":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        self._connecting.__exit__(None, None, None)

    def send(self, message: dict | Sequence[dict]) -> None:
        """Send one request or an array of them (ids are filled in where missing)."""
        self._ws.send(codec.dumps(self._ids.message(message)).decode())

    def receive(self, timeout: float | None = None) -> dict | list[dict]:
        """The next answer as sent by the server (``{"id", "result"}`` / ``{"id", "error"}``, or a list)."""
        return codec.loads(self._ws.recv(timeout))

    def __iter__(self):
        """Answers as they arrive, until the connection closes."""
        try:
            while True:
                yield self.receive()
        except ConnectionClosed:
            return

    def request(self, op: str, model: str, **fields) -> dict:
        self.send(_op(op, model, _fields(**fields)))
        return _result(self.receive())

    def many(self, requests: Iterable[dict]) -> list[dict]:
        """Send the requests as one array message; their results in order (raises on the first error)."""
        self.send(list(requests))
        return [_result(a) for a in self.receive()]

    def solve(self, model: str, target, *, refine: bool = False, tolerance: float | None = None,
              max_iterations: int | None = None) -> dict:
        return self.request("solve", model, **_solve_body(target, refine, tolerance, max_iterations))

    def candidates(self, model: str, target, *, max_candidates: int | None = None,
                   max_distance: float | None = None) -> list[dict]:
        return self.request("candidates", model, **_candidates_body(target, max_candidates, max_distance))["candidates"]

    def refine(self, model: str, target, dofs, *, tolerance: float | None = None,
               max_iterations: int | None = None) -> dict:
        return self.request("refine", model, **_refine_body(target, dofs, tolerance, max_iterations))


# --- asynchronous ---------------------------------------------------------------------------

class AsyncClient:
    """asyncio client; ``async with AsyncClient(url) as client: ...``."""

    def __init__(self, base_url: str = DEFAULT_URL, *, timeout: float = 30.0,
                 http: httpx.AsyncClient | None = None) -> None:
        self.base_url = base_url.rstrip("/")
        self._http = http or httpx.AsyncClient(base_url=self.base_url, timeout=timeout)

    async def __aenter__(self) -> "AsyncClient":
        return self

    async def __aexit__(self, *exc) -> None:
        await self.close()

    async def close(self) -> None:
        await self._http.aclose()

    async def health(self) -> dict:
        return await self._get("/healthz")

    async def models(self) -> list[dict]:
        return (await self._get("/v1/models"))["models"]

    async def model(self, model: str) -> dict:
        return await self._get(_model_path(model))

    async def solve(self, model: str, target, *, refine: bool = False, tolerance: float | None = None,
                    max_iterations: int | None = None) -> dict:
        return await self._post(_model_path(model) + "/solve", _solve_body(target, refine, tolerance, max_iterations))

    async def solve_batch(self, model: str, targets, *, refine: bool = False, tolerance: float | None = None,
                          max_iterations: int | None = None) -> list[dict]:
        body = _batch_body(targets, refine, tolerance, max_iterations)
        return (await self._post(_model_path(model) + "/solve/batch", body))["solutions"]

    async def candidates(self, model: str, target, *, max_candidates: int | None = None,
                         max_distance: float | None = None) -> list[dict]:
        body = _candidates_body(target, max_candidates, max_distance)
        return (await self._post(_model_path(model) + "/candidates", body))["candidates"]

    async def refine(self, model: str, target, dofs, *, tolerance: float | None = None,
                     max_iterations: int | None = None) -> dict:
        body = _refine_body(target, dofs, tolerance, max_iterations)
        return await self._post(_model_path(model) + "/refine", body)

    def stream(self) -> "AsyncStream":
        """``async with client.stream() as stream:`` — a WebSocket session on ``/v1/stream``."""
        return AsyncStream(_ws_url(self.base_url))

    async def _get(self, path: str):
        return _answer(await self._send("GET", path, None))

    async def _post(self, path: str, body: dict):
        return _answer(await self._send("POST", path, codec.dumps(body)))

    async def _send(self, method: str, path: str, content: bytes | None) -> httpx.Response:
        headers = {"content-type": "application/json"} if content is not None else None
        try:
            return await self._http.request(method, path, content=content, headers=headers)
        except httpx.TransportError as err:
            raise ServiceError(None, "connection_error", f"{self.base_url}{path}: {err}") from err


class AsyncStream:
    """One WebSocket connection (asyncio). ``async for answer in stream`` yields answers in order."""

    def __init__(self, url: str, *, open_timeout: float = 10.0) -> None:
        self.url = url
        self.open_timeout = open_timeout
        self._ids = _Ids()
        self._ws = None

    async def __aenter__(self) -> "AsyncStream":
        await self.open()
        return self

    async def __aexit__(self, *exc) -> None:
        await self.close()

    async def open(self) -> None:
        try:
            self._ws = await ws_connect_async(self.url, max_size=WS_MAX_SIZE, compression=None,
                                              open_timeout=self.open_timeout)
        except (OSError, TimeoutError, WebSocketException) as err:
            raise ServiceError(None, "connection_error", f"{self.url}: {err}") from err

    async def close(self) -> None:
        if self._ws is not None:
            await self._ws.close()

    async def send(self, message: dict | Sequence[dict]) -> None:
        await self._ws.send(codec.dumps(self._ids.message(message)).decode())

    async def receive(self) -> dict | list[dict]:
        return codec.loads(await self._ws.recv())

    def __aiter__(self):
        return self

    async def __anext__(self) -> dict | list[dict]:
        try:
            return await self.receive()
        except ConnectionClosed:
            raise StopAsyncIteration from None

    async def request(self, op: str, model: str, **fields) -> dict:
        await self.send(_op(op, model, _fields(**fields)))
        return _result(await self.receive())

    async def many(self, requests: Iterable[dict]) -> list[dict]:
        await self.send(list(requests))
        return [_result(a) for a in await self.receive()]

    async def solve(self, model: str, target, *, refine: bool = False, tolerance: float | None = None,
                    max_iterations: int | None = None) -> dict:
        return await self.request("solve", model, **_solve_body(target, refine, tolerance, max_iterations))

    async def candidates(self, model: str, target, *, max_candidates: int | None = None,
                         max_distance: float | None = None) -> list[dict]:
        answer = await self.request("candidates", model, **_candidates_body(target, max_candidates, max_distance))
        return answer["candidates"]

    async def refine(self, model: str, target, dofs, *, tolerance: float | None = None,
                     max_iterations: int | None = None) -> dict:
        return await self.request("refine", model, **_refine_body(target, dofs, tolerance, max_iterations))
