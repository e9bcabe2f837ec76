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
[x, y, z], their weights), ``limb_length`` (the caller's limb length: lengths in and out
are then in the caller's units) and ``limits`` (``"soft"``, the server's default: a target the
limb can reach is met, leaving a joint's learned region as little as it must; ``"strict"``: the
answer stays inside the regions). Left as ``None`` it is not sent; any other value is a
``ValueError`` before anything is sent.

Answers are the contract's JSON as plain dicts. A refused request raises :class:`ServiceError`
with the HTTP status (``None`` on the WebSocket), the server's error code and its message.

Both clients stay connected through a replica's restart or crash, unless told not to:

- an HTTP request (every one is idempotent) is sent once more after a connection error, or after
  a 503 such as a draining replica or a load balancer without a free replica answers (after its
  ``Retry-After`` when that is at most :data:`RETRY_AFTER_MAX` seconds; a longer one, and a
  503 ``deadline_exceeded``, are raised at once). ``retry=False`` switches it off.
- a stream whose connection is lost (the server closed it, with 1012 when it restarts, or the
  connection dropped) reconnects with capped exponential backoff and jitter (:class:`Backoff`),
  sends again every request that had no answer, in order and with their ids, and sends each
  track's next frame with ``reset: true``: the track starts afresh on the new connection.
  ``on_reconnect`` is called with a :class:`Reconnected` once it is back. ``reconnect=False``:
  the lost connection raises :class:`ServiceError` ``connection_lost`` instead.

``api_key`` is sent as ``Authorization: Bearer <key>`` with every HTTP request and with the
stream's upgrade request (each reconnect's too).
"""
from __future__ import annotations

import asyncio
import email.utils
import inspect
import itertools
import random
import re
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from typing import Any
from urllib.parse import quote

import httpx
import numpy as np
from websockets.exceptions import ConnectionClosed, WebSocketException
from websockets.sync.client import connect as ws_connect

try:
    from websockets.asyncio.client import connect as ws_connect_async
    _ASYNC_HEADERS = "additional_headers"
except ImportError:  # websockets < 13: the legacy client names its extra headers differently
    from websockets.client import connect as ws_connect_async
    _ASYNC_HEADERS = "extra_headers"

from . import codec

DEFAULT_URL = "http://127.0.0.1:8000"
LIMITS = ("soft", "strict")  # the joint regions as a prior (the default) or as hard bounds
TRACK_NAME = re.compile(r"[A-Za-z0-9_.:-]{1,64}")  # as the service checks it
WS_MAX_SIZE = 64 * 1024 * 1024  # answers to a large array can be many megabytes
RETRY_AFTER_MAX = 2.0  # seconds: the longest Retry-After a retried request waits for
RETRY_PAUSE = 0.05  # seconds before the retry when the server named no wait (or the connection failed)
# Close codes that say the message itself was refused (a protocol error, a frame too large...):
# sending it again to another replica would be refused the same way, so these are not reconnected.
FINAL_CLOSE_CODES = frozenset({1002, 1003, 1007, 1008, 1009, 1010})


class ServiceError(Exception):
    """The service refused a request (or could not be reached: ``code == "connection_error"``)."""

    def __init__(self, status: int | None, code: str, message: str, fields: list | None = None, *,
                 item: int | None = None, request_id: Any = None, model: str | None = None) -> None:
        which = "" if item is None else f"item {item} ({model or 'no model'}, id {request_id!r}): "
        super().__init__(f"{which}{status} {code}: {message}" if status else f"{which}{code}: {message}")
        self.status = status
        self.code = code
        self.message = message
        self.fields = fields or []
        # For an answer of an array message (Stream.many): which request it was.
        self.item = item
        self.request_id = request_id
        self.model = model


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


def _limits(limits: str | None) -> str | None:
    """``limits`` checked before anything is sent: a typo is said at once, not as a 422."""
    if limits is None or (isinstance(limits, str) and limits in LIMITS):
        return limits
    raise ValueError(f'limits must be "soft" or "strict" (or None for the server\'s default, "soft"), '
                     f'got {str(limits)[:100]!r}')


def _goal(orientation, orientation_weight, hint, hint_weight, limb_length, limits=None) -> dict:
    """The 6-DOF, scale and joint-limit keywords every compute call shares (``limits`` is sent
    only when given: the server's default is "soft")."""
    return _fields(orientation=_vector(orientation, "orientation"), orientation_weight=orientation_weight,
                   hint=_vector(hint, "hint"), hint_weight=hint_weight, limb_length=limb_length,
                   limits=_limits(limits))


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
                orientations=None, orientation_weight=None, hints=None, hint_weight=None, limb_length=None,
                limits=None) -> dict:
    targets = _targets(targets)
    return _fields(targets=targets, refine=refine or None, tolerance=tolerance, max_iterations=max_iterations,
                   sequence=sequence or None, previous=_vector(previous, "previous"),
                   orientations=_per_target(orientations, "orientations", 4, len(targets)),
                   orientation_weight=orientation_weight,
                   hints=_per_target(hints, "hints", 3, len(targets)), hint_weight=hint_weight,
                   limb_length=limb_length, limits=_limits(limits))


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
        raise _stream_error(answer)
    return answer["result"]


def _stream_error(answer: dict, **which) -> ServiceError:
    error = answer["error"]
    return ServiceError(None, error.get("code", "error"), error.get("message", ""), error.get("fields"), **which)


def _many_requests(requests: Iterable[dict]) -> list[dict]:
    requests = list(requests)
    if not requests:
        raise ValueError("many() needs at least one request")
    for i, request in enumerate(requests):
        if not isinstance(request, dict):
            raise ValueError(f"request {i} of many() must be a dict such as {{'op': 'solve', 'model': ..., "
                             f"'target': [x, y, z]}} (or Track.request(target)), got {type(request).__name__}")
    return requests


def _items(requests: list[dict], answers) -> list:
    """An array message's answers, one per request in order: each its ``result``, or for an error
    answer a :class:`ServiceError` naming the item (index, model, id), so that one bad limb does
    not lose the frame's other answers. A refusal of the whole message is raised."""
    if isinstance(answers, dict) and "error" in answers:  # the message as a whole was refused (too many items...)
        raise _stream_error(answers)
    if not isinstance(answers, list) or len(answers) != len(requests):
        got = f"{len(answers)} answers" if isinstance(answers, list) else type(answers).__name__
        raise ServiceError(None, "bad_answer", f"{len(requests)} requests were answered with {got}")
    return [_stream_error(answer, item=i, request_id=answer.get("id"), model=request.get("model"))
            if "error" in answer else answer["result"]
            for i, (request, answer) in enumerate(zip(requests, answers))]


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


def _auth_headers(api_key: str | None) -> dict[str, str]:
    """``Authorization: Bearer <key>``, or nothing without a key. The key is never put in an error."""
    if api_key is None:
        return {}
    if not isinstance(api_key, str) or not api_key or not api_key.isascii() or not api_key.isprintable() \
            or api_key != api_key.strip():
        raise ValueError("api_key must be a non-empty string of printable ASCII without surrounding spaces")
    return {"authorization": f"Bearer {api_key}"}


# --- staying connected: retries, reconnects --------------------------------------------------------

@dataclass(frozen=True)
class Backoff:
    """How a stream reconnects after losing its connection.

    Attempt ``n`` (from 0) waits a random time between half and all of
    ``min(max_delay, first_delay * 2**n)`` seconds: the waits grow, and rigs dropped together by
    one replica do not come back in step. After ``give_up_after`` seconds without a connection
    the stream gives up with ``connection_lost`` (``None``: it never does).
    """

    first_delay: float = 0.05
    max_delay: float = 2.0
    give_up_after: float | None = 30.0

    def __post_init__(self) -> None:
        if not (0 < self.first_delay <= self.max_delay):
            raise ValueError(f"Backoff needs 0 < first_delay <= max_delay, got {self.first_delay} and {self.max_delay}")
        if self.give_up_after is not None and not self.give_up_after > 0:
            raise ValueError(f"Backoff.give_up_after must be a positive number of seconds or None, got {self.give_up_after}")

    def delay(self, attempt: int) -> float:
        ceiling = min(self.max_delay, self.first_delay * 2.0 ** min(attempt, 60))
        return ceiling / 2 + random.uniform(0, ceiling / 2)


@dataclass(frozen=True)
class Reconnected:
    """What ``on_reconnect`` is given once a stream is connected again."""

    url: str
    attempts: int  # connection attempts it took (1: the first one succeeded)
    code: int | None  # the lost connection's close code (1012: the server restarted), None when it just dropped
    reason: str  # what ended the lost connection
    resent: tuple  # ids of the requests sent again (they had no answer when the connection was lost)


def _why_not_reconnect(backoff: Backoff | None, code: int | None) -> str | None:
    """Why a stream whose connection ended with ``code`` must not reconnect (None: it may)."""
    if backoff is None:
        return "reconnect is off"
    if code in FINAL_CLOSE_CODES:
        return "not reconnected: the server refused a message"
    return None


def _attempts(backoff: Backoff):
    """``(attempt, wait)`` before each reconnect attempt (from 1), until waiting once more would
    pass ``give_up_after``: the sync and async streams sleep their own way between them."""
    started, attempt = time.monotonic(), 0
    while True:
        wait = backoff.delay(attempt)
        if backoff.give_up_after is not None and time.monotonic() + wait - started > backoff.give_up_after:
            return
        attempt += 1
        yield attempt, wait


def _gave_up_error(url: str, reason: str, unanswered: int, backoff: Backoff, attempts: int, last) -> ServiceError:
    return _lost_error(url, reason, unanswered, f"no connection again within {backoff.give_up_after:g} s, "
                                                f"{attempts} attempt(s): {last}")


def _reconnect_policy(reconnect: "bool | Backoff") -> Backoff | None:
    if isinstance(reconnect, Backoff):
        return reconnect
    if reconnect is True:
        return Backoff()
    if reconnect is False or reconnect is None:
        return None
    raise ValueError(f"reconnect must be True, False or a Backoff, got {type(reconnect).__name__}")


def _retryable_transport(err: httpx.TransportError) -> bool:
    """A connection that failed or was dropped; a timeout is not retried (it would double the wait)."""
    return isinstance(err, (httpx.NetworkError, httpx.RemoteProtocolError))


def _retry_wait(response: httpx.Response) -> float | None:
    """Seconds to wait before sending a request again after this answer, or None not to."""
    if response.status_code != 503:
        return None
    try:
        if codec.loads(response.content)["error"]["code"] == "deadline_exceeded":
            return None  # the computation itself is too long: the same request would run out again
    except (codec.JSONDecodeError, KeyError, TypeError):
        pass  # a 503 from a load balancer or a draining server, plain text or HTML
    value = response.headers.get("retry-after")
    if value is None:
        return RETRY_PAUSE
    try:
        wait = float(value)
    except ValueError:
        try:  # an HTTP date
            when = email.utils.parsedate_to_datetime(value)
        except (TypeError, ValueError, IndexError):
            return RETRY_PAUSE  # unreadable: as if none was given
        if when.tzinfo is None:
            return RETRY_PAUSE
        wait = when.timestamp() - time.time()
    if wait != wait or wait > RETRY_AFTER_MAX:
        return None  # longer than a call should block: the 503 is the caller's to handle
    return max(0.0, wait)


def _handshake_failure(url: str, err: BaseException) -> tuple[ServiceError, bool]:
    """The error for a failed WebSocket opening, and whether trying again may succeed: a refused or
    dropped connection, a timeout, a 5xx (a replica or load balancer not ready) may; any other
    refusal (401 unauthorized, 404) will not."""
    response = getattr(err, "response", None)
    status = getattr(response, "status_code", None) or getattr(err, "status_code", None)
    if status is None:
        return ServiceError(None, "connection_error", f"{url}: {err}"), True
    code, message = "http_error", f"the server refused the WebSocket upgrade with HTTP {status}"
    try:
        error = codec.loads(getattr(response, "body", b"") or b"")["error"]
        code, message = error["code"], error["message"]
    except (codec.JSONDecodeError, KeyError, TypeError):
        pass
    return ServiceError(status, code, f"{url}: {message}"), status >= 500 or status == 429


def _close_of(err: BaseException) -> tuple[int | None, str]:
    """The close code and a description of what ended a connection."""
    received = getattr(err, "rcvd", None)
    if received is not None:
        reason = f": {received.reason}" if received.reason else ""
        return received.code, f"the server closed the stream with code {received.code}{reason}"
    if isinstance(err, ConnectionClosed):
        return None, "the connection dropped without a close frame"
    return None, f"the connection failed: {err}"


class _Session:
    """What a stream remembers across its connections (no I/O here).

    The service answers a connection's messages in order, one answer per message, so the messages
    sent and not answered yet are a queue: each answer takes the oldest. When a connection is lost
    they are sent again, in order, on the next one; each track named so far gets ``reset: true``
    on its first frame there, so that its answers start afresh rather than from a posture the new
    connection never saw.
    """

    def __init__(self) -> None:
        self._ids = _Ids()
        self.unanswered: deque = deque()
        self._tracks: set = set()  # (model, track) named on this stream
        self._fresh: set = set()  # tracks whose next frame goes out with reset: true

    def outgoing(self, message: dict | Sequence[dict]) -> str:
        message = self._ids.message(message)
        if isinstance(message, dict):
            message = self._note(message)
        else:
            message = [self._note(r) for r in message]
        self.unanswered.append(message)
        return codec.dumps(message).decode()

    def _note(self, request: dict) -> dict:
        track = request.get("track") if isinstance(request, dict) else None
        if track is None:
            return request
        key = (request.get("model"), track)
        self._tracks.add(key)
        if key in self._fresh:
            self._fresh.discard(key)
            request = {**request, "reset": True}  # a copy: the caller's dict stays as given
        return request

    def answered(self) -> None:
        if self.unanswered:
            self.unanswered.popleft()

    def resend(self) -> list[str]:
        """The texts to send on a new connection (every unanswered message, in order)."""
        self._fresh = set(self._tracks)
        messages = [self._note(m) if isinstance(m, dict) else [self._note(r) for r in m] for m in self.unanswered]
        self.unanswered = deque(messages)
        return [codec.dumps(m).decode() for m in messages]

    def unanswered_ids(self) -> tuple:
        return tuple(r.get("id") for m in self.unanswered for r in (m if isinstance(m, list) else [m])
                     if isinstance(r, dict))


def _lost_error(url: str, reason: str, unanswered: int, why: str) -> ServiceError:
    return ServiceError(None, "connection_lost", f"{url}: {reason}; {unanswered} request(s) left unanswered ({why})")


def _closed_error(url: str) -> ServiceError:
    return ServiceError(None, "closed", f"{url}: the stream was closed")


# --- synchronous ----------------------------------------------------------------------------

class Client:
    """Blocking client; use as a context manager or call :meth:`close`.

    ``api_key``: sent as ``Authorization: Bearer <key>``. ``retry``: send a request once more
    after a connection error or a retryable 503 (see the module's notes). ``reconnect`` and
    ``on_reconnect``: the defaults of :meth:`stream`.
    """

    def __init__(self, base_url: str = DEFAULT_URL, *, timeout: float = 30.0, http: httpx.Client | None = None,
                 api_key: str | None = None, retry: bool = True, reconnect: "bool | Backoff" = True,
                 on_reconnect: Callable[[Reconnected], Any] | None = None) -> None:
        self.base_url = _base_url(base_url)
        self._headers = _auth_headers(api_key)
        self._api_key = api_key
        self.retry = bool(retry)
        self._reconnect = _reconnect_policy(reconnect)
        self._on_reconnect = on_reconnect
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

    def space(self, model: str) -> dict:
        """What limb space is for the model (``GET .../space``): origin, frame, units, axes; see
        :class:`service.client_space.Axes.from_space`."""
        return self._get(_model_path(model) + "/space")

    def solve(self, model: str, target, *, refine: bool = False, tolerance: float | None = None,
              max_iterations: int | None = None, previous=None,
              orientation=None, orientation_weight: float | None = None,
              hint=None, hint_weight: float | None = None, limb_length: float | None = None,
              limits: str | None = None) -> dict:
        """One Solution; with ``previous`` (your last answer's dofs) a tracked one."""
        body = _solve_body(target, refine, tolerance, max_iterations, previous,
                           orientation=orientation, orientation_weight=orientation_weight,
                           hint=hint, hint_weight=hint_weight, limb_length=limb_length, limits=limits)
        return self._post(_model_path(model) + "/solve", body)

    def solve_batch(self, model: str, targets, *, refine: bool = False, tolerance: float | None = None,
                    max_iterations: int | None = None, sequence: bool = False, previous=None,
                    orientations=None, orientation_weight: float | None = None, hints=None,
                    hint_weight: float | None = None, limb_length: float | None = None,
                    limits: str | None = None) -> list[dict]:
        """Solutions in order; ``targets`` is (n, 3). ``sequence=True``: consecutive frames, one track."""
        body = _batch_body(targets, refine, tolerance, max_iterations, sequence=sequence, previous=previous,
                           orientations=orientations, orientation_weight=orientation_weight, hints=hints,
                           hint_weight=hint_weight, limb_length=limb_length, limits=limits)
        return self._post(_model_path(model) + "/solve/batch", body)["solutions"]

    def candidates(self, model: str, target, *, max_candidates: int | None = None,
                   max_distance: float | None = None, orientation=None, orientation_weight: float | None = None,
                   hint=None, hint_weight: float | None = None, limb_length: float | None = None,
                   limits: str | None = None) -> list[dict]:
        body = _candidates_body(target, max_candidates, max_distance,
                                orientation=orientation, orientation_weight=orientation_weight,
                                hint=hint, hint_weight=hint_weight, limb_length=limb_length, limits=limits)
        return self._post(_model_path(model) + "/candidates", body)["candidates"]

    def refine(self, model: str, target, dofs, *, tolerance: float | None = None,
               max_iterations: int | None = None, orientation=None, orientation_weight: float | None = None,
               hint=None, hint_weight: float | None = None, limb_length: float | None = None,
               limits: str | None = None) -> dict:
        body = _refine_body(target, dofs, tolerance, max_iterations,
                            orientation=orientation, orientation_weight=orientation_weight,
                            hint=hint, hint_weight=hint_weight, limb_length=limb_length, limits=limits)
        return self._post(_model_path(model) + "/refine", body)

    def stream(self, *, reconnect: "bool | Backoff | None" = None,
               on_reconnect: Callable[[Reconnected], Any] | None = None) -> "Stream":
        """A WebSocket session on ``/v1/stream`` (a context manager), with this client's key;
        ``reconnect`` and ``on_reconnect`` default to the client's."""
        return Stream(_ws_url(self.base_url), api_key=self._api_key,
                      reconnect=self._reconnect if reconnect is None else reconnect,
                      on_reconnect=on_reconnect or self._on_reconnect)

    def _get(self, path: str):
        return _answer(self._send("GET", path, None))

    def _post(self, path: str, body: dict):
        return _answer(self._send("POST", path, codec.dumps(body)))

    def _send(self, method: str, path: str, content: bytes | None) -> httpx.Response:
        headers = {**self._headers, "content-type": "application/json"} if content is not None else self._headers
        for last in (not self.retry, True):
            try:
                response = self._http.request(method, path, content=content, headers=headers)
            except httpx.TransportError as err:
                if last or not _retryable_transport(err):
                    raise ServiceError(None, "connection_error", f"{self.base_url}{path}: {err}") from err
                time.sleep(RETRY_PAUSE)
                continue
            wait = None if last else _retry_wait(response)
            if wait is None:
                return response
            time.sleep(wait)
        raise AssertionError("unreachable")


class Stream:
    """One WebSocket session: requests are answered in the order they are sent.

    :meth:`send` / :meth:`receive` let a caller keep several messages in flight; the other
    methods send one message and wait for its answer. A lost connection is reconnected (see the
    module's notes) inside whichever call meets it; meant for one thread at a time.
    """

    def __init__(self, url: str, *, open_timeout: float = 10.0, api_key: str | None = None,
                 reconnect: "bool | Backoff" = True, on_reconnect: Callable[[Reconnected], Any] | None = None) -> None:
        self.url = url
        self.open_timeout = open_timeout
        self.backoff = _reconnect_policy(reconnect)
        self.on_reconnect = on_reconnect
        self._headers = _auth_headers(api_key)
        self._session = _Session()
        self._failure: ServiceError | None = None
        self._lock = threading.RLock()
        self._ws, error = self._open()
        if self._ws is None:
            raise error  # the first connection is not retried: a wrong URL or key is said at once

    def _open(self):
        """(connection, None), or (None, the error) with the error's ``retryable`` attribute set."""
        try:
            # Entered as a context manager: the form every websockets version supports without warnings.
            connection = ws_connect(self.url, max_size=WS_MAX_SIZE, compression=None, open_timeout=self.open_timeout,
                                    additional_headers=self._headers or None)
            return connection.__enter__(), None
        except (OSError, TimeoutError, WebSocketException) as err:
            error, retryable = _handshake_failure(self.url, err)
            error.retryable = retryable
            return None, error

    def __enter__(self) -> "Stream":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        with self._lock:
            if self._failure is None:
                self._failure = _closed_error(self.url)
            if self._ws is not None:
                self._ws.close()

    @property
    def closed(self) -> bool:
        return self._failure is not None

    def send(self, message: dict | Sequence[dict]) -> None:
        """Send one request or an array of them (ids are filled in where missing)."""
        event = None
        with self._lock:
            if self._failure is not None:
                raise self._failure
            text = self._session.outgoing(message)  # kept until answered: sent again if the connection is lost
            try:
                self._ws.send(text)
            except ConnectionClosed as err:
                event = self._recover(err)  # sends it again, with every other unanswered message
        self._report(event)

    def receive(self, timeout: float | None = None) -> dict | list[dict]:
        """The next answer as sent by the server (``{"id", "result"}`` / ``{"id", "error"}``, or a list)."""
        while True:
            with self._lock:
                if self._failure is not None:
                    raise self._failure
                ws = self._ws
            try:
                text = ws.recv(timeout)
            except ConnectionClosed as err:
                event = None
                with self._lock:
                    if ws is self._ws:  # else another thread has already reconnected
                        event = self._recover(err)
                self._report(event)
                continue
            with self._lock:
                # An answer read from a connection already replaced is dropped: its request was
                # sent again on the new connection, which answers it.
                if ws is self._ws:
                    self._session.answered()
                    return codec.loads(text)

    def __iter__(self):
        """Answers as they arrive, until the stream is closed (or its connection is lost for good)."""
        while True:
            try:
                yield self.receive()
            except ServiceError as err:
                if err.code == "closed":
                    return
                raise

    def _recover(self, err: BaseException) -> Reconnected:
        """Connected again with every unanswered message sent again, or raises ``connection_lost``."""
        code, reason = _close_of(err)
        if self._failure is not None:  # closed by the caller meanwhile
            raise self._failure
        left = len(self._session.unanswered)
        why = _why_not_reconnect(self.backoff, code)
        if why is not None:
            self._fail(_lost_error(self.url, reason, left, why))
        attempt, last = 0, reason
        for attempt, wait in _attempts(self.backoff):
            time.sleep(wait)
            ws, last = self._open()
            if ws is None:
                if not last.retryable:
                    self._fail(last)
                continue
            try:
                for text in self._session.resend():
                    ws.send(text)
            except ConnectionClosed:
                continue  # lost again at once: keep trying
            self._ws = ws
            return Reconnected(self.url, attempt, code, reason, self._session.unanswered_ids())
        self._fail(_gave_up_error(self.url, reason, left, self.backoff, attempt, last))

    def _report(self, event: Reconnected | None) -> None:
        # Outside the lock: the callback may use the stream, from this thread or another.
        if event is not None and self.on_reconnect is not None:
            self.on_reconnect(event)

    def _fail(self, error: ServiceError):
        self._failure = error
        raise error

    def request(self, op: str, model: str, **fields) -> dict:
        self.send(_op(op, model, _fields(**fields)))
        return _result(self.receive())

    def many(self, requests: Iterable[dict]) -> list:
        """Send the requests as one array message (all the limbs of a frame); one entry per
        request, in order: its result, or the :class:`ServiceError` of an item answered with an
        error (``.item``, ``.model`` and ``.request_id`` say which; nothing is raised for it).
        Requests are dicts as the protocol's, or :meth:`Track.request` frames."""
        requests = _many_requests(requests)
        self.send(requests)
        return _items(requests, self.receive())

    def solve(self, model: str, target, *, refine: bool = False, tolerance: float | None = None,
              max_iterations: int | None = None, previous=None,
              orientation=None, orientation_weight: float | None = None,
              hint=None, hint_weight: float | None = None, limb_length: float | None = None,
              limits: str | None = None,
              track: str | None = None, reset: bool = False, fields: Sequence[str] | None = None) -> dict:
        """One Solution; with ``track`` a frame of that track (see :meth:`track`); with
        ``fields`` (e.g. ``["dofs", "error", "reachable"]``) only those keys of it are sent back."""
        body = _solve_body(target, refine, tolerance, max_iterations, previous,
                           orientation=orientation, orientation_weight=orientation_weight,
                           hint=hint, hint_weight=hint_weight, limb_length=limb_length, limits=limits)
        return self.request("solve", model, **body, **_track_fields(track, reset), fields=_answer_fields(fields))

    def candidates(self, model: str, target, *, max_candidates: int | None = None,
                   max_distance: float | None = None, orientation=None, orientation_weight: float | None = None,
                   hint=None, hint_weight: float | None = None, limb_length: float | None = None,
                   limits: str | None = None) -> list[dict]:
        body = _candidates_body(target, max_candidates, max_distance,
                                orientation=orientation, orientation_weight=orientation_weight,
                                hint=hint, hint_weight=hint_weight, limb_length=limb_length, limits=limits)
        return self.request("candidates", model, **body)["candidates"]

    def refine(self, model: str, target, dofs, *, tolerance: float | None = None,
               max_iterations: int | None = None, orientation=None, orientation_weight: float | None = None,
               hint=None, hint_weight: float | None = None, limb_length: float | None = None,
               limits: str | None = None) -> dict:
        body = _refine_body(target, dofs, tolerance, max_iterations,
                            orientation=orientation, orientation_weight=orientation_weight,
                            hint=hint, hint_weight=hint_weight, limb_length=limb_length, limits=limits)
        return self.request("refine", model, **body)

    def track(self, model: str, name: str, *, fields: Sequence[str] | None = None) -> "Track":
        """Track ``name`` of ``model`` on this stream: each :meth:`Track.solve` is answered from
        the track's last answer, so consecutive postures move smoothly. With ``fields`` (e.g.
        ``["dofs"]``) each frame's answer holds only those keys (about 200 bytes a leg)."""
        _model_path(model)
        return Track(self, model, _track_name(name), _answer_fields(fields))


class _TrackFrames:
    """What both kinds of track share: the pending reset, and a frame as a request of its own."""

    def __init__(self, stream, model: str, name: str, fields: list[str] | None = None) -> None:
        self.stream, self.model, self.name, self.fields = stream, model, name, fields
        self._reset = False

    def request(self, target, *, tolerance: float | None = None, max_iterations: int | None = None,
                orientation=None, orientation_weight: float | None = None,
                hint=None, hint_weight: float | None = None, limb_length: float | None = None,
                limits: str | None = None) -> dict:
        """This frame as one request of an array message (``stream.many([...])``), with the
        track's pending reset. Send it: if it is answered with an error, call :meth:`reset`
        again when a reset was pending (an error answer leaves the server's track as it was)."""
        body = _solve_body(target, False, tolerance, max_iterations,
                           orientation=orientation, orientation_weight=orientation_weight,
                           hint=hint, hint_weight=hint_weight, limb_length=limb_length, limits=limits)
        reset, self._reset = self._reset, False
        return _op("solve", self.model, {**body, **_track_fields(self.name, reset)})

    def reset(self) -> None:
        """Start afresh: the next frame is answered as a new track's first frame."""
        self._reset = True


class Track(_TrackFrames):
    """One limb followed frame by frame on a :class:`Stream` (the server keeps its last answer)."""

    def solve(self, target, *, tolerance: float | None = None, max_iterations: int | None = None,
              orientation=None, orientation_weight: float | None = None,
              hint=None, hint_weight: float | None = None, limb_length: float | None = None,
              limits: str | None = None) -> dict:
        """The next frame's Solution (refined; ``tracked`` once the track has a previous answer)."""
        reset, self._reset = self._reset, False
        try:
            return self.stream.solve(self.model, target, tolerance=tolerance, max_iterations=max_iterations,
                                     orientation=orientation, orientation_weight=orientation_weight,
                                     hint=hint, hint_weight=hint_weight, limb_length=limb_length, limits=limits,
                                     track=self.name, reset=reset, fields=self.fields)
        except BaseException:
            self._reset = self._reset or reset  # not answered: the reset still applies to the next frame
            raise


def _answer_fields(fields) -> list[str] | None:
    """``fields`` as the stream takes them (the server checks the names), or None for every key."""
    if fields is None:
        return None
    if isinstance(fields, str) or not all(isinstance(name, str) for name in fields):
        raise TypeError(f"fields must be a list of key names such as ['dofs', 'error'], not {fields!r}")
    return list(fields)


def _track_fields(track: str | None, reset: bool) -> dict:
    if track is None:
        if reset:
            raise ValueError("reset=True needs a track")
        return {}
    return {"track": _track_name(track), "reset": True} if reset else {"track": _track_name(track)}


# --- asynchronous ---------------------------------------------------------------------------

class AsyncClient:
    """asyncio client; ``async with AsyncClient(url) as client: ...``. The keywords are
    :class:`Client`'s; ``on_reconnect`` may be a coroutine function."""

    def __init__(self, base_url: str = DEFAULT_URL, *, timeout: float = 30.0,
                 http: httpx.AsyncClient | None = None, api_key: str | None = None, retry: bool = True,
                 reconnect: "bool | Backoff" = True, on_reconnect: Callable[[Reconnected], Any] | None = None) -> None:
        self.base_url = _base_url(base_url)
        self._headers = _auth_headers(api_key)
        self._api_key = api_key
        self.retry = bool(retry)
        self._reconnect = _reconnect_policy(reconnect)
        self._on_reconnect = on_reconnect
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

    async def space(self, model: str) -> dict:
        """What limb space is for the model (``GET .../space``): origin, frame, units, axes; see
        :class:`service.client_space.Axes.from_space`."""
        return await self._get(_model_path(model) + "/space")

    async def solve(self, model: str, target, *, refine: bool = False, tolerance: float | None = None,
                    max_iterations: int | None = None, previous=None,
                    orientation=None, orientation_weight: float | None = None,
                    hint=None, hint_weight: float | None = None, limb_length: float | None = None,
                    limits: str | None = None) -> dict:
        body = _solve_body(target, refine, tolerance, max_iterations, previous,
                           orientation=orientation, orientation_weight=orientation_weight,
                           hint=hint, hint_weight=hint_weight, limb_length=limb_length, limits=limits)
        return await self._post(_model_path(model) + "/solve", body)

    async def solve_batch(self, model: str, targets, *, refine: bool = False, tolerance: float | None = None,
                          max_iterations: int | None = None, sequence: bool = False, previous=None,
                          orientations=None, orientation_weight: float | None = None, hints=None,
                          hint_weight: float | None = None, limb_length: float | None = None,
                          limits: str | None = None) -> list[dict]:
        body = _batch_body(targets, refine, tolerance, max_iterations, sequence=sequence, previous=previous,
                           orientations=orientations, orientation_weight=orientation_weight, hints=hints,
                           hint_weight=hint_weight, limb_length=limb_length, limits=limits)
        return (await self._post(_model_path(model) + "/solve/batch", body))["solutions"]

    async def candidates(self, model: str, target, *, max_candidates: int | None = None,
                         max_distance: float | None = None, orientation=None, orientation_weight: float | None = None,
                         hint=None, hint_weight: float | None = None, limb_length: float | None = None,
                         limits: str | None = None) -> list[dict]:
        body = _candidates_body(target, max_candidates, max_distance,
                                orientation=orientation, orientation_weight=orientation_weight,
                                hint=hint, hint_weight=hint_weight, limb_length=limb_length, limits=limits)
        return (await self._post(_model_path(model) + "/candidates", body))["candidates"]

    async def refine(self, model: str, target, dofs, *, tolerance: float | None = None,
                     max_iterations: int | None = None, orientation=None, orientation_weight: float | None = None,
                     hint=None, hint_weight: float | None = None, limb_length: float | None = None,
                     limits: str | None = None) -> dict:
        body = _refine_body(target, dofs, tolerance, max_iterations,
                            orientation=orientation, orientation_weight=orientation_weight,
                            hint=hint, hint_weight=hint_weight, limb_length=limb_length, limits=limits)
        return await self._post(_model_path(model) + "/refine", body)

    def stream(self, *, reconnect: "bool | Backoff | None" = None,
               on_reconnect: Callable[[Reconnected], Any] | None = None) -> "AsyncStream":
        """``async with client.stream() as stream:`` — a WebSocket session on ``/v1/stream``."""
        return AsyncStream(_ws_url(self.base_url), api_key=self._api_key,
                           reconnect=self._reconnect if reconnect is None else reconnect,
                           on_reconnect=on_reconnect or self._on_reconnect)

    async def _get(self, path: str):
        return _answer(await self._send("GET", path, None))

    async def _post(self, path: str, body: dict):
        return _answer(await self._send("POST", path, codec.dumps(body)))

    async def _send(self, method: str, path: str, content: bytes | None) -> httpx.Response:
        headers = {**self._headers, "content-type": "application/json"} if content is not None else self._headers
        for last in (not self.retry, True):
            try:
                response = await self._http.request(method, path, content=content, headers=headers)
            except httpx.TransportError as err:
                if last or not _retryable_transport(err):
                    raise ServiceError(None, "connection_error", f"{self.base_url}{path}: {err}") from err
                await asyncio.sleep(RETRY_PAUSE)
                continue
            wait = None if last else _retry_wait(response)
            if wait is None:
                return response
            await asyncio.sleep(wait)
        raise AssertionError("unreachable")


class AsyncStream:
    """One WebSocket session (asyncio). ``async for answer in stream`` yields answers in order.

    One task may send while another receives (as ``async for`` does); a lost connection is
    reconnected by whichever meets it first, the other waits for it.
    """

    def __init__(self, url: str, *, open_timeout: float = 10.0, api_key: str | None = None,
                 reconnect: "bool | Backoff" = True, on_reconnect: Callable[[Reconnected], Any] | None = None) -> None:
        self.url = url
        self.open_timeout = open_timeout
        self.backoff = _reconnect_policy(reconnect)
        self.on_reconnect = on_reconnect
        self._headers = _auth_headers(api_key)
        self._session = _Session()
        self._failure: ServiceError | None = None
        self._ws = None
        # Held while a message is registered and written, and through a reconnect: a message is
        # then either written before the connection is replaced (and sent again if unanswered)
        # or after, on the new one; never twice on the same one.
        self._lock = asyncio.Lock()
        self._generation = 0  # bumped when a connection is given up for lost
        self._reconnecting = False

    async def __aenter__(self) -> "AsyncStream":
        await self.open()
        return self

    async def __aexit__(self, *exc) -> None:
        await self.close()

    async def open(self) -> None:
        """Connect (once: the first connection is not retried, so a wrong URL or key is said at once)."""
        ws, error = await self._open()
        if ws is None:
            raise error
        self._ws = ws

    async def _open(self):
        try:
            ws = await ws_connect_async(self.url, max_size=WS_MAX_SIZE, compression=None,
                                        open_timeout=self.open_timeout, **{_ASYNC_HEADERS: self._headers or None})
            return ws, None
        except (OSError, TimeoutError, asyncio.TimeoutError, WebSocketException) as err:
            error, retryable = _handshake_failure(self.url, err)
            error.retryable = retryable
            return None, error

    async def close(self) -> None:
        if self._failure is None:
            self._failure = _closed_error(self.url)
        if self._ws is not None:
            await self._ws.close()

    @property
    def closed(self) -> bool:
        return self._failure is not None

    async def _connection(self):
        """The current connection and its generation; waits while a reconnect is under way."""
        while True:
            if self._failure is not None:
                raise self._failure
            if self._ws is not None:
                return self._ws, self._generation
            if not self._reconnecting:
                raise ServiceError(None, "not_open", f"{self.url}: open the stream first "
                                                     "(async with client.stream() as stream)")
            async with self._lock:
                pass

    async def send(self, message: dict | Sequence[dict]) -> None:
        """Send one request or an array of them (ids are filled in where missing)."""
        async with self._lock:
            ws, generation = await self._connection()
            text = self._session.outgoing(message)  # kept until answered: sent again if the connection is lost
            try:
                await ws.send(text)
                return
            except ConnectionClosed as err:
                lost = err
        await self._recover(generation, lost)  # sends it again, with every other unanswered message

    async def receive(self) -> dict | list[dict]:
        while True:
            ws, generation = await self._connection()
            try:
                text = await ws.recv()
            except ConnectionClosed as err:
                await self._recover(generation, err)
                continue
            # An answer read from a connection already given up for lost is dropped: its request
            # was sent again on the new connection, which answers it.
            if generation == self._generation:
                self._session.answered()
                return codec.loads(text)

    def __aiter__(self):
        return self

    async def __anext__(self) -> dict | list[dict]:
        try:
            return await self.receive()
        except ServiceError as err:
            if err.code == "closed":
                raise StopAsyncIteration from None
            raise

    async def _recover(self, generation: int, err: BaseException) -> None:
        async with self._lock:
            if self._failure is not None:
                raise self._failure
            if generation != self._generation:
                return  # another task has reconnected already
            self._generation += 1
            self._ws, self._reconnecting = None, True
            try:
                event = await self._reconnect(err)
            finally:
                self._reconnecting = False
        # Outside the lock: the callback may send.
        if self.on_reconnect is not None:
            result = self.on_reconnect(event)
            if inspect.isawaitable(result):
                await result

    async def _reconnect(self, err: BaseException) -> Reconnected:
        code, reason = _close_of(err)
        left = len(self._session.unanswered)
        why = _why_not_reconnect(self.backoff, code)
        if why is not None:
            self._fail(_lost_error(self.url, reason, left, why))
        attempt, last = 0, reason
        for attempt, wait in _attempts(self.backoff):
            await asyncio.sleep(wait)
            if self._failure is not None:  # closed meanwhile
                raise self._failure
            ws, last = await self._open()
            if ws is None:
                if not last.retryable:
                    self._fail(last)
                continue
            try:
                for text in self._session.resend():
                    await ws.send(text)
            except ConnectionClosed:
                continue  # lost again at once: keep trying
            self._ws = ws
            return Reconnected(self.url, attempt, code, reason, self._session.unanswered_ids())
        self._fail(_gave_up_error(self.url, reason, left, self.backoff, attempt, last))

    def _fail(self, error: ServiceError):
        self._failure = error
        raise error

    async def request(self, op: str, model: str, **fields) -> dict:
        await self.send(_op(op, model, _fields(**fields)))
        return _result(await self.receive())

    async def many(self, requests: Iterable[dict]) -> list:
        """As :meth:`Stream.many`: results, or :class:`ServiceError` for the items refused, in order."""
        requests = _many_requests(requests)
        await self.send(requests)
        return _items(requests, await self.receive())

    async def solve(self, model: str, target, *, refine: bool = False, tolerance: float | None = None,
                    max_iterations: int | None = None, previous=None,
                    orientation=None, orientation_weight: float | None = None,
                    hint=None, hint_weight: float | None = None, limb_length: float | None = None,
                    limits: str | None = None,
                    track: str | None = None, reset: bool = False, fields: Sequence[str] | None = None) -> dict:
        body = _solve_body(target, refine, tolerance, max_iterations, previous,
                           orientation=orientation, orientation_weight=orientation_weight,
                           hint=hint, hint_weight=hint_weight, limb_length=limb_length, limits=limits)
        return await self.request("solve", model, **body, **_track_fields(track, reset),
                                  fields=_answer_fields(fields))

    async def candidates(self, model: str, target, *, max_candidates: int | None = None,
                         max_distance: float | None = None, orientation=None, orientation_weight: float | None = None,
                         hint=None, hint_weight: float | None = None, limb_length: float | None = None,
                         limits: str | None = None) -> list[dict]:
        body = _candidates_body(target, max_candidates, max_distance,
                                orientation=orientation, orientation_weight=orientation_weight,
                                hint=hint, hint_weight=hint_weight, limb_length=limb_length, limits=limits)
        return (await self.request("candidates", model, **body))["candidates"]

    async def refine(self, model: str, target, dofs, *, tolerance: float | None = None,
                     max_iterations: int | None = None, orientation=None, orientation_weight: float | None = None,
                     hint=None, hint_weight: float | None = None, limb_length: float | None = None,
                     limits: str | None = None) -> dict:
        body = _refine_body(target, dofs, tolerance, max_iterations,
                            orientation=orientation, orientation_weight=orientation_weight,
                            hint=hint, hint_weight=hint_weight, limb_length=limb_length, limits=limits)
        return await self.request("refine", model, **body)

    def track(self, model: str, name: str, *, fields: Sequence[str] | None = None) -> "AsyncTrack":
        """As :meth:`Stream.track`; ``await track.solve(target)``."""
        _model_path(model)
        return AsyncTrack(self, model, _track_name(name), _answer_fields(fields))


class AsyncTrack(_TrackFrames):
    """One limb followed frame by frame on an :class:`AsyncStream`."""

    async def solve(self, target, *, tolerance: float | None = None, max_iterations: int | None = None,
                    orientation=None, orientation_weight: float | None = None,
                    hint=None, hint_weight: float | None = None, limb_length: float | None = None,
                    limits: str | None = None) -> dict:
        reset, self._reset = self._reset, False
        try:
            return await self.stream.solve(self.model, target, tolerance=tolerance, max_iterations=max_iterations,
                                           orientation=orientation, orientation_weight=orientation_weight,
                                           hint=hint, hint_weight=hint_weight, limb_length=limb_length, limits=limits,
                                           track=self.name, reset=reset, fields=self.fields)
        except BaseException:
            self._reset = self._reset or reset
            raise
