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

A ``model`` label only ever names a model this process serves, or ``unknown``: a client can ask
for any name (a 404 ``unknown_model``), and a label per name asked for would grow the process
and every scrape without bound (36,000 requests with long names once added 167 MB and made a
scrape take 40 s). The served models are the set :func:`serve_models` was last given: the
application calls it at start, and the registry whenever models are added or removed while
serving; the series of a model no longer served are removed then. Checking a label against
that set is one look-up in a frozenset, paid only where a labelled child is first resolved (an
HTTP answer's children are cached per route and model) and once per stream request.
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


_REQUEST_LABELS, _LATENCY_LABELS = ("route", "model", "status"), ("route", "model")
REQUESTS = Counter("iik_http_requests", "HTTP compute requests answered", _REQUEST_LABELS)
LATENCY = Histogram("iik_http_request_seconds", "HTTP compute requests: seconds computing the answer (Server-Timing)",
                    _LATENCY_LABELS, buckets=_BUCKETS)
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
REFUSED_CONNECTIONS = Counter("iik_refused_connections", "requests and WebSocket upgrades refused for the "
                                                         "connection limits", ("reason",))
MODELS_LOADED = Gauge("iik_models_loaded", "models this process serves")

UNKNOWN_MODEL = "unknown"  # the one label for every model name this process does not serve
# The models this process serves (see the module's notes); replaced whole, never changed in place.
_served: frozenset[str] = frozenset()
# (route, model) -> the labelled children of an answered request, resolved once.
_ok: dict[tuple[str, str], tuple] = {}


def serve_models(model_ids) -> None:
    """The models this process serves from now on: the only ``model`` labels counted (any other
    name counts as ``unknown``). The series of models no longer served are removed.

    Called by the application at start and by the registry after models are added or removed.
    """
    global _served
    served = frozenset(model_ids)
    gone, _served = _served - served, served
    _ok.clear()  # children resolved under the old set (an ``unknown`` may now be served)
    MODELS_LOADED.set(len(served))
    if gone:
        _forget(gone)


def model_label(model_id: str) -> str:
    """``model_id`` when this process serves it, else ``unknown``: the label to count it under."""
    return model_id if model_id in _served else UNKNOWN_MODEL


def _forget(models: frozenset[str]) -> None:
    """Remove every series labelled with one of ``models``."""
    for metric, names in ((REQUESTS, _REQUEST_LABELS), (LATENCY, _LATENCY_LABELS)):
        for labels in _label_sets(metric):
            if labels.get("model") in models:
                try:
                    metric.remove(*(labels[name] for name in names))
                except KeyError:  # removed meanwhile
                    pass
    with _LOCK:
        for labels in [labels for labels in WS_REQUESTS.values if labels[1] in models]:
            del WS_REQUESTS.values[labels]


def _label_sets(metric) -> list[dict]:
    """The label sets ``metric`` has children for (from its collected samples; ``le`` dropped)."""
    found = {}
    for family in metric.collect():
        for sample in family.samples:
            labels = {k: v for k, v in sample.labels.items() if k != "le"}
            found[tuple(sorted(labels.items()))] = labels
    return list(found.values())


def answered(route: str, model: str, seconds: float) -> None:
    """One HTTP compute request answered 200 in ``seconds``."""
    children = _ok.get((route, model))
    if children is None:
        label = model_label(model)
        children = _ok[(route, model)] = (REQUESTS.labels(route, label, "200"), LATENCY.labels(route, label))
    children[0].inc()
    children[1].observe(seconds)


def ws_request(op: str, model: str) -> None:
    WS_REQUESTS.inc((op, model if model in _served else UNKNOWN_MODEL))


def ws_message(seconds: float) -> None:
    """One WebSocket message answered in ``seconds``."""
    WS_MESSAGES.inc()
    WS_SECONDS.observe(seconds)


def ws_error(code: str) -> None:
    WS_ERRORS.labels(code).inc()
    if code in ("too_much_work", "deadline_exceeded"):
        REFUSED.labels(code).inc()


def failed(route: str, model: str, status: int) -> None:
    """One HTTP compute request refused with ``status``; ``model`` is the name the client asked for."""
    REQUESTS.labels(route, model_label(model), str(status)).inc()


def unauthorized(reason: str) -> None:
    """A request refused at the door: ``missing`` or ``wrong`` key, or ``too_many_attempts``."""
    UNAUTHORIZED.labels(reason).inc()


def refused_connection(reason: str) -> None:
    """A request or upgrade refused at the door: ``server_full``, ``too_many_streams`` or ``forbidden_origin``."""
    REFUSED_CONNECTIONS.labels(reason).inc()


def refused(reason: str) -> None:
    REFUSED.labels(reason).inc()


def text() -> tuple[bytes, str]:
    return generate_latest(), CONTENT_TYPE_LATEST
