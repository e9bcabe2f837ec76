"""What ``GET /metrics`` reports, in the Prometheus text format (``prometheus-client``).

Counted per server process (with ``--workers N`` each worker answers for itself; one process
per pod, as in deploy/kubernetes.yaml, is what a scrape sees whole):

- HTTP compute requests and their latency per route and model, errors per route and status;
- WebSocket connections (open now, and opened), messages, requests per operation and model,
  error answers per code, live tracks;
- work refused (too much work, deadline passed, client gone), model files that failed to load
  (and folders that could not be read), requests refused for their API key;
- the process's own CPU, memory and open files (the client's process collector).

The frame-rate path pays a dictionary look-up and two increments: the labelled children are
resolved once per (route, model) and kept. The three counts every WebSocket message updates
(messages, requests per operation and model, seconds per message) are plain numbers under one
lock instead (:class:`StreamCounter`, :class:`StreamHistogram`), exposed through
prometheus-client's custom-collector interface with the same names, help, samples and
``_created`` series as its own Counter and Histogram. Measured over the whole ASGI application
in one process (20,000 tracked frames, each ~30 µs), the client's ``inc()`` and ``observe()``
took about 3.4 µs a frame, these about 1 µs.
"""
from __future__ import annotations

import threading
import time
from bisect import bisect_left

from prometheus_client import (
    CONTENT_TYPE_LATEST,
    REGISTRY,
    Counter,
    Gauge,
    Histogram,
    generate_latest,
)
from prometheus_client import metrics as _client_metrics
from prometheus_client.metrics_core import Metric
from prometheus_client.utils import INF, floatToGoString

# Seconds: a plain solve is ~50 µs, a refined 10,000-target batch a few seconds.
_BUCKETS = (0.0001, 0.00025, 0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 5, 10, 30)

# One lock for the stream's counts: requests are counted where a message is parsed, which is
# on a heavy-work thread for a large message.
_LOCK = threading.Lock()


def _created_series() -> bool:
    """Whether prometheus-client exports ``_created`` series (PROMETHEUS_DISABLE_CREATED_SERIES)."""
    return getattr(_client_metrics, "_use_created", True)


class StreamCounter:
    """A counter (optionally labelled) kept as plain numbers; exposed as prometheus-client's Counter."""

    def __init__(self, name: str, documentation: str, labelnames: tuple[str, ...] = ()) -> None:
        self.name, self.documentation, self.labelnames = name, documentation, labelnames
        # labels → [value, created]; an unlabelled counter exists (at 0) from the start, as the client's.
        self.values: dict[tuple, list] = {} if labelnames else {(): [0.0, time.time()]}
        REGISTRY.register(self)

    def inc(self, labels: tuple = ()) -> None:
        _LOCK.acquire()  # not ``with``: on this path its protocol costs more than the count
        try:
            found = self.values.get(labels)
            if found is None:
                found = self.values[labels] = [0.0, time.time()]
            found[0] += 1.0
        finally:
            _LOCK.release()

    def collect(self):
        family = Metric(self.name, self.documentation, "counter")
        with _LOCK:
            values = [(labels, value, created) for labels, (value, created) in self.values.items()]
        created_series = _created_series()
        for labels, value, created in values:
            named = dict(zip(self.labelnames, labels))
            family.add_sample(f"{self.name}_total", named, value)
            if created_series:
                family.add_sample(f"{self.name}_created", named, created)
        yield family


class StreamHistogram:
    """An unlabelled histogram kept as plain numbers; exposed as prometheus-client's Histogram."""

    def __init__(self, name: str, documentation: str, buckets: tuple[float, ...]) -> None:
        self.name, self.documentation = name, documentation
        self.bounds = (*buckets, INF)
        self.counts = [0] * len(self.bounds)  # per bucket, not cumulative
        self.sum = 0.0
        self.created = time.time()
        REGISTRY.register(self)

    def observe(self, amount: float) -> None:
        _LOCK.acquire()
        try:
            self.counts[bisect_left(self.bounds, amount)] += 1  # the first bound >= amount, as the client's
            self.sum += amount
        finally:
            _LOCK.release()

    def collect(self):
        family = Metric(self.name, self.documentation, "histogram")
        with _LOCK:
            counts, total = list(self.counts), self.sum
        cumulative = 0.0
        for bound, count in zip(self.bounds, counts):
            cumulative += count
            family.add_sample(f"{self.name}_bucket", {"le": floatToGoString(bound)}, cumulative)
        family.add_sample(f"{self.name}_count", {}, cumulative)
        family.add_sample(f"{self.name}_sum", {}, total)
        if _created_series():
            family.add_sample(f"{self.name}_created", {}, self.created)
        yield family


REQUESTS = Counter("iik_http_requests", "HTTP compute requests answered", ("route", "model", "status"))
LATENCY = Histogram("iik_http_request_seconds", "HTTP compute requests: seconds computing the answer (Server-Timing)",
                    ("route", "model"), buckets=_BUCKETS)
WS_OPEN = Gauge("iik_websocket_connections", "WebSocket connections open now")
WS_OPENED = Counter("iik_websocket_connections_opened", "WebSocket connections accepted")
WS_MESSAGES = StreamCounter("iik_websocket_messages", "WebSocket messages answered")
WS_REQUESTS = StreamCounter("iik_websocket_requests", "WebSocket requests (array items count one each)",
                            ("op", "model"))
WS_ERRORS = Counter("iik_websocket_errors", "WebSocket error answers", ("code",))
WS_SECONDS = StreamHistogram("iik_websocket_message_seconds",
                             "WebSocket messages: seconds from parsed to answer encoded", _BUCKETS)
TRACKS = Gauge("iik_websocket_tracks", "tracks held by open WebSocket connections")
REFUSED = Counter("iik_refused_work", "requests refused or stopped for their work", ("reason",))
MODEL_LOAD_FAILURES = Counter("iik_model_load_failures", "model files skipped at start-up, and folders of the models "
                                                           "directory that could not be read (one each)")
UNAUTHORIZED = Counter("iik_unauthorized", "requests refused for their API key", ("reason",))
MODELS_LOADED = Gauge("iik_models_loaded", "models this process serves")

_ok: dict[tuple[str, str], tuple] = {}


def answered(route: str, model: str, seconds: float) -> None:
    """One HTTP compute request answered 200 in ``seconds``."""
    children = _ok.get((route, model))
    if children is None:
        children = _ok[(route, model)] = (REQUESTS.labels(route, model, "200"), LATENCY.labels(route, model))
    children[0].inc()
    children[1].observe(seconds)


def ws_request(op: str, model: str) -> None:
    WS_REQUESTS.inc((op, model))


def ws_message(seconds: float) -> None:
    """One WebSocket message answered in ``seconds``."""
    WS_MESSAGES.inc()
    WS_SECONDS.observe(seconds)


def ws_error(code: str) -> None:
    WS_ERRORS.labels(code).inc()
    if code in ("too_much_work", "deadline_exceeded"):
        REFUSED.labels(code).inc()


def failed(route: str, model: str, status: int) -> None:
    REQUESTS.labels(route, model, str(status)).inc()


def unauthorized(reason: str) -> None:
    """A request refused at the door: ``missing`` or ``wrong`` key, or ``too_many_attempts``."""
    UNAUTHORIZED.labels(reason).inc()


def refused(reason: str) -> None:
    REFUSED.labels(reason).inc()


def text() -> tuple[bytes, str]:
    return generate_latest(), CONTENT_TYPE_LATEST
