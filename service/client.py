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
            foot = stream.track("cmu/right_leg", "right_foot")   # continuous postures, frame by frame
            for x in (1.5, 1.6, 1.7, 1.8):                        # the foot moving along x
                posture = foot.solve([x, -14.0, 2.0], hint=[0.6, -6.8, 6.0])   # knee toward +z
            foot.reset()                                          # the next frame starts afresh

Every compute call also takes the 6-DOF keywords (``orientation`` [w, x, y, z], ``hint``
[x, y, z], their weights) and ``limb_length`` (the caller's limb length: lengths in and out
are then in the caller's units).

Answers are the contract's JSON as plain dicts. A refused request raises :class:`ServiceError`
with the HTTP status (``None`` on the WebSocket), the server's error code and its message.
"""
from __future__ import annotations

import itertools
import math
import re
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
TRACK_NAME = re.compile(r"[A-Za-z0-9_.:-]{1,64}")  # as the service checks it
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

def _base_url(base_url: str) -> str:
    """``base_url`` checked: an http(s) URL with a host, as httpx and websockets need it."""
    if not isinstance(base_url, str):
        raise ValueError(f"base_url must be a string such as {DEFAULT_URL!r}, got {type(base_url).__name__}")
    url = httpx.URL(base_url)
    if url.scheme not in ("http", "https") or not url.host:
        guess = f"http://{base_url}" if "://" not in base_url else DEFAULT_URL
        raise ValueError(f"base_url {base_url[:100]!r} must be an http:// or https:// URL with a host, "
                         f"e.g. {guess[:110]!r}")
    return base_url.rstrip("/")


def _model_path(model: str) -> str:
    parts = model.split("/") if isinstance(model, str) else []
    if len(parts) != 2 or not all(parts):
        raise ValueError(f"model id {str(model)[:100]!r} must be SKELETON/LIMB, e.g. 'cmu/right_leg'")
    return "/v1/models/" + "/".join(quote(p, safe="") for p in parts)


def _vector(values, name: str) -> list[float] | None:
    """A flat list of finite floats (``None`` stays ``None``). Its length is the server's to
    check: it knows the model, and its 422 names the field and what was expected."""
    if values is None:
        return None
    try:
        array = np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a flat sequence of numbers") from None
    if array.ndim != 1:
        raise ValueError(f"{name} must be a flat sequence of numbers, got shape {array.shape}")
    if not np.all(np.isfinite(array)):
        raise ValueError(f"{name} must hold finite numbers")
    return array.tolist()


def _targets(targets) -> list[list[float]]:
    try:
        array = np.asarray(targets, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError("targets must be an (n, 3) array of x, y, z (a list of [x, y, z] lists of numbers)") from None
    if array.size == 0:
        return []
    if array.ndim != 2 or array.shape[1] != 3:
        raise ValueError(f"targets must be an (n, 3) array of x, y, z, got shape {array.shape}")
    if not np.all(np.isfinite(array)):
        raise ValueError("targets must hold finite numbers")
    return array.tolist()


def _per_target(values, name: str, length: int, count: int) -> list | None:
    """``orientations`` / ``hints``: one entry (or None) per target."""
    if values is None:
        return None
    if isinstance(values, np.ndarray):
        values = list(values)
    if not isinstance(values, (list, tuple)) or len(values) != count:
        got = f"{len(values)} entries" if isinstance(values, (list, tuple)) else type(values).__name__
        raise ValueError(f"{name} must hold one entry per target ({count}), each {length} numbers or None; got {got}")
    return [_vector(v, f"{name}[{i}]") for i, v in enumerate(values)]


def _fields(**values) -> dict:
    return {k: v for k, v in values.items() if v is not None}


def _goal(orientation, orientation_weight, hint, hint_weight, limb_length) -> dict:
    """The 6-DOF and scale keywords every compute call shares."""
    return _fields(orientation=_vector(orientation, "orientation"), orientation_weight=orientation_weight,
                   hint=_vector(hint, "hint"), hint_weight=hint_weight, limb_length=limb_length)


def _solve_body(target, refine, tolerance, max_iterations, previous=None, **goal) -> dict:
    return _fields(target=_vector(target, "target"), refine=refine or None, tolerance=tolerance,
                   max_iterations=max_iterations, previous=_vector(previous, "previous"), **_goal(**goal))


def _candidates_body(target, max_candidates, max_distance, **goal) -> dict:
    return _fields(target=_vector(target, "target"), max_candidates=max_candidates, max_distance=max_distance,
                   **_goal(**goal))


def _refine_body(target, dofs, tolerance, max_iterations, **goal) -> dict:
    return _fields(target=_vector(target, "target"), dofs=_vector(dofs, "dofs"),
                   tolerance=tolerance, max_iterations=max_iterations, **_goal(**goal))


def _batch_body(targets, refine, tolerance, max_iterations, *, sequence=False, previous=None,
                orientations=None, orientation_weight=None, hints=None, hint_weight=None, limb_length=None) -> dict:
    targets = _targets(targets)
    return _fields(targets=targets, refine=refine or None, tolerance=tolerance, max_iterations=max_iterations,
                   sequence=sequence or None, previous=_vector(previous, "previous"),
                   orientations=_per_target(orientations, "orientations", 4, len(targets)),
                   orientation_weight=orientation_weight,
                   hints=_per_target(hints, "hints", 3, len(targets)), hint_weight=hint_weight,
                   limb_length=limb_length)


def _track_name(name: str) -> str:
    if not isinstance(name, str) or not TRACK_NAME.fullmatch(name):
        raise ValueError(f"track name {str(name)[:100]!r} must be 1 to 64 letters, digits or _ . : -")
    return name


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
        self.base_url = _base_url(base_url)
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
              max_iterations: int | None = None, previous=None,
              orientation=None, orientation_weight: float | None = None,
              hint=None, hint_weight: float | None = None, limb_length: float | None = None) -> dict:
        """One Solution; with ``previous`` (your last answer's dofs) a tracked one."""
        body = _solve_body(target, refine, tolerance, max_iterations, previous,
                           orientation=orientation, orientation_weight=orientation_weight,
                           hint=hint, hint_weight=hint_weight, limb_length=limb_length)
        return self._post(_model_path(model) + "/solve", body)

    def solve_batch(self, model: str, targets, *, refine: bool = False, tolerance: float | None = None,
                    max_iterations: int | None = None, sequence: bool = False, previous=None,
                    orientations=None, orientation_weight: float | None = None, hints=None,
                    hint_weight: float | None = None, limb_length: float | None = None) -> list[dict]:
        """Solutions in order; ``targets`` is (n, 3). ``sequence=True``: consecutive frames, one track."""
        body = _batch_body(targets, refine, tolerance, max_iterations, sequence=sequence, previous=previous,
                           orientations=orientations, orientation_weight=orientation_weight, hints=hints,
                           hint_weight=hint_weight, limb_length=limb_length)
        return self._post(_model_path(model) + "/solve/batch", body)["solutions"]

    def candidates(self, model: str, target, *, max_candidates: int | None = None,
                   max_distance: float | None = None, orientation=None, orientation_weight: float | None = None,
                   hint=None, hint_weight: float | None = None, limb_length: float | None = None) -> list[dict]:
        body = _candidates_body(target, max_candidates, max_distance,
                                orientation=orientation, orientation_weight=orientation_weight,
                                hint=hint, hint_weight=hint_weight, limb_length=limb_length)
        return self._post(_model_path(model) + "/candidates", body)["candidates"]

    def refine(self, model: str, target, dofs, *, tolerance: float | None = None,
               max_iterations: int | None = None, orientation=None, orientation_weight: float | None = None,
               hint=None, hint_weight: float | None = None, limb_length: float | None = None) -> dict:
        body = _refine_body(target, dofs, tolerance, max_iterations,
                            orientation=orientation, orientation_weight=orientation_weight,
                            hint=hint, hint_weight=hint_weight, limb_length=limb_length)
        return self._post(_model_path(model) + "/refine", body)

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
              max_iterations: int | None = None, previous=None,
              orientation=None, orientation_weight: float | None = None,
              hint=None, hint_weight: float | None = None, limb_length: float | None = None,
              track: str | None = None, reset: bool = False) -> dict:
        """One Solution; with ``track`` a frame of that track (see :meth:`track`)."""
        body = _solve_body(target, refine, tolerance, max_iterations, previous,
                           orientation=orientation, orientation_weight=orientation_weight,
                           hint=hint, hint_weight=hint_weight, limb_length=limb_length)
        return self.request("solve", model, **body, **_track_fields(track, reset))

    def candidates(self, model: str, target, *, max_candidates: int | None = None,
                   max_distance: float | None = None, orientation=None, orientation_weight: float | None = None,
                   hint=None, hint_weight: float | None = None, limb_length: float | None = None) -> list[dict]:
        body = _candidates_body(target, max_candidates, max_distance,
                                orientation=orientation, orientation_weight=orientation_weight,
                                hint=hint, hint_weight=hint_weight, limb_length=limb_length)
        return self.request("candidates", model, **body)["candidates"]

    def refine(self, model: str, target, dofs, *, tolerance: float | None = None,
               max_iterations: int | None = None, orientation=None, orientation_weight: float | None = None,
               hint=None, hint_weight: float | None = None, limb_length: float | None = None) -> dict:
        body = _refine_body(target, dofs, tolerance, max_iterations,
                            orientation=orientation, orientation_weight=orientation_weight,
                            hint=hint, hint_weight=hint_weight, limb_length=limb_length)
        return self.request("refine", model, **body)

    def track(self, model: str, name: str) -> "Track":
        """Track ``name`` of ``model`` on this connection: each :meth:`Track.solve` is answered
        from the track's last answer, so consecutive postures move smoothly."""
        _model_path(model)
        return Track(self, model, _track_name(name))


class Track:
    """One limb followed frame by frame on a :class:`Stream` (the server keeps its last answer)."""

    def __init__(self, stream: "Stream", model: str, name: str) -> None:
        self.stream, self.model, self.name = stream, model, name
        self._reset = False

    def solve(self, target, *, tolerance: float | None = None, max_iterations: int | None = None,
              orientation=None, orientation_weight: float | None = None,
              hint=None, hint_weight: float | None = None, limb_length: float | None = None) -> dict:
        """The next frame's Solution (refined; ``tracked`` once the track has a previous answer)."""
        reset, self._reset = self._reset, False
        try:
            return self.stream.solve(self.model, target, tolerance=tolerance, max_iterations=max_iterations,
                                     orientation=orientation, orientation_weight=orientation_weight,
                                     hint=hint, hint_weight=hint_weight, limb_length=limb_length,
                                     track=self.name, reset=reset)
        except BaseException:
            self._reset = self._reset or reset  # not answered: the reset still applies to the next frame
            raise

    def reset(self) -> None:
        """Start afresh: the next frame is answered as a new track's first frame."""
        self._reset = True


def _track_fields(track: str | None, reset: bool) -> dict:
    if track is None:
        if reset:
            raise ValueError("reset=True needs a track")
        return {}
    return {"track": _track_name(track), "reset": True} if reset else {"track": _track_name(track)}


# --- asynchronous ---------------------------------------------------------------------------

class AsyncClient:
    """asyncio client; ``async with AsyncClient(url) as client: ...``."""

    def __init__(self, base_url: str = DEFAULT_URL, *, timeout: float = 30.0,
                 http: httpx.AsyncClient | None = None) -> None:
        self.base_url = _base_url(base_url)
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
                    max_iterations: int | None = None, previous=None,
                    orientation=None, orientation_weight: float | None = None,
                    hint=None, hint_weight: float | None = None, limb_length: float | None = None) -> dict:
        body = _solve_body(target, refine, tolerance, max_iterations, previous,
                           orientation=orientation, orientation_weight=orientation_weight,
                           hint=hint, hint_weight=hint_weight, limb_length=limb_length)
        return await self._post(_model_path(model) + "/solve", body)

    async def solve_batch(self, model: str, targets, *, refine: bool = False, tolerance: float | None = None,
                          max_iterations: int | None = None, sequence: bool = False, previous=None,
                          orientations=None, orientation_weight: float | None = None, hints=None,
                          hint_weight: float | None = None, limb_length: float | None = None) -> list[dict]:
        body = _batch_body(targets, refine, tolerance, max_iterations, sequence=sequence, previous=previous,
                           orientations=orientations, orientation_weight=orientation_weight, hints=hints,
                           hint_weight=hint_weight, limb_length=limb_length)
        return (await self._post(_model_path(model) + "/solve/batch", body))["solutions"]

    async def candidates(self, model: str, target, *, max_candidates: int | None = None,
                         max_distance: float | None = None, orientation=None, orientation_weight: float | None = None,
                         hint=None, hint_weight: float | None = None, limb_length: float | None = None) -> list[dict]:
        body = _candidates_body(target, max_candidates, max_distance,
                                orientation=orientation, orientation_weight=orientation_weight,
                                hint=hint, hint_weight=hint_weight, limb_length=limb_length)
        return (await self._post(_model_path(model) + "/candidates", body))["candidates"]

    async def refine(self, model: str, target, dofs, *, tolerance: float | None = None,
                     max_iterations: int | None = None, orientation=None, orientation_weight: float | None = None,
                     hint=None, hint_weight: float | None = None, limb_length: float | None = None) -> dict:
        body = _refine_body(target, dofs, tolerance, max_iterations,
                            orientation=orientation, orientation_weight=orientation_weight,
                            hint=hint, hint_weight=hint_weight, limb_length=limb_length)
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
                    max_iterations: int | None = None, previous=None,
                    orientation=None, orientation_weight: float | None = None,
                    hint=None, hint_weight: float | None = None, limb_length: float | None = None,
                    track: str | None = None, reset: bool = False) -> dict:
        body = _solve_body(target, refine, tolerance, max_iterations, previous,
                           orientation=orientation, orientation_weight=orientation_weight,
                           hint=hint, hint_weight=hint_weight, limb_length=limb_length)
        return await self.request("solve", model, **body, **_track_fields(track, reset))

    async def candidates(self, model: str, target, *, max_candidates: int | None = None,
                         max_distance: float | None = None, orientation=None, orientation_weight: float | None = None,
                         hint=None, hint_weight: float | None = None, limb_length: float | None = None) -> list[dict]:
        body = _candidates_body(target, max_candidates, max_distance,
                                orientation=orientation, orientation_weight=orientation_weight,
                                hint=hint, hint_weight=hint_weight, limb_length=limb_length)
        return (await self.request("candidates", model, **body))["candidates"]

    async def refine(self, model: str, target, dofs, *, tolerance: float | None = None,
                     max_iterations: int | None = None, orientation=None, orientation_weight: float | None = None,
                     hint=None, hint_weight: float | None = None, limb_length: float | None = None) -> dict:
        body = _refine_body(target, dofs, tolerance, max_iterations,
                            orientation=orientation, orientation_weight=orientation_weight,
                            hint=hint, hint_weight=hint_weight, limb_length=limb_length)
        return await self.request("refine", model, **body)

    def track(self, model: str, name: str) -> "AsyncTrack":
        """As :meth:`Stream.track`; ``await track.solve(target)``."""
        _model_path(model)
        return AsyncTrack(self, model, _track_name(name))


class AsyncTrack:
    """One limb followed frame by frame on an :class:`AsyncStream`."""

    def __init__(self, stream: AsyncStream, model: str, name: str) -> None:
        self.stream, self.model, self.name = stream, model, name
        self._reset = False

    async def solve(self, target, *, tolerance: float | None = None, max_iterations: int | None = None,
                    orientation=None, orientation_weight: float | None = None,
                    hint=None, hint_weight: float | None = None, limb_length: float | None = None) -> dict:
        reset, self._reset = self._reset, False
        try:
            return await self.stream.solve(self.model, target, tolerance=tolerance, max_iterations=max_iterations,
                                           orientation=orientation, orientation_weight=orientation_weight,
                                           hint=hint, hint_weight=hint_weight, limb_length=limb_length,
                                           track=self.name, reset=reset)
        except BaseException:
            self._reset = self._reset or reset
            raise

    def reset(self) -> None:
        self._reset = True
