"""What ``GET /metrics`` reports, in the Prometheus text format (``prometheus-client``).

Counted per server process (with ``--workers N`` each worker answers for itself; one process
per pod, as in deploy/kubernetes.yaml, is what a scrape sees whole):

- HTTP compute requests and their latency per route and model, errors per route and status;
- WebSocket connections (open now, and opened), messages, requests per operation and model,
  error answers per code, live tracks;
- work refused (too much work, deadline passed, client gone), model files that failed to load;
- the process's own CPU, memory and open files (the client's process collector).

The frame-rate path pays a dictionary look-up and two increments: the labelled children are
resolved once per (route, model) and kept.
"""
from __future__ import annotations

from prometheus_client import CONTENT_TYPE_LATEST, Counter, Gauge, Histogram, generate_latest

# Seconds: a plain solve is ~50 µs, a refined 10,000-target batch a few seconds.
_BUCKETS = (0.0001, 0.00025, 0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 5, 10, 30)

REQUESTS = Counter("iik_http_requests", "HTTP compute requests answered", ("route", "model", "status"))
LATENCY = Histogram("iik_http_request_seconds", "HTTP compute requests: seconds computing the answer (Server-Timing)",
                    ("route", "model"), buckets=_BUCKETS)
WS_OPEN = Gauge("iik_websocket_connections", "WebSocket connections open now")
WS_OPENED = Counter("iik_websocket_connections_opened", "WebSocket connections accepted")
WS_MESSAGES = Counter("iik_websocket_messages", "WebSocket messages answered")
WS_REQUESTS = Counter("iik_websocket_requests", "WebSocket requests (array items count one each)", ("op", "model"))
WS_ERRORS = Counter("iik_websocket_errors", "WebSocket error answers", ("code",))
WS_SECONDS = Histogram("iik_websocket_message_seconds", "WebSocket messages: seconds from parsed to answer encoded",
                       buckets=_BUCKETS)
TRACKS = Gauge("iik_websocket_tracks", "tracks held by open WebSocket connections")
REFUSED = Counter("iik_refused_work", "requests refused or stopped for their work", ("reason",))
MODEL_LOAD_FAILURES = Counter("iik_model_load_failures", "model files skipped at start-up")
MODELS_LOADED = Gauge("iik_models_loaded", "models this process serves")

_ok: dict[tuple[str, str], tuple] = {}


def answered(route: str, model: str, seconds: float) -> None:
    """One HTTP compute request answered 200 in ``seconds``."""
    children = _ok.get((route, model))
    if children is None:
        children = _ok[(route, model)] = (REQUESTS.labels(route, model, "200"), LATENCY.labels(route, model))
    children[0].inc()
    children[1].observe(seconds)


_ws: dict[tuple[str, str], object] = {}


def ws_request(op: str, model: str) -> None:
    child = _ws.get((op, model))
    if child is None:
        child = _ws[(op, model)] = WS_REQUESTS.labels(op, model)
    child.inc()


def ws_error(code: str) -> None:
    WS_ERRORS.labels(code).inc()
    if code in ("too_much_work", "deadline_exceeded"):
        REFUSED.labels(code).inc()


def failed(route: str, model: str, status: int) -> None:
    REQUESTS.labels(route, model, str(status)).inc()


def refused(reason: str) -> None:
    REFUSED.labels(reason).inc()


def text() -> tuple[bytes, str]:
    return generate_latest(), CONTENT_TYPE_LATEST
